"""Explanations: per-decision attributions, figures, interpretability metrics, HTML report."""

from torchrl_protopool.explain.explanation import explain_decisions, explanation_to_dict, prototype_head
from torchrl_protopool.explain.figures import (
    plot_assignment,
    plot_gallery,
    plot_online_rounds,
    plot_size_search,
    plot_timeline,
    save_episode_video,
)
from torchrl_protopool.explain.metrics import interpretability_metrics
from torchrl_protopool.explain.report import ACTION_NAMES, write_report

__all__ = [
    "ACTION_NAMES",
    "explain_decisions",
    "explanation_to_dict",
    "interpretability_metrics",
    "plot_assignment",
    "plot_gallery",
    "plot_online_rounds",
    "plot_size_search",
    "plot_timeline",
    "prototype_head",
    "save_episode_video",
    "write_report",
]
