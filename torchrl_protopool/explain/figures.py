"""Figures people look at: assignment matrix, prototype gallery, decision timeline, video, and
the explanation tests' deletion curve and ablation bars.

Each ``plot_*`` writes ``<stem>.png`` and ``<stem>.svg`` and returns the data it drew, so
tests check the figure's content, not only that a file exists. Sizes grow with the numbers of
actions and prototypes (and stop at a cap) at fixed font sizes, so 17 actions and 64 prototypes
read as well as 4 and 8.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib import animation
from tensordict import TensorDictBase

from torchrl_protopool.checkpoint import atomic_path
from torchrl_protopool.explain.explanation import prototype_head
from torchrl_protopool.modules.policy import StudentPolicy

__all__ = [
    "PrototypeFeatures",
    "feature_image",
    "gallery_kinds",
    "plot_ablation",
    "plot_assignment",
    "plot_deletion_curve",
    "plot_gallery",
    "plot_online_rounds",
    "plot_size_search",
    "plot_timeline",
    "prototype_images",
    "save_episode_video",
]

#: the widest and tallest figure, in inches (at 110 dpi: about 1980 × 2640 px)
MAX_WIDTH, MAX_HEIGHT = 18.0, 24.0


def _savefig(fig: plt.Figure, path: Path, **kwargs) -> None:
    """``fig.savefig`` through a temporary beside ``path``: a kill never leaves half an image.
    SVG text stays text (not glyph paths): smaller files, and several times faster to write
    for a gallery of many labelled cells."""
    with atomic_path(path) as tmp, plt.rc_context({"svg.fonttype": "none"}):
        fig.savefig(tmp, **kwargs)


def _save(fig: plt.Figure, stem: Path) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    _savefig(fig, stem.with_suffix(".png"), dpi=110)
    _savefig(fig, stem.with_suffix(".svg"))
    plt.close(fig)


def _size(width: float, height: float) -> tuple[float, float]:
    return min(width, MAX_WIDTH), min(height, MAX_HEIGHT)


def _names(names: Sequence[str] | None, n: int, prefix: str) -> list[str]:
    return list(names) if names is not None else [f"{prefix} {a}" for a in range(n)]


def _short(text: str, most: int = 18) -> str:
    return text if len(text) <= most else text[: most - 1] + "…"


def _middle(text: str, most: int) -> str:
    """``text`` cut in its middle: feature names differ at both ends (``left_hip_x vel``)."""
    if len(text) <= most:
        return text
    head = (most - 1) // 2
    return text[:head] + "…" + text[len(text) - (most - 1 - head) :]


def _colours(n: int) -> list:
    """One colour per action: matplotlib's 10-colour cycle, ``tab20`` beyond, then repeated."""
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(a % cmap.N) for a in range(n)]


def _assignment_tensor(student: StudentPolicy) -> torch.Tensor:
    """[N, M, K] 0/1: slot k of action n holds prototype m (the argmax of the learned assignment)."""
    head = prototype_head(student)
    held = head.assigned_prototypes()  # [N, K], -1 for an empty slot
    matrix = torch.zeros(head.num_actions, head.num_prototypes, head.num_slots)
    for a in range(head.num_actions):
        for s in range(head.num_slots):
            if held[a, s] >= 0:
                matrix[a, held[a, s], s] = 1.0
    return matrix


def plot_assignment(
    student: StudentPolicy,
    stem: str | Path,
    action_names: Sequence[str] | None = None,
    usage: Sequence[float] | None = None,
) -> torch.Tensor:
    """The prototype–slot assignment (the paper's Figure 2, folded into one matrix so that it
    reads at 17 actions × 64 prototypes): prototypes as rows (most used first, with their usage,
    when ``usage`` is given), actions as columns, a cell shaded by how many of the action's slots
    hold the prototype and labelled with those slots' numbers. Returns the drawn [N, M, K] 0/1
    matrix (the argmax of the learned assignment)."""
    matrix = _assignment_tensor(student)
    n, m, k = matrix.shape
    names = _names(action_names, n, "action")
    order = sorted(range(m), key=lambda p: -usage[p]) if usage is not None else list(range(m))
    counts = matrix.sum(-1).T[order]  # [M, N] slots of each action holding each prototype
    fig, ax = plt.subplots(figsize=_size(max(4.5, 2.0 + 0.45 * n), 1.8 + 0.24 * m))
    ax.imshow(counts.numpy(), cmap="Blues", vmin=0, vmax=max(k, 1) * 1.25, aspect="auto")
    for row, p in enumerate(order):
        for a in range(n):
            slots = [str(s + 1) for s in range(k) if matrix[a, p, s]]
            if slots:
                ax.text(a, row, ",".join(slots), ha="center", va="center", fontsize=7)
    ax.set_xticks(
        range(n), [_short(x) for x in names], fontsize=8, rotation=45 if n > 4 else 0, ha="right" if n > 4 else "center"
    )
    labels = [f"p{p}" + (f" ({usage[p]:.0%})" if usage is not None else "") for p in order]
    ax.set_yticks(range(m), labels, fontsize=7)
    ax.set_xticks(np.arange(-0.5, n), minor=True)
    ax.set_yticks(np.arange(-0.5, m), minor=True)
    ax.grid(which="minor", color="#ddd", linewidth=0.5)
    ax.tick_params(which="minor", length=0)
    order_note = "\n(prototypes by usage, most used first)" if usage is not None else ""
    ax.set_title(f"the slots (1–{k}) of each action that hold each prototype{order_note}", fontsize=8)
    fig.tight_layout()
    _save(fig, Path(stem))
    return matrix


@dataclass
class PrototypeFeatures:
    """A prototype's state when no frame of it is stored: per prototype, its observation's
    features in standard deviations from the dataset's mean (``z`` [M, F]), their values
    (``raw`` [M, F]) and the features' names (F)."""

    z: torch.Tensor
    raw: torch.Tensor
    names: list[str]

    def top(self, p: int, k: int) -> list[int]:
        """Prototype ``p``'s ``k`` features furthest from the dataset's mean, furthest first."""
        return self.z[p].abs().topk(min(k, self.z.shape[1])).indices.tolist()


def _draw_features(ax: plt.Axes, features: PrototypeFeatures, p: int, top: int, compact: bool = False) -> None:
    """Prototype ``p``'s most unusual features, furthest first: per row its name, value and z
    (its distance from the dataset's mean in dataset standard deviations; ``compact``: name and
    value only) on the left, a bar of |z| on the right (red above the mean, blue below). The
    labels lie inside the axes, so a small cell needs no margin for them."""
    idx = features.top(p, top)
    z = features.z[p, idx].tolist()
    lim = max(1.0, max(abs(v) for v in z))
    ax.barh(range(len(idx)), [abs(v) for v in z], color=["C3" if v > 0 else "C0" for v in z], height=0.7)
    for row, (i, v) in enumerate(zip(idx, z, strict=True)):
        label = f"{_middle(features.names[i], 13 if compact else 17)} = {float(features.raw[p, i]):.3g}"
        ax.text(-1.6 * lim, row, label if compact else f"{label} ({v:+.1f}σ)", va="center", fontsize=6)
    ax.axvline(0, color="#555", linewidth=0.6)
    ax.set_xlim(-1.6 * lim, 1.02 * lim)  # the left 60 %: the labels
    ax.set_ylim(len(idx) - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    for side in ("top", "right", "left", "bottom"):
        ax.spines[side].set_visible(False)


def feature_image(features: PrototypeFeatures, p: int, top: int = 8) -> torch.Tensor:
    """Prototype ``p``'s feature bars as an [H, W, 3] uint8 image, for where a frame would go
    (the explained decisions, the episode's GIF)."""
    fig, ax = plt.subplots(figsize=(3.2, 2.4), dpi=100)
    _draw_features(ax, features, p, top)
    ax.set_title(f"p{p}: its state's features (no frame stored)", fontsize=7)
    fig.tight_layout()
    fig.canvas.draw()
    image = torch.from_numpy(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return image


def prototype_images(explanation: TensorDictBase) -> list[torch.Tensor | None]:
    """Per prototype, an [H, W, 3] uint8 image of its real training state: for pixel
    observations the stacked frames side by side (what the network saw), otherwise the frame
    stored at collection; ``None`` when the dataset kept neither (collect with ``frame_size``)."""
    protos = explanation["prototypes"]
    if "stack" in protos.keys():
        stack = protos["stack"].float()  # [M, C, H, W] in [0, 1]
        strip = torch.cat(stack.unbind(1), dim=-1)  # [M, H, C·W]
        gray = (strip.clamp(0, 1) * 255).round().byte()
        return list(gray.unsqueeze(-1).expand(*gray.shape, 3).unbind(0))
    if "frame" in protos.keys():
        return list(protos["frame"].unbind(0))
    return [None] * protos.batch_size[0]


def gallery_kinds(explanation: TensorDictBase, features: PrototypeFeatures | None = None) -> list[str]:
    """Per prototype, how :func:`plot_gallery` shows it: ``"frame"`` (its stored frame or
    stacked frames), ``"features"`` (bars of its observation's features) or ``"none"``."""
    images = prototype_images(explanation)
    return ["frame" if img is not None else "features" if features is not None else "none" for img in images]


def _serves(protos: TensorDictBase, p: int, names: list[str], most: int = 2) -> str:
    """The actions prototype ``p`` serves, the first ``most`` named and the rest counted."""
    served = [names[a] for a in range(len(names)) if protos["actions"][p, a]]
    if not served:
        return "no slot"
    shown = ", ".join(_short(x, 14) for x in served[:most])
    return shown + (f" +{len(served) - most}" if len(served) > most else "")


def plot_gallery(
    explanation: TensorDictBase,
    stem: str | Path,
    action_names: Sequence[str] | None = None,
    features: PrototypeFeatures | None = None,
) -> int:
    """A gallery of the prototypes: the real state each was pushed onto, labelled with its
    dataset episode/step and the actions it serves. A state is shown by its stored frame (or
    stacked frames), else by ``features``: bars of its observation's features furthest from
    the dataset's mean, named, with their values. Returns the number of cells that show their
    prototype (a frame or bars; see :func:`gallery_kinds`)."""
    protos = explanation["prototypes"]
    m = protos.batch_size[0]
    images = prototype_images(explanation)
    names = _names(action_names, protos["actions"].shape[-1], "a")
    cols = min(m, 4 if m <= 24 else 6)
    rows = -(-m // cols)
    cell = 10.4 / max(cols, 4)  # the page is about 11 in wide: cells shrink as columns are added
    width, height = _size(cell * cols, cell * 0.95 * rows)
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    drawn = 0
    for p, ax in enumerate(axes.flat):
        ax.axis("off")
        if p >= m:
            continue
        if images[p] is not None:
            ax.imshow(images[p].numpy())
            drawn += 1
        elif features is not None:
            ax.axis("on")
            _draw_features(ax, features, p, 8 if cols <= 4 else 5, compact=cols > 4)
            drawn += 1
        else:
            ax.text(0.5, 0.5, "no frame stored\n(collect with frame_size)", ha="center", va="center", fontsize=7)
        where = f"ep {int(protos['episode'][p])}, step {int(protos['step'][p])}" if "episode" in protos.keys() else ""
        ax.set_title(f"p{p}: {_serves(protos, p, names)}\n{where}", fontsize=8 if cols <= 4 else 7)
    # fixed margins: tight_layout measures every text of every cell, seconds at 64 prototypes
    title = 0.42 / height  # two title lines above the first row, in figure fractions
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=1 - title, wspace=0.06, hspace=0.42)
    _save(fig, Path(stem))
    return drawn


def plot_timeline(
    explanation: TensorDictBase, stem: str | Path, action_names: Sequence[str] | None = None
) -> torch.Tensor:
    """Per step of an episode, the prototype that drove the decision most, coloured by the
    action taken (legend beside the plot). Returns the [T] dominant prototype indices drawn."""
    states = explanation["states"]
    dominant = states["decision_prototypes"][:, 0]
    decision = states["decision"]
    n = states["output"].shape[-1]
    m = explanation["prototypes"].batch_size[0]
    names = _names(action_names, n, "action")
    fig, ax = plt.subplots(figsize=_size(9.5, 2.4 + 0.08 * m))
    colours = _colours(n)
    for a in range(n):
        at = (decision == a).nonzero().reshape(-1)
        if len(at):
            ax.scatter(at.numpy(), dominant[at].numpy(), s=8, color=colours[a], label=_short(names[a]))
    ax.set_xlabel("step")
    ax.set_ylabel("dominant prototype")
    ticks = range(0, m, max(1, math.ceil(m / 32)))  # at most 32 labels
    ax.set_yticks(list(ticks), [f"p{p}" for p in ticks], fontsize=7)
    ax.set_ylim(-0.5, m - 0.5)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=2, ncol=1 if n <= 12 else 2)
    ax.set_title("which prototype drove each decision", fontsize=10)
    fig.tight_layout()
    _save(fig, Path(stem))
    return dominant


def save_episode_video(
    frames: torch.Tensor,
    explanation: TensorDictBase,
    path: str | Path,
    fps: int = 15,
    every: int = 2,
    images: Sequence[torch.Tensor | None] | None = None,
) -> int:
    """An animated GIF: the live frame beside the image of the prototype that drove the
    decision at that step (``images`` per prototype, by default :func:`prototype_images`; a
    prototype without one is named on a blank panel). ``frames`` is [T, H, W, 3] uint8;
    returns the frames written."""
    dominant = explanation["states"]["decision_prototypes"][:, 0]
    images = list(images) if images is not None else prototype_images(explanation)
    steps = list(range(0, len(frames), every))
    fig, (live, proto) = plt.subplots(1, 2, figsize=(6, 2.6))
    for ax in (live, proto):
        ax.axis("off")
    shown_live = live.imshow(frames[0].numpy())
    blank = np.full((*frames.shape[1:3], 3), 255, dtype=np.uint8)
    shown_proto = proto.imshow(blank)
    title = proto.set_title("", fontsize=8)

    def update(i: int):
        t = steps[i]
        p = int(dominant[t])
        shown_live.set_data(frames[t].numpy())
        img = images[p].numpy() if images[p] is not None else blank
        shown_proto.set_data(img)
        shown_proto.set_extent((-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
        proto.set_xlim(-0.5, img.shape[1] - 0.5)
        proto.set_ylim(img.shape[0] - 0.5, -0.5)
        title.set_text(f"step {t}: prototype p{p}" + ("" if images[p] is not None else " (no image)"))
        return shown_live, shown_proto, title

    anim = animation.FuncAnimation(fig, update, frames=len(steps), blit=False)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        anim.save(str(tmp), writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return len(steps)


def plot_deletion_curve(curve: dict, stem: str | Path) -> dict[str, list[float]]:
    """Deletion faithfulness (:func:`~torchrl_protopool.explain.deletion_curve`'s result): the
    agreement (accuracy, or MSE for a continuous student) with the student's own action after
    removing the k prototypes the explanation names, against k random ones; dashed, the same
    against the teacher's labels; the area ratio in the title. Returns the drawn student curves."""
    fig, ax = plt.subplots(figsize=(6.0, 3.4))
    ks = curve["ks"]
    for which, colour in (("explanation", "C3"), ("random", "C0")):
        for target, style in (("student", "-"), ("teacher", "--")):
            values = curve[which][target]
            if values is not None:
                ax.plot(ks, values, style, color=colour, marker="o", markersize=3, label=f"{which} vs {target}")
    ax.set_xlabel("prototypes removed (k)")
    ax.set_ylabel(f"{curve['metric']} after removal")
    ratio = curve["ratio"]["student"]
    better = "below 1 is faithful" if curve["metric"] == "accuracy" else "above 1 is faithful"
    shown = "–" if ratio is None else f"{ratio:.2f}"
    ax.set_title(f"deletion: area ratio explanation / random = {shown} ({better})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, Path(stem))
    return {which: curve[which]["student"] for which in ("explanation", "random")}


def plot_ablation(result: dict, stem: str | Path) -> list[tuple[int, float, float]]:
    """In-env ablation (:func:`~torchrl_protopool.explain.ablation_returns`' result): per
    prototype, the mean return lost without it, ± its standard error. Returns the drawn
    ``(prototype, drop_mean, drop_se)``."""
    drawn = [(a["prototype"], a["drop_mean"], a["drop_se"]) for a in result["ablations"]]
    m = len(drawn)
    fig, ax = plt.subplots(figsize=_size(max(5.0, 1.5 + 0.2 * m), 3.2))
    se = [s if s is not None and math.isfinite(s) else 0.0 for _, _, s in drawn]
    ax.bar(range(m), [d for _, d, _ in drawn], yerr=se, capsize=2, color="C1")
    ax.axhline(0, color="#555", linewidth=0.6)
    ax.set_xticks(range(m), [f"p{p}" for p, _, _ in drawn], fontsize=7, rotation=90 if m > 24 else 0)
    ax.set_ylabel("return drop (± SE)")
    n, base = result["episodes"], result["baseline"]["return_mean"]
    plural = "s" if n != 1 else ""
    ax.set_title(
        f"return lost without each prototype\n({n} paired episode{plural}; return as it is {base:.4g})", fontsize=9
    )
    fig.tight_layout()
    _save(fig, Path(stem))
    return drawn


def plot_online_rounds(rounds: list[dict], path: str | Path) -> None:
    """Student return (± SE) per DAgger round, from ``OnlineDistiller.rounds`` or ``online.json``."""
    fig, ax = plt.subplots(figsize=(5, 3))
    x = [r["round"] for r in rounds]
    y = [r["return_mean"] for r in rounds]
    err = [r["return_se"] if r["return_se"] is not None and math.isfinite(r["return_se"]) else 0 for r in rounds]
    ax.errorbar(x, y, yerr=err, marker="o", capsize=3)
    ax.set_xlabel("DAgger round")
    ax.set_ylabel("student return (± SE)")
    fig.tight_layout()
    _savefig(fig, Path(path), dpi=110)
    plt.close(fig)


def plot_size_search(search: dict, stem: str | Path) -> list[tuple[str, float, float]]:
    """The curve of a pool size search (``PoolSizeSearch``'s ``size_search.json``): per
    candidate, smallest first, its held-out accuracy (or MSE) against the MLP head's (dashed)
    and the tolerance's bound (dotted), filled where it is within tolerance, the chosen one
    starred; and the seconds it trained.
    Returns the drawn ``(label, value, seconds)`` per candidate, e.g. ``("P8-S2", 0.97, 4.1)``."""
    metric = search["reference"]["metric"]
    drawn = [(f"P{c['prototypes']}-S{c['slots']}", c[f"val_{metric}"], c["seconds"]) for c in search["candidates"]]
    x = list(range(len(drawn)))
    fig, (ax, ax_time) = plt.subplots(1, 2, figsize=(9, 3.2))
    ax.plot(x, [v for _, v, _ in drawn], color="C0", zorder=1)
    within = [c["within_tolerance"] for c in search["candidates"]]
    ax.scatter(x, [v for _, v, _ in drawn], c=["C0" if w else "white" for w in within], edgecolors="C0", zorder=2)
    ax.axhline(search["reference"]["value"], color="gray", linestyle="--", label="MLP head")
    ax.axhline(search["reference"]["bound"], color="gray", linestyle=":", label="tolerance")
    chosen = search.get("chosen")
    if chosen is not None:
        at = [label for label, _, _ in drawn].index(f"P{chosen['prototypes']}-S{chosen['slots']}")
        ax.scatter([at], [drawn[at][1]], marker="*", s=200, color="C1", zorder=3, label="chosen")
    ax.set_ylabel(f"held-out {metric}")
    ax.legend(fontsize=8)
    ax_time.bar(x, [t for _, _, t in drawn], color="C2")
    ax_time.set_ylabel("seconds")
    for a in (ax, ax_time):
        a.set_xticks(x, [label for label, _, _ in drawn], rotation=45, fontsize=8)
        a.set_xlabel("pool (prototypes P, slots S)")
    fig.tight_layout()
    _save(fig, Path(stem))
    return drawn
