"""Per-epoch schedules of the distillation: Gumbel-softmax sharpening and the push of
prototypes onto real states."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["GumbelSchedule", "PushSchedule", "push_plan"]


@dataclass(frozen=True)
class GumbelSchedule:
    """Logit scale and temperature of the slot assignment's Gumbel-softmax per epoch.

    The paper anneals the temperature 1 → 1/1000 over 30 epochs; the reference runs it as
    ``scale(e) = max_scale · sqrt(e / warmup)`` (``shape="sqrt"``, the default), floored at 1
    so that epoch 0 is a plain softmax of the logits. That is already a scale of 183 at
    epoch 1: the assignment is nearly hard after one epoch, and the initial logits mostly
    decide it. ``shape="geometric"`` anneals at a constant rate,
    ``scale(e) = max_scale ** (e / warmup)`` (3.0 at epoch 5, 10 at epoch 10), which leaves
    the assignment some epochs to learn. Both reach ``max_scale`` at ``warmup``. ``tau``
    starts at ``tau_start`` and is multiplied by ``tau_decay`` every ``tau_every`` epochs
    while it is above ``tau_min``.

    Examples:
        >>> s = GumbelSchedule()
        >>> s(0)  # (scale, tau) at epoch 0
        (1.0, 1.0)
        >>> scale, tau = s(30)
        >>> scale, round(tau, 3)
        (1000.0, 0.512)
    """

    max_scale: float = 1000.0
    warmup: int = 30
    tau_start: float = 1.0
    tau_decay: float = 0.8
    tau_every: int = 8
    tau_min: float = 0.3
    shape: str = "sqrt"

    def __post_init__(self) -> None:
        if self.shape not in ("geometric", "sqrt"):
            raise ValueError(f"GumbelSchedule shape must be 'geometric' or 'sqrt', got {self.shape!r}.")

    def __call__(self, epoch: int) -> tuple[float, float]:
        progress = min(epoch, self.warmup) / self.warmup if self.warmup else 1.0
        if self.shape == "sqrt":
            scale = self.max_scale * math.sqrt(progress)
        else:
            scale = self.max_scale**progress
        tau = self.tau_start
        for _ in range(epoch // self.tau_every):
            if tau <= self.tau_min:
                break
            tau *= self.tau_decay
        return max(1.0, scale), tau


@dataclass(frozen=True)
class PushSchedule:
    """Epochs after which prototypes are pushed onto their nearest training state
    (:func:`~torchrl_protopool.training.push_prototypes`; the paper calls it projection).

    Default as the reference: every 2 epochs from epoch 10 (10, 12, …, 78 for 100 epochs
    with the last 20 frozen), plus always once after the last epoch before the frozen
    phase (79), so that the prototypes the kept model uses are real training states (the
    reference trains its prototypes one more epoch after its last push). ``stop`` bounds
    the periodic part. ``final_only`` keeps only that last push (PW-Net*).
    """

    start: int = 10
    every: int = 2
    stop: int | None = None
    final_only: bool = False

    def epochs(self, num_epochs: int, freeze_last: int) -> list[int]:
        last_free = num_epochs - freeze_last - 1
        if last_free < 0:
            return []
        if self.final_only:
            return [last_free]
        stop = min(self.stop if self.stop is not None else last_free - 1, last_free)
        return sorted({*range(self.start, stop + 1, self.every), last_free})


def push_plan(config: Any, movable: bool, final_only: bool = False) -> tuple[set[int], int]:
    """``(push epochs, first keepable epoch)`` of a run with ``config`` (a
    :class:`~torchrl_protopool.training.DistillConfig`): no push where the prototypes do not
    move (``movable=False``: PW-Net, BC-MLP), only the last one for ``final_only`` (PW-Net*);
    the kept model is from an epoch after the last push and in the frozen phase.

    Examples:
        >>> from torchrl_protopool.training import DistillConfig
        >>> pushes, first = push_plan(DistillConfig(epochs=10, freeze_last=2), movable=True, final_only=True)
        >>> sorted(pushes), first
        ([7], 8)
    """
    push = dataclasses.replace(config.push, final_only=True) if final_only else config.push
    epochs = set(push.epochs(config.epochs, config.freeze_last)) if movable else set()
    return epochs, max(max(epochs, default=-1) + 1, config.epochs - config.freeze_last)
