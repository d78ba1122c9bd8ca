"""A self-contained static HTML report of a distilled student (no server, no network).

It serves any teacher: prototypes whose states have no stored frame are shown by their
observation's features, figures are sized for many actions and prototypes, action and feature
names come from the env where it has them, and the tests of the explanations (faithfulness,
ablation, stability, compactness) have their sections.
"""

from __future__ import annotations

import html
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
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
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.explain.explanation import explain_decisions, explanation_to_dict, prototype_head
from torchrl_protopool.explain.figures import (
    PrototypeFeatures,
    feature_image,
    gallery_kinds,
    plot_assignment,
    plot_gallery,
    plot_size_search,
    plot_timeline,
    prototype_images,
    save_episode_video,
)
from torchrl_protopool.explain.labels import env_action_names, env_observation_names
from torchrl_protopool.explain.metrics import interpretability_metrics
from torchrl_protopool.explain.page import STYLE, fmt, table
from torchrl_protopool.explain.report_quality import explanation_tests, quality_sections
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["ACTION_NAMES", "ReportError", "write_report"]

_LUNAR = ["do nothing", "left engine", "main engine", "right engine"]
#: action (or action dimension) names per teacher, for figure labels
ACTION_NAMES: dict[str, list[str]] = {
    "demo": _LUNAR,
    "lunarlander-ac": _LUNAR,
    "lunarlander-td3": ["main engine", "lateral engines"],
    "pong-dqn": ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"],
    "carracing-ppo": ["steer", "gas", "brake"],
}
#: the most features per state the gallery's bars may read (larger observations: the latent)
MAX_FEATURES = 4096
#: rows per pass over the dataset
_CHUNK = 4096


class ReportError(ProtopoolError, ValueError):
    """An env the report cannot explain an episode in; the message names the fix."""


@dataclass
class _Episode:
    """The explained episode: its rollout, its frames (at most ~240 px), and the env's names
    of its actions and observation features (``None`` where it has none)."""

    rollout: TensorDictBase
    frames: torch.Tensor
    action_names: list[str] | None
    observation_names: list[str] | None


def _pixel_env(student: StudentPolicy, env_factory: Callable[..., EnvBase]) -> EnvBase:
    """The env rendering ``"pixels"`` beside the observation the student acts on."""
    env = env_factory()
    if "pixels" not in env.observation_spec.keys():
        env.close()
        env = env_factory(from_pixels=True)
    missing = [k for k in student.encoder.in_keys if k not in env.observation_spec.keys(True)]
    if missing:
        env.close()
        raise ReportError(
            f"env_factory(from_pixels=True) renders 'pixels' but drops the observation {missing} the student "
            "acts on: build the env with pixels_only=False (make_env does)."
        )
    return env


def _episode(student: StudentPolicy, env_factory: Callable[..., EnvBase], steps: int, seed: int) -> _Episode:
    """One greedy episode of the student with rendered frames, and the env's names."""
    env = _pixel_env(student, env_factory)
    student.eval()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(
            steps, student, break_when_any_done=True, auto_reset=False, tensordict=env.reset(seed=seed)
        )
    head = prototype_head(student)
    obs_key = student.encoder.in_keys[0]
    obs_dim = rollout[obs_key].shape[-1] if rollout[obs_key].ndim == 2 else -1
    names = env_action_names(env, head.num_actions, student.discrete), env_observation_names(env, obs_dim)
    env.close()
    pixels = rollout["pixels"]
    h, w = pixels.shape[-3:-1]
    scale = max(1, max(h, w) // 240)  # GIF frames of at most ~240 px
    small = F.interpolate(pixels.permute(0, 3, 1, 2).float(), size=(h // scale, w // scale), mode="area")
    return _Episode(rollout, small.round().clamp(0, 255).byte().permute(0, 2, 3, 1), *names)


def _action_labels(student: StudentPolicy, given: Sequence[str] | None, from_env: list[str] | None) -> list[str]:
    """The caller's names, else the env's, else ``action i`` (discrete) or ``dim i`` (continuous)."""
    if given is not None:
        return list(given)
    if from_env is not None:
        return from_env
    n = prototype_head(student).num_actions
    return [f"{'action' if student.discrete else 'dim'} {a}" for a in range(n)]


@torch.no_grad()
def _prototype_rows(student: StudentPolicy, dataset: TeacherDataset) -> tuple[torch.Tensor, list[int]]:
    """Per prototype, the dataset row it stands for: the state it was pushed onto, else the
    state nearest it in φ space; and the prototypes that were not pushed."""
    head = prototype_head(student)
    index = head.prototype_index.detach().cpu().clone()
    unpushed = (index < 0).nonzero().reshape(-1).tolist()
    if not unpushed:
        return index, unpushed
    best = torch.full((head.num_prototypes,), float("inf"))
    nearest = torch.zeros(head.num_prototypes, dtype=torch.long)
    for start, chunk in dataset.iter_chunks(_CHUNK, keys=[dataset.latent_key]):
        dist = head.sq_distance(chunk.get(dataset.latent_key).float().to(student.device)).cpu()  # [B, M]
        value, where = dist.min(0)
        better = value < best
        best, nearest = torch.where(better, value, best), torch.where(better, where + start, nearest)
    return torch.where(index >= 0, index, nearest), unpushed


def _feature_keys(student: StudentPolicy, dataset: TeacherDataset) -> list:
    """The stored observation keys the bars read (small enough to name), else the latent."""
    stored = dataset.all_rows.keys(include_nested=True)
    wanted = [k for k in student.encoder.in_keys if k in stored]
    if wanted and sum(dataset.all_rows.get(k)[0].numel() for k in wanted) <= MAX_FEATURES:
        return wanted
    return [dataset.latent_key]


def _flat(td: TensorDictBase, feature_keys: list) -> torch.Tensor:
    return torch.cat([td.get(k).reshape(len(td), -1).double() for k in feature_keys], -1)


def _feature_names(sizes: list[tuple[object, int]], from_env: list[str] | None, latent: bool) -> list[str]:
    """The env's names for a single observation of their length, else ``obs i`` / ``<key> i`` / ``latent i``."""
    if latent:
        return [f"latent {i}" for i in range(sizes[0][1])]
    if len(sizes) == 1:
        width = sizes[0][1]
        return from_env if from_env is not None and len(from_env) == width else [f"obs {i}" for i in range(width)]
    return [f"{key} {i}" for key, size in sizes for i in range(size)]


def _prototype_features(
    student: StudentPolicy, dataset: TeacherDataset, index: torch.Tensor, from_env: list[str] | None
) -> PrototypeFeatures:
    """The prototypes' states' features in standard deviations from the dataset's mean (one pass)."""
    feature_keys = _feature_keys(student, dataset)
    total, total_sq, n = 0.0, 0.0, 0
    for _, chunk in dataset.iter_chunks(_CHUNK, keys=feature_keys):
        x = _flat(chunk, feature_keys)
        total, total_sq, n = total + x.sum(0), total_sq + x.pow(2).sum(0), n + len(x)
    mean = total / n
    std = (total_sq / n - mean.pow(2)).clamp_min(0).sqrt()
    raw = _flat(dataset.rows(index, feature_keys), feature_keys)
    z = torch.where(std > 1e-8, (raw - mean) / std.clamp_min(1e-8), torch.zeros_like(raw))  # constant: 0
    latent = feature_keys == [dataset.latent_key] and dataset.latent_key not in student.encoder.in_keys
    sizes = [(k, dataset.all_rows.get(k)[0].numel()) for k in feature_keys]
    names = _feature_names(sizes, from_env, latent)
    return PrototypeFeatures(z.float(), raw.float(), names)


@dataclass
class _Gallery:
    """How the prototypes are shown: per prototype an image for the decisions and the GIF
    (``None`` where none is needed), the gallery's features, each one's kind, the unpushed ones."""

    images: list[torch.Tensor | None]
    features: PrototypeFeatures | None
    kinds: list[str]
    unpushed: list[int]


def _gallery(
    student: StudentPolicy, dataset: TeacherDataset, expl: TensorDictBase, from_env: list[str] | None
) -> _Gallery:
    """Frames where the dataset stored them, else feature bars (drawn as images only for the
    prototypes that drive a decision of the episode: the GIF and the decisions show those).
    An explanation holds no frames when a prototype was not pushed: all get their bars then."""
    images = prototype_images(expl)
    index, unpushed = _prototype_rows(student, dataset)
    if all(img is not None for img in images):
        return _Gallery(images, None, gallery_kinds(expl), unpushed)
    features = _prototype_features(student, dataset, index, from_env)
    for p in expl["states", "decision_prototypes"][:, 0].unique().tolist():
        images[p] = images[p] if images[p] is not None else feature_image(features, p)
    return _Gallery(images, features, gallery_kinds(expl, features), unpushed)


def _save_image(image: torch.Tensor, path: Path) -> None:
    with atomic_path(path) as tmp:
        plt.imsave(tmp, image.numpy())


def _write_figures(
    out: Path,
    student: StudentPolicy,
    expl: TensorDictBase,
    episode: _Episode,
    gallery: _Gallery,
    metrics: dict,
    names: list[str],
) -> None:
    """The explanation and metrics as JSON, the page's figures, and ``report.json``: the action
    names used and what the gallery drew per prototype (``drawn``: the cells not left empty)."""
    write_text_atomic(out / "explanation.json", json.dumps(explanation_to_dict(expl)))
    write_text_atomic(out / "interpretability.json", json.dumps(metrics, indent=2))
    plot_assignment(student, out / "assignment", names, usage=metrics["usage"])
    drawn = plot_gallery(expl, out / "gallery", names, features=gallery.features)
    plot_timeline(expl, out / "timeline", names)
    save_episode_video(episode.frames, expl, out / "episode.gif", images=gallery.images)
    record = {"action_names": names, "gallery": {"kinds": gallery.kinds, "drawn": drawn, "unpushed": gallery.unpushed}}
    write_text_atomic(out / "report.json", json.dumps(record, indent=2))


def _run_section(run_metrics: dict) -> list[str]:
    """The reward/fidelity table: one row per policy entry that holds a ``return_mean``."""
    rows = []
    for name, res in run_metrics.items():
        if isinstance(res, dict) and "return_mean" in res:
            fid = res.get("fidelity", {})
            rows.append(
                [name, fmt(res["return_mean"]), fmt(res.get("return_se")), res.get("episodes")]
                + [fmt(fid.get(k)) for k in ("accuracy", "dataset_accuracy", "mse", "dataset_mse")]
            )
    header = ["policy", "return", "± SE", "episodes", "accuracy (own)", "accuracy (dataset)", "MSE (own)"]
    return ["<h2>Reward and fidelity</h2>", table([*header, "MSE (dataset)"], rows, "run-table")]


def _metrics_section(metrics: dict, names: Sequence[str]) -> list[str]:
    """Per-prototype usage, sharing and purity, and per-action slot orthogonality."""
    proto_rows = [
        [f"p{p}", fmt(metrics["usage"][p]), metrics["sharing"][p], fmt(metrics["purity"][p])]
        for p in range(len(metrics["usage"]))
    ]
    summary = (
        f"<p>dead prototypes: {metrics['dead'] or 'none'}; shared between actions: {metrics['shared'] or 'none'}; "
        f"assignment sharpness: {metrics['sharpness']:.3f}</p>"
    )
    proto_header = ["prototype", "usage", "actions holding it", f"purity (k={metrics['purity_k']})"]
    ortho_rows = [[names[a], fmt(v)] for a, v in enumerate(metrics["slot_orthogonality"])]
    return [
        "<h2>Interpretability metrics</h2>",
        summary,
        table(proto_header, proto_rows, "metrics"),
        table(["action", "slot orthogonality (max cosine)"], ortho_rows, "orthogonality"),
    ]


def _size_search_section(out: Path, search: dict) -> list[str]:
    """The pool size search's curve (``size_search.json``): its plot and its table."""
    plot_size_search(search, out / "size_search")
    metric = search["reference"]["metric"]
    rows = [
        [f"P{c['prototypes']}-S{c['slots']}", fmt(c[f"val_{metric}"]), "yes" if c["within_tolerance"] else "no"]
        for c in search["candidates"]
    ]
    for row, c in zip(rows, search["candidates"], strict=True):
        row += [c["epochs"], c["stopped"], f"{c['seconds']:.1f}"]
    chosen = search.get("chosen")
    size = f"P{chosen['prototypes']}-S{chosen['slots']}" if chosen else "none yet"
    ref = search["reference"]
    reference = f"{metric} {fmt(ref['value'])}, within tolerance from {fmt(ref['bound'])}"
    header = ["pool", f"held-out {metric}", "within tolerance", "epochs", "stopped", "seconds"]
    return [
        "<h2>Pool size search</h2>",
        f"<p>chosen: <b>{size}</b>; MLP head on the same latents: {html.escape(reference)}</p>",
        '<img src="size_search.png" alt="pool size search">',
        table(header, rows, "size-search"),
    ]


def _gallery_note(gallery: _Gallery) -> str:
    """What the gallery shows, said on the page: stored frames, or features, and why."""
    featured = [p for p, kind in enumerate(gallery.kinds) if kind == "features"]
    if not featured:
        return '<p id="gallery-note">Each prototype is shown by the frame stored with its state.</p>'
    which = "any prototype" if len(featured) == len(gallery.kinds) else "p" + ", p".join(map(str, featured))
    note = (
        f"The dataset stores no frame for {which} (collect with frame_size=(h, w) to keep them), so each "
        "such state is shown by its observation's features: those furthest from the dataset's mean, named, "
        "with their values and their distance from the mean in dataset standard deviations (z; red bars "
        "above the mean, blue below). Frames are not rebuilt by replaying the collection: the dataset records "
        "one collection seed for all its envs, not where each episode started."
    )
    if gallery.unpushed:
        unpushed = ", p".join(map(str, gallery.unpushed))
        note += f" p{unpushed} were not pushed onto dataset states: the nearest state in φ stands in."
    return f'<p id="gallery-note">{html.escape(note)}</p>'


def _gallery_section(expl: TensorDictBase, gallery: _Gallery, names: Sequence[str]) -> list[str]:
    """The gallery image, what it shows, and a table of how each prototype is shown."""
    protos = expl["prototypes"]
    rows = []
    for p, kind in enumerate(gallery.kinds):
        where = f"{int(protos['episode'][p])} / {int(protos['step'][p])}" if "episode" in protos.keys() else "–"
        serves = ", ".join(names[a] for a in range(len(names)) if protos["actions"][p, a]) or "no slot"
        unusual = "–"
        if kind == "features" and gallery.features is not None:
            f = gallery.features
            unusual = ", ".join(f"{f.names[i]} {float(f.z[p, i]):+.1f}σ" for i in f.top(p, 3))
        rows.append([f"p{p}", kind, where, serves, unusual])
    return [
        "<h2>Prototypes: the real training states they were pushed onto</h2>",
        _gallery_note(gallery),
        '<img src="gallery.png" alt="prototype gallery">',
        table(
            ["prototype", "shown by", "episode / step", "actions holding it", "most unusual features"], rows, "gallery"
        ),
    ]


def _decisions_section(
    out: Path, expl: TensorDictBase, frames: torch.Tensor, images: list, names: Sequence[str], decisions: int
) -> list[str]:
    """Up to ``decisions`` evenly spaced steps, each with its frame, the image of the prototype
    that drove it and its ranked prototypes, then all of them in one table."""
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
    parts.append(table(["step", "decision", "top prototypes (contribution, similarity)"], rows, "decisions"))
    return parts


def write_report(
    out_dir: str | Path,
    student: StudentPolicy,
    dataset: TeacherDataset,
    env_factory: Callable[..., EnvBase],
    *,
    teacher: Teacher | None = None,
    run_metrics: dict | None = None,
    size_search: dict | None = None,
    action_names: Sequence[str] | None = None,
    steps: int = 400,
    decisions: int = 5,
    seed: int = 20_000,
    ablation_episodes: int = 0,
    test_states: int = 5000,
) -> Path:
    """Write ``out_dir/index.html`` with its images beside it: the assignment matrix, the
    prototype gallery, the interpretability metrics, the tests of the explanations
    (faithfulness, ablation, stability, compactness), the run's reward/fidelity table
    (``run_metrics``, e.g. ``metrics.json`` of ``protopool demo``), the pool size search's
    curve (``size_search``), a timeline and a GIF of one evaluation episode, and a few of its
    decisions explained. Returns the HTML path.

    A prototype whose state has no stored frame (a dataset collected without ``frame_size``)
    is shown by its observation's features, named by the env where it names them; the page
    says which. Action names default to the env's (MuJoCo actuators, Atari's meanings).

    Args:
        out_dir: the folder to write the page, its images and ``explanation.json`` /
            ``interpretability.json`` / ``explanation_tests.json`` / ``report.json`` (the action
            names used, how the gallery showed each prototype) into (created if missing).
        student: a prototype student (SharedPWNet, PWNet, PWNetStar).
        dataset: the teacher dataset it was trained on (its prototypes' real states).
        env_factory: builds the evaluation env; called with ``from_pixels=True`` when the
            plain env renders no ``"pixels"`` (it must keep the student's observation too:
            ``make_env`` does).
        teacher: the wrapped teacher, for compactness' parameter count against it.
        run_metrics: per policy, ``return_mean``, ``return_se``, ``episodes`` and ``fidelity``.
        size_search: the record of the search that chose the student's pool size
            (``size_search.json`` of :class:`~torchrl_protopool.training.PoolSizeSearch`):
            its curve, plotted and tabled.
        action_names: figure labels per action (e.g. :data:`ACTION_NAMES`; default: the env's).
        steps: the most steps of the explained episode.
        decisions: how many of its decisions to explain in full.
        seed: the episode's reset seed (and the ablation's and tests' seed).
        ablation_episodes: paired episodes per prototype of the in-env ablation (M + 1
            evaluations); 0 leaves it out.
        test_states: the most dataset rows (whole episodes) the deletion and stability tests read.

    Raises:
        ReportError: the env drops the observation the student acts on when it renders.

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
    episode = _episode(student, env_factory, steps, seed)
    names = _action_labels(student, action_names, episode.action_names)
    expl = explain_decisions(student, episode.rollout, dataset)
    gallery = _gallery(student, dataset, expl, episode.observation_names)
    metrics = interpretability_metrics(student, dataset)
    _write_figures(out, student, expl, episode, gallery, metrics, names)
    tests = explanation_tests(
        student,
        dataset,
        env_factory,
        teacher=teacher,
        ablation_episodes=ablation_episodes,
        states=test_states,
        seed=seed,
    )
    write_text_atomic(out / "explanation_tests.json", json.dumps(tests, indent=2))
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>protopool report</title><style>{STYLE}</style>"]
    parts.append(f"</head><body><h1>Prototype student report: {html.escape(type(student).__name__)}</h1>")
    if run_metrics:
        parts += _run_section(run_metrics)
    if size_search:
        parts += _size_search_section(out, size_search)
    parts += ["<h2>Prototype assignment</h2>", '<img src="assignment.png" alt="assignment matrix">']
    parts += _gallery_section(expl, gallery, names)
    parts += _metrics_section(metrics, names)
    parts += quality_sections(out, tests, prototype_head(student).num_prototypes)
    rollout = episode.rollout
    parts += [f"<h2>An evaluation episode ({len(rollout)} steps)</h2>", '<img src="timeline.png" alt="timeline">']
    parts += ['<p><img src="episode.gif" alt="episode video"></p>', "<h2>Explained decisions</h2>"]
    parts += _decisions_section(out, expl, episode.frames, gallery.images, names, decisions)
    parts.append("</body></html>")
    page = out / "index.html"
    write_text_atomic(page, "\n".join(parts))
    return page
