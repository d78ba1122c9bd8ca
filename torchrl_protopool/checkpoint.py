"""The library's one checkpoint format: atomic writes, ``weights_only`` loads, clear errors.

Every file the library writes with :func:`save_checkpoint` (a student, a distillation run's
resume state, a PPO teacher, a PPO training run's resume state) is one dict::

    {"format": "torchrl_protopool.checkpoint", "version": 1, "kind": "student",
     "config": {...JSON-able settings that rebuild the object...},
     "state": {...state dicts and tensors...}}

:func:`load_checkpoint` reads it with ``torch.load(weights_only=True)`` (a crafted pickle
cannot run code) onto ``map_location`` (a GPU-trained student loads on a CPU-only
machine), and refuses a file of another kind, or of a newer version, with a message that
says what to do. ``sha256`` is a digest of the config and of every tensor's bytes: a file
whose bytes changed (a bad copy, a flipped bit) is refused, and so is one holding NaN or inf
weights (a diverged run), naming the tensor. Files written before the format was versioned (a dict with ``"config"``
and the state entries side by side) still load, with a :class:`DeprecationWarning`, for
one release.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from torchrl_protopool.errors import ProtopoolError

__all__ = [
    "FORMAT",
    "KINDS",
    "VERSION",
    "Checkpoint",
    "CheckpointError",
    "atomic_path",
    "digest",
    "load_checkpoint",
    "save_checkpoint",
    "write_text_atomic",
]

FORMAT = "torchrl_protopool.checkpoint"
VERSION = 1
Kind = Literal["student", "distiller", "teacher", "ppo_trainer"]
KINDS: tuple[str, ...] = ("student", "distiller", "teacher", "ppo_trainer")
_WRITTEN_BY = {
    "student": "Distiller.fit() or StudentPolicy.save()",
    "distiller": "Distiller.fit() (out_dir/checkpoint.pt)",
    "teacher": "`protopool train-teacher` (OUT/teacher.pt)",
    "ppo_trainer": "`protopool train-teacher` (OUT/checkpoint.pt)",
}


#: an entry that identifies each kind's files from before the versioned format
_LEGACY_MARKERS = {"student": "head", "teacher": "actor", "ppo_trainer": "optim"}


class CheckpointError(ProtopoolError, RuntimeError):
    """A checkpoint is missing, truncated, corrupt, of another kind or of another version."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: what it is (``kind``, ``version``), the settings that rebuild
    its object (``config``) and its tensors (``state``)."""

    kind: str
    config: dict[str, Any] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)
    version: int = VERSION


def _leaves(value: Any, name: str = "") -> list[tuple[str, Any]]:
    """``(dotted name, leaf)`` of nested dicts / lists / tuples, in a fixed order."""
    if isinstance(value, dict):
        return [leaf for k in sorted(value, key=str) for leaf in _leaves(value[k], f"{name}.{k}" if name else str(k))]
    if isinstance(value, (list, tuple)):
        return [leaf for i, v in enumerate(value) for leaf in _leaves(v, f"{name}[{i}]")]
    return [(name, value)]


def digest(config: dict[str, Any], state: dict[str, Any]) -> str:
    """sha256 of the config (as JSON) and of the state's names, tensor dtypes, shapes and bytes."""
    h = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    for name, leaf in _leaves(state):
        h.update(name.encode())
        if isinstance(leaf, torch.Tensor):
            t = leaf.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            h.update(repr(leaf).encode())
    return h.hexdigest()


def save_checkpoint(path: str | Path, kind: Kind, config: dict[str, Any], state: dict[str, Any]) -> None:
    """Write a checkpoint of ``kind`` to ``path`` through a temporary file, so an
    interruption never leaves a half-written checkpoint behind."""
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {KINDS}, got {kind!r}.")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    payload = {"format": FORMAT, "version": VERSION, "kind": kind, "config": config, "state": state}
    torch.save({**payload, "sha256": digest(config, state)}, tmp)
    os.replace(tmp, path)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write the file to: renamed onto ``path`` when the
    block ends without an error, removed otherwise, so that ``path`` only ever holds the old
    file or the whole new one (a ``kill -9`` mid-write leaves at most the temporary, which the
    next write of ``path`` replaces). The temporary, ``.NAME.tmp.SUFFIX``, keeps the suffix:
    writers that pick the format from it (``savefig``, Pillow) still do."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """``Path(path).write_text(text)`` through :func:`atomic_path`: never half a file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _check_contents(ckpt: Checkpoint, raw: dict[str, Any], path: Path, what: str) -> None:
    """The digest matches (when the file has one) and every floating tensor is finite
    (unless loaded onto the meta device, which holds no values to check)."""
    if any(isinstance(t, torch.Tensor) and t.device.type == "meta" for _, t in _leaves(ckpt.state)):
        return
    if ckpt.version >= 1 and raw.get("sha256") != digest(ckpt.config, ckpt.state):
        raise CheckpointError(
            f"{what} at {path} does not match its sha256: its bytes changed after it was written (a bad copy, "
            "a damaged disk). Copy it again, or re-run the step that writes it."
        )
    for name, leaf in _leaves(ckpt.state):
        if isinstance(leaf, torch.Tensor) and leaf.is_floating_point():
            if not bool(torch.isfinite(leaf).all()):
                raise CheckpointError(
                    f"{what} at {path} holds NaN or inf in {name}: the run that wrote it diverged. Train again "
                    "(e.g. with a lower learning rate), or use an earlier checkpoint."
                )


def _read(path: Path, what: str, map_location: Any) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{what} not found at {path}: pass the path of a file written by torchrl_protopool.")
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several unrelated types for a corrupt file
        raise CheckpointError(
            f"{what} at {path} is corrupt or not a torch checkpoint ({type(err).__name__}: {err}). "
            "Delete it and re-run the step that writes it."
        ) from err
    if not isinstance(raw, dict):
        raise CheckpointError(
            f"{what} at {path} holds a {type(raw).__name__}, expected a torchrl_protopool checkpoint."
        )
    return raw


def _from_unversioned(raw: dict[str, Any], kind: str, path: Path) -> Checkpoint:
    """A file written before the format was versioned: ``config`` beside the state entries
    (a student also named its class under ``kind``)."""
    warnings.warn(
        f"{path} was written by an older torchrl-protopool (no versioned format); it loads for one more "
        "release: save it again (e.g. StudentPolicy.load(...).save(...)) to upgrade it.",
        DeprecationWarning,
        stacklevel=3,
    )
    state = {k: v for k, v in raw.items() if k not in ("config", "kind")}
    config = dict(raw.get("config", {}))
    if kind == "student":
        config = {**config, "class": raw.get("kind")}
    return Checkpoint(kind, config, state, version=0)


def load_checkpoint(
    path: str | Path,
    kind: Kind | tuple[Kind, ...],
    required: tuple[str, ...] = (),
    what: str | None = None,
    map_location: Any = "cpu",
) -> Checkpoint:
    """Load a checkpoint of ``kind`` written by :func:`save_checkpoint`.

    Args:
        path: the file.
        kind: the kind expected (``"student"``, ``"distiller"``, ``"teacher"``,
            ``"ppo_trainer"``), or a tuple of the kinds accepted.
        required: entries its ``state`` must hold.
        what: how errors name the file (default: "<kind> checkpoint").
        map_location: where tensors go, as ``torch.load``'s (default ``"cpu"``).

    Raises:
        CheckpointError: the file is absent, unreadable, of another kind or version, or lacks
            a required entry.
    """
    path = Path(path)
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    what = what or f"{kinds[0]} checkpoint"
    written_by = " or ".join(_WRITTEN_BY[k] for k in kinds)
    raw = _read(path, what, map_location)
    if raw.get("format") != FORMAT:
        # the most specific kind first: a PPO run's checkpoint also holds an actor
        legacy = [k for k in ("ppo_trainer", "student", "teacher") if k in kinds and _LEGACY_MARKERS[k] in raw]
        if not legacy:
            raise CheckpointError(
                f"{what} at {path} is not a torchrl_protopool checkpoint (it has {sorted(raw)}): pass a file "
                f"written by {written_by}."
            )
        ckpt = _from_unversioned(raw, legacy[0], path)
    else:
        ckpt = Checkpoint(raw.get("kind", "?"), raw.get("config", {}), raw.get("state", {}), raw.get("version", -1))
        if ckpt.kind not in kinds:
            raise CheckpointError(
                f"{path} is a {ckpt.kind} checkpoint, not a {' or '.join(kinds)} one: pass a file written by "
                f"{written_by}."
            )
        if ckpt.version > VERSION:
            raise CheckpointError(
                f"{path} has format version {ckpt.version}, newer than this torchrl-protopool reads ({VERSION}): "
                "upgrade torchrl-protopool."
            )
    missing = [key for key in required if key not in ckpt.state]
    if missing:
        raise CheckpointError(f"{what} at {path} lacks {missing} (it has {sorted(ckpt.state)}): is it truncated?")
    _check_contents(ckpt, raw, path, what)
    return ckpt
