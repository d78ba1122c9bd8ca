"""A self-contained static HTML report of a distilled student (no server, no network)."""

from __future__ import annotations

import html
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_protopool.checkpoint import atomic_path, write_text_atomic
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.explain.explanation import explain_decisions, explanation_to_dict
from torchrl_protopool.explain.figures import (
    plot_assignment,
    plot_gallery,
    plot_size_search,
    plot_timeline,
    prototype_images,
    save_episode_video,
)
from torchrl_protopool.explain.metrics import interpretability_metrics
from torchrl_protopool.modules.policy import StudentPolicy

__all__ = ["ACTION_NAMES", "write_report"]

_LUNAR = ["do nothing", "left engine", "main engine", "right engine"]
#: action (or action dimension) names per teacher, for figure labels
ACTION_NAMES: dict[str, list[str]] = {
    "demo": _LUNAR,
    "lunarlander-ac": _LUNAR,
    "lunarlander-td3": ["main engine", "lateral engines"],
    "pong-dqn": ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"],
    "carracing-ppo": ["steer", "gas", "brake"],
}

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; font-size: 0.9em; }
th { background: #eef; } img { max-width: 100%; border: 1px solid #ddd; }
.pair img { height: 140px; margin-right: 0.5em; }
"""


def _table(header: Sequence[str], rows: Sequence[Sequence[object]], table_id: str) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table id="{table_id}"><tr>{head}</tr>{body}</table>'


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "–" if value is None else str(value)


def _episode(
    student: StudentPolicy, env_factory: Callable[..., EnvBase], steps: int, seed: int
) -> tuple[TensorDictBase, torch.Tensor]:
    """One greedy episode of the student with rendered frames: the rollout and its frames."""
    env = env_factory()
    if "pixels" not in env.observation_spec.keys():
        env.close()
        env = env_factory(from_pixels=True)
    student.eval()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(
            steps, student, break_when_any_done=True, auto_reset=False, tensordict=env.reset(seed=seed)
        )
    env.close()
    pixels = rollout["pixels"]
    h, w = pixels.shape[-3:-1]
    scale = max(1, max(h, w) // 240)  # GIF frames of at most ~240 px
    small = F.interpolate(pixels.permute(0, 3, 1, 2).float(), size=(h // scale, w // scale), mode="area")
    return rollout, small.round().clamp(0, 255).byte().permute(0, 2, 3, 1)


def _save_image(image: torch.Tensor, path: Path) -> None:
    with atomic_path(path) as tmp:
        plt.imsave(tmp, image.numpy())


def _write_figures(
    out: Path,
    student: StudentPolicy,
    dataset: TeacherDataset,
    expl: TensorDictBase,
    frames: torch.Tensor,
    names: list[str],
) -> dict:
    """The explanation and metrics as JSON, and the page's figures; returns the metrics."""
    write_text_atomic(out / "explanation.json", json.dumps(explanation_to_dict(expl)))
    plot_assignment(student, out / "assignment", names)
    plot_gallery(expl, out / "gallery", names)
    plot_timeline(expl, out / "timeline", names)
    save_episode_video(frames, expl, out / "episode.gif")
    metrics = interpretability_metrics(student, dataset)
    write_text_atomic(out / "interpretability.json", json.dumps(metrics, indent=2))
    return metrics


def _run_section(run_metrics: dict) -> list[str]:
    """The reward/fidelity table: one row per policy entry that holds a ``return_mean``."""
    rows = []
    for name, res in run_metrics.items():
        if isinstance(res, dict) and "return_mean" in res:
            fid = res.get("fidelity", {})
            rows.append(
                [name, _fmt(res["return_mean"]), _fmt(res.get("return_se")), res.get("episodes")]
                + [_fmt(fid.get(k)) for k in ("accuracy", "dataset_accuracy", "mse", "dataset_mse")]
            )
    header = ["policy", "return", "± SE", "episodes", "accuracy (own)", "accuracy (dataset)", "MSE (own)"]
    return ["<h2>Reward and fidelity</h2>", _table([*header, "MSE (dataset)"], rows, "run-table")]


def _metrics_section(metrics: dict, names: Sequence[str]) -> list[str]:
    """Per-prototype usage, sharing and purity, and per-action slot orthogonality."""
    proto_rows = [
        [f"p{p}", _fmt(metrics["usage"][p]), metrics["sharing"][p], _fmt(metrics["purity"][p])]
        for p in range(len(metrics["usage"]))
    ]
    summary = (
        f"<p>dead prototypes: {metrics['dead'] or 'none'}; shared between actions: {metrics['shared'] or 'none'}; "
        f"assignment sharpness: {metrics['sharpness']:.3f}</p>"
    )
    proto_header = ["prototype", "usage", "actions holding it", f"purity (k={metrics['purity_k']})"]
    ortho_rows = [[names[a], _fmt(v)] for a, v in enumerate(metrics["slot_orthogonality"])]
    return [
        "<h2>Interpretability metrics</h2>",
        summary,
        _table(proto_header, proto_rows, "metrics"),
        _table(["action", "slot orthogonality (max cosine)"], ortho_rows, "orthogonality"),
    ]


def _size_search_section(out: Path, search: dict) -> list[str]:
    """The pool size search's curve (``size_search.json``): its plot and its table."""
    plot_size_search(search, out / "size_search")
    metric = search["reference"]["metric"]
    rows = [
        [f"P{c['prototypes']}-S{c['slots']}", _fmt(c[f"val_{metric}"]), "yes" if c["within_tolerance"] else "no"]
        for c in search["candidates"]
    ]
    for row, c in zip(rows, search["candidates"], strict=True):
        row += [c["epochs"], c["stopped"], f"{c['seconds']:.1f}"]
    chosen = search.get("chosen")
    size = f"P{chosen['prototypes']}-S{chosen['slots']}" if chosen else "none yet"
    ref = search["reference"]
    reference = f"{metric} {_fmt(ref['value'])}, within tolerance from {_fmt(ref['bound'])}"
    header = ["pool", f"held-out {metric}", "within tolerance", "epochs", "stopped", "seconds"]
    return [
        "<h2>Pool size search</h2>",
        f"<p>chosen: <b>{size}</b>; MLP head on the same latents: {html.escape(reference)}</p>",
        '<img src="size_search.png" alt="pool size search">',
        _table(header, rows, "size-search"),
    ]


def _decisions_section(
    out: Path, expl: TensorDictBase, frames: torch.Tensor, names: Sequence[str], decisions: int
) -> list[str]:
    """Up to ``decisions`` evenly spaced steps, each with its frame, the frame of the prototype
    that drove it and its ranked prototypes, then all of them in one table."""
    images = prototype_images(expl)
    states = expl["states"]
    steps = states.batch_size[0]
    parts, rows = [], []
    picks = torch.linspace(0, steps - 1, min(decisions, steps)).round().long().tolist()
    for i, t in enumerate(dict.fromkeys(picks)):
        _save_image(frames[t], out / f"decision{i}.png")
        top = int(states["decision_prototypes"][t, 0])
        proto_img = ""
        if images[top] is not None:
            _save_image(images[top], out / f"decision{i}_prototype.png")
            proto_img = f'<img src="decision{i}_prototype.png" alt="prototype p{top}">'
        decision = int(states["decision"][t])
        ranked = ", ".join(
            f"p{int(p)} ({float(c):+.3f}, sim {float(states['similarity'][t, int(p)]):.2f})"
            for p, c in zip(
                states["top_prototypes"][t, decision], states["top_contributions"][t, decision], strict=True
            )
        )
        parts.append(
            f'<div class="pair"><p>step {t}: <b>{html.escape(names[decision])}</b> because of {html.escape(ranked)}</p>'
            f'<img src="decision{i}.png" alt="state at step {t}">{proto_img}</div>'
        )
        rows.append([t, names[decision], ranked])
    parts.append(_table(["step", "decision", "top prototypes (contribution, similarity)"], rows, "decisions"))
    return parts


def write_report(
    out_dir: str | Path,
    student: StudentPolicy,
    dataset: TeacherDataset,
    env_factory: Callable[..., EnvBase],
    *,
    run_metrics: dict | None = None,
    size_search: dict | None = None,
    action_names: Sequence[str] | None = None,
    steps: int = 400,
    decisions: int = 5,
    seed: int = 20_000,
) -> Path:
    """Write ``out_dir/index.html`` with its images beside it: the assignment matrix, the
    prototype gallery, the interpretability metrics, the run's reward/fidelity table
    (``run_metrics``, e.g. ``metrics.json`` of ``protopool demo``), the pool size search's
    curve (``size_search``), a timeline and a GIF of one evaluation episode, and a few of its
    decisions explained. Returns the HTML path.

    Args:
        out_dir: the folder to write the page, its images and ``explanation.json`` /
            ``interpretability.json`` into (created if missing).
        student: a prototype student (SharedPWNet, PWNet, PWNetStar).
        dataset: the teacher dataset it was trained on (its prototypes' real states).
        env_factory: builds the evaluation env; called with ``from_pixels=True`` when the
            plain env renders no ``"pixels"``.
        run_metrics: per policy, ``return_mean``, ``return_se``, ``episodes`` and ``fidelity``.
        size_search: the record of the search that chose the student's pool size
            (``size_search.json`` of :class:`~torchrl_protopool.training.PoolSizeSearch`):
            its curve, plotted and tabled.
        action_names: figure labels per action (e.g. :data:`ACTION_NAMES`).
        steps: the most steps of the explained episode.
        decisions: how many of its decisions to explain in full.
        seed: the episode's reset seed.

    Examples:
        >>> from torchrl_protopool.explain import ACTION_NAMES
        >>> from torchrl_protopool.training import push_prototypes
        >>> _ = push_prototypes(student.head, dataset)  # a trained student's prototypes are real states
        >>> page = write_report("runs/report", student, dataset, lambda **kw: make_env("LunarLander-v3", **kw),
        ...                     action_names=ACTION_NAMES["demo"], steps=30, decisions=2)
        >>> page.name, (page.parent / "gallery.png").is_file()
        ('index.html', True)
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # every file is written whole and the page last: an earlier report's page would show this
    # one's files as its own until the new page replaces it, so a killed run leaves no page
    (out / "index.html").unlink(missing_ok=True)
    n = student.head.num_actions
    names = list(action_names) if action_names is not None else [f"action {a}" for a in range(n)]
    rollout, frames = _episode(student, env_factory, steps, seed)
    expl = explain_decisions(student, rollout, dataset)
    metrics = _write_figures(out, student, dataset, expl, frames, names)
    title = f"<title>protopool report</title><style>{_STYLE}</style>"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'>{title}"]
    parts.append(f"</head><body><h1>Prototype student report: {html.escape(type(student).__name__)}</h1>")
    if run_metrics:
        parts += _run_section(run_metrics)
    if size_search:
        parts += _size_search_section(out, size_search)
    parts += ["<h2>Prototype assignment</h2>", '<img src="assignment.png" alt="assignment matrix">']
    parts += ["<h2>Prototypes: the real training states they were pushed onto</h2>"]
    parts += ['<img src="gallery.png" alt="prototype gallery">']
    parts += _metrics_section(metrics, names)
    parts += [f"<h2>An evaluation episode ({len(rollout)} steps)</h2>", '<img src="timeline.png" alt="timeline">']
    parts += ['<p><img src="episode.gif" alt="episode video"></p>', "<h2>Explained decisions</h2>"]
    parts += _decisions_section(out, expl, frames, names, decisions)
    parts.append("</body></html>")
    page = out / "index.html"
    write_text_atomic(page, "\n".join(parts))
    return page
