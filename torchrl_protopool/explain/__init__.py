"""Explanations: per-decision attributions, figures, interpretability metrics, tests of the
explanations (faithfulness, stability, compactness, consistency), HTML report."""

from torchrl_protopool.explain.consistency import explanation_stability, prototype_consistency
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
from torchrl_protopool.explain.quality import ExplanationInputError, ablation_returns, compactness, deletion_curve
from torchrl_protopool.explain.report import ACTION_NAMES, write_report

__all__ = [
    "ACTION_NAMES",
    "ExplanationInputError",
    "ablation_returns",
    "compactness",
    "deletion_curve",
    "explain_decisions",
    "explanation_stability",
    "explanation_to_dict",
    "interpretability_metrics",
    "plot_assignment",
    "plot_gallery",
    "plot_online_rounds",
    "plot_size_search",
    "plot_timeline",
    "prototype_consistency",
    "prototype_head",
    "save_episode_video",
    "write_report",
]
