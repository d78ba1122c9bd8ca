"""What watches the distillation loop: ops a user or a driver attaches at named points (the
names of TorchRL's ``Trainer.register_op`` where they fit), and the TorchRL logger it writes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger

__all__ = ["HOOKS", "Hooks", "make_logger"]

#: where :meth:`~torchrl_protopool.training.Distiller.register_op` attaches an op, and what the op is called with
HOOKS = {
    "pre_epoch": "op(epoch): before the epoch's optimiser steps",
    "post_loss": "op(terms) -> terms | None: each step, the loss terms (name → tensor) before backward",
    "post_optim": "op(): after each optimiser step",
    "post_steps": "op(epoch): after the epoch's optimiser steps, before the push and validation",
    "post_epoch": "op(stats): after the epoch's record (the history row) is logged and checkpointed",
}


class Hooks:
    """The ops registered at each of :data:`HOOKS`, called in registration order."""

    def __init__(self) -> None:
        self._ops: dict[str, list[tuple[Callable, dict]]] = {name: [] for name in HOOKS}

    def register(self, dest: str, op: Callable, **kwargs) -> None:
        if dest not in HOOKS:
            raise ValueError(f"unknown hook {dest!r}: use one of {', '.join(HOOKS)}.")
        self._ops[dest].append((op, kwargs))

    def __call__(self, dest: str, *args) -> Any:
        """Call ``dest``'s ops; returns the first argument, or what the last ``post_loss``
        op returned in its place (those ops may replace the terms)."""
        out = args[0] if args else None
        for op, kwargs in self._ops[dest]:
            result = op(*args, **kwargs)
            if dest == "post_loss" and result is not None:
                out = result
                args = (result,)
        return out


def make_logger(logger: str | Logger | None, out_dir: Path | None) -> Logger | None:
    """``logger`` as a TorchRL logger: ``"csv"`` or ``"tensorboard"`` under ``out_dir/logs``."""
    if logger is None or isinstance(logger, Logger):
        return logger
    log_dir = str(out_dir / "logs") if out_dir is not None else "logs"
    if logger == "csv":
        return CSVLogger(exp_name="distill", log_dir=log_dir)
    if logger == "tensorboard":
        return TensorboardLogger(exp_name="distill", log_dir=log_dir)
    raise ValueError(f"logger must be 'csv', 'tensorboard', a torchrl Logger or None, got {logger!r}.")
