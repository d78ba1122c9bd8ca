"""Per-epoch schedules of the distillation: Gumbel-softmax sharpening and projection."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GumbelSchedule", "ProjectionSchedule"]


@dataclass(frozen=True)
class GumbelSchedule:
    """Logit scale and temperature of the slot assignment's Gumbel-softmax per epoch.

    As the reference runs it: ``scale(e) = max_scale · sqrt(e / warmup)`` for ``e < warmup``
    then ``max_scale`` (floored at 1, so epoch 0 is a plain softmax of the logits), i.e.
    the paper's temperature 1 → 1/1000 over 30 epochs; ``tau`` starts at ``tau_start`` and is
    multiplied by ``tau_decay`` every ``tau_every`` epochs while it is above ``tau_min``.

    Examples:
        >>> s = GumbelSchedule()
        >>> s(0), s(30)
        ((1.0, 1.0), (1000.0, 0.512))
    """

    max_scale: float = 1000.0
    warmup: int = 30
    tau_start: float = 1.0
    tau_decay: float = 0.8
    tau_every: int = 8
    tau_min: float = 0.3

    def __call__(self, epoch: int) -> tuple[float, float]:
        scale = self.max_scale * math.sqrt(min(epoch, self.warmup) / self.warmup) if self.warmup else self.max_scale
        tau = self.tau_start
        for _ in range(epoch // self.tau_every):
            if tau <= self.tau_min:
                break
            tau *= self.tau_decay
        return max(1.0, scale), tau


@dataclass(frozen=True)
class ProjectionSchedule:
    """Epochs after which prototypes are projected onto their nearest training state.

    Default as the reference: every 2 epochs from epoch 10, up to the last epoch before the
    frozen phase (epochs 10, 12, …, 78 for 100 epochs with the last 20 frozen). ``stop``
    bounds it explicitly. ``final_only`` projects once, after the last epoch (PW-Net*).
    """

    start: int = 10
    every: int = 2
    stop: int | None = None
    final_only: bool = False

    def epochs(self, num_epochs: int, freeze_last: int) -> list[int]:
        if self.final_only:
            return [num_epochs - 1]
        stop = self.stop if self.stop is not None else num_epochs - freeze_last - 2
        return list(range(self.start, min(stop, num_epochs - 1) + 1, self.every))
