"""Atomic checkpoint writes and loads that fail with an explanation, not a pickle trace."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint"]


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt or of the wrong kind."""


def save_checkpoint(state: dict[str, Any], path: str | Path) -> None:
    """Write ``state`` to ``path`` through a temporary file, so an interruption never
    leaves a half-written checkpoint behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, required: Iterable[str] = (), what: str = "checkpoint") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` and check it holds ``required``.

    Raises:
        CheckpointError: the file is absent, unreadable, or lacks one of the required entries.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} not found at {path}: pass the path of a file written by torchrl_protopool.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several unrelated types for a corrupt file
        raise CheckpointError(
            f"{what} at {path} is corrupt or not a torch checkpoint ({type(err).__name__}: {err}). "
            "Delete it and re-run the step that writes it (training resumes from scratch)."
        ) from err
    if not isinstance(state, dict):
        raise CheckpointError(f"{what} at {path} holds a {type(state).__name__}, expected a dict.")
    missing = [key for key in required if key not in state]
    if missing:
        raise CheckpointError(
            f"{what} at {path} lacks {missing} (it has {sorted(state)}): is it a file of another kind?"
        )
    return state
