"""Figures people look at: assignment matrix, prototype gallery, decision timeline, video.

Each ``plot_*`` writes ``<stem>.png`` and ``<stem>.svg`` and returns the data it drew, so
tests check the figure's content, not only that a file exists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from matplotlib import animation
from tensordict import TensorDictBase

from torchrl_protopool.checkpoint import atomic_path
from torchrl_protopool.explain.explanation import prototype_head
from torchrl_protopool.modules.policy import StudentPolicy

__all__ = [
    "plot_assignment",
    "plot_gallery",
    "plot_online_rounds",
    "plot_size_search",
    "plot_timeline",
    "prototype_images",
    "save_episode_video",
]


def _savefig(fig: plt.Figure, path: Path, **kwargs) -> None:
    """``fig.savefig`` through a temporary beside ``path``: a kill never leaves half an image."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)


def _save(fig: plt.Figure, stem: Path) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    _savefig(fig, stem.with_suffix(".png"), dpi=110)
    _savefig(fig, stem.with_suffix(".svg"))
    plt.close(fig)


def plot_assignment(
    student: StudentPolicy, stem: str | Path, action_names: Sequence[str] | None = None
) -> torch.Tensor:
    """The prototype–slot assignment matrix per action (the paper's Figure 2): one panel per
    action, prototypes as rows, slots as columns, a filled cell where the slot holds the
    prototype. Returns the drawn [N, M, K] 0/1 matrix (the argmax of the learned assignment)."""
    head = prototype_head(student)
    n, m, k = head.num_actions, head.num_prototypes, head.num_slots
    held = head.assigned_prototypes()  # [N, K]
    matrix = torch.zeros(n, m, k)
    for a in range(n):
        for s in range(k):
            if held[a, s] >= 0:
                matrix[a, held[a, s], s] = 1.0
    names = list(action_names) if action_names is not None else [f"action {a}" for a in range(n)]
    fig, axes = plt.subplots(1, n, figsize=(1.1 * k * n + 1.5, 0.35 * m + 1.6), squeeze=False)
    for a, ax in enumerate(axes[0]):
        ax.imshow(matrix[a].numpy(), cmap="Blues", vmin=0, vmax=1, aspect="auto")
        ax.set_title(names[a], fontsize=9)
        ax.set_xticks(range(k), [f"slot {s + 1}" for s in range(k)], fontsize=7)
        ax.set_yticks(range(m), [f"p{p}" for p in range(m)] if a == 0 else [""] * m, fontsize=7)
    fig.suptitle("prototype assignment (argmax over prototypes per slot)", fontsize=10)
    fig.tight_layout()
    _save(fig, Path(stem))
    return matrix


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


def plot_gallery(explanation: TensorDictBase, stem: str | Path, action_names: Sequence[str] | None = None) -> int:
    """A gallery of the prototypes: the real state each was pushed onto (its frame),
    labelled with its dataset episode/step and the actions it serves. Returns the number
    of images drawn."""
    protos = explanation["prototypes"]
    m = protos.batch_size[0]
    images = prototype_images(explanation)
    n_actions = protos["actions"].shape[-1]
    names = list(action_names) if action_names is not None else [f"a{a}" for a in range(n_actions)]
    cols = min(m, 4)
    rows = -(-m // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.4 * rows), squeeze=False)
    drawn = 0
    for p, ax in enumerate(axes.flat):
        ax.axis("off")
        if p >= m:
            continue
        if images[p] is not None:
            ax.imshow(images[p].numpy())
            drawn += 1
        serves = ", ".join(names[a] for a in range(n_actions) if protos["actions"][p, a]) or "no slot"
        where = f"ep {int(protos['episode'][p])}, step {int(protos['step'][p])}" if "episode" in protos.keys() else ""
        ax.set_title(f"p{p}: {serves}\n{where}", fontsize=8)
    fig.tight_layout()
    _save(fig, Path(stem))
    return drawn


def plot_timeline(
    explanation: TensorDictBase, stem: str | Path, action_names: Sequence[str] | None = None
) -> torch.Tensor:
    """Per step of an episode, the prototype that drove the decision most, coloured by the
    action taken. Returns the [T] dominant prototype indices drawn."""
    states = explanation["states"]
    dominant = states["decision_prototypes"][:, 0]
    decision = states["decision"]
    n = states["output"].shape[-1]
    names = list(action_names) if action_names is not None else [f"action {a}" for a in range(n)]
    fig, ax = plt.subplots(figsize=(8, 2.8))
    for a in range(n):
        at = (decision == a).nonzero().reshape(-1)
        if len(at):
            ax.scatter(at.numpy(), dominant[at].numpy(), s=8, label=names[a])
    ax.set_xlabel("step")
    ax.set_ylabel("dominant prototype")
    ax.set_yticks(range(explanation["prototypes"].batch_size[0]))
    ax.legend(fontsize=7, loc="upper right", markerscale=2)
    ax.set_title("which prototype drove each decision", fontsize=10)
    fig.tight_layout()
    _save(fig, Path(stem))
    return dominant


def save_episode_video(
    frames: torch.Tensor, explanation: TensorDictBase, path: str | Path, fps: int = 15, every: int = 2
) -> int:
    """An animated GIF: the live frame beside the frame of the prototype that drove the
    decision at that step. ``frames`` is [T, H, W, 3] uint8; returns the frames written."""
    dominant = explanation["states"]["decision_prototypes"][:, 0]
    images = prototype_images(explanation)
    steps = list(range(0, len(frames), every))
    fig, (live, proto) = plt.subplots(1, 2, figsize=(6, 2.6))
    for ax in (live, proto):
        ax.axis("off")
    shown_live = live.imshow(frames[0].numpy())
    first = images[int(dominant[0])]
    shown_proto = proto.imshow(first.numpy() if first is not None else frames[0].numpy() * 0)
    title = proto.set_title("", fontsize=8)

    def update(i: int):
        t = steps[i]
        shown_live.set_data(frames[t].numpy())
        img = images[int(dominant[t])]
        if img is not None:
            shown_proto.set_data(img.numpy())
        title.set_text(f"step {t}: prototype p{int(dominant[t])}")
        return shown_live, shown_proto, title

    anim = animation.FuncAnimation(fig, update, frames=len(steps), blit=False)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        anim.save(str(tmp), writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return len(steps)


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
