"""Run folders: the ``run.json`` every ``protopool`` command writes in its ``--out`` and the
next command reads, so ``collect → distill → evaluate → explain`` chain without path flags.

A ``run.json`` names the run's ``teacher`` (a teacher name such as ``demo``, or the path of a
``train-teacher`` checkpoint), its ``weights`` (a path, or ``null``), its ``data`` (a teacher
dataset folder) and its ``student`` (a ``student.pt``); a command writes the ones it knows.
Paths are stored so that they resolve from the folder: relative to it when they lie inside
it, or when both lie inside the working directory's tree (``../collect/data``), so that a
moved folder or a moved project still chains; absolute otherwise. ``metrics.json`` beside it
holds the command's figures (:func:`write_metrics`).

Examples:
    >>> from torchrl_protopool.runs import read_run, write_run
    >>> write_run("runs/collect", teacher="demo", weights=None, data="runs/collect/data").name
    'run.json'
    >>> read_run("runs/collect")["data"].as_posix()  # absolute, wherever the command runs  # doctest: +ELLIPSIS
    '...runs/collect/data'
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from torchrl_protopool.checkpoint import write_text_atomic
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.teachers import (
    BUNDLED_TEACHERS,
    CLEANRL_PREFIX,
    SB3_PREFIX,
    TEACHER_LOADERS,
    parse_checkpoint_spec,
)

#: teacher specs that carry a checkpoint path after an env id (``PREFIX:ENV_ID:PATH``)
_SPEC_PREFIXES = (SB3_PREFIX, CLEANRL_PREFIX)

__all__ = [
    "METRICS_FILE",
    "PATH_FIELDS",
    "RUN_FILE",
    "RunError",
    "find_data",
    "read_run",
    "require",
    "teacher_of",
    "write_metrics",
    "write_run",
]

RUN_FILE = "run.json"
#: the figures a command measured, beside its run.json
METRICS_FILE = "metrics.json"
#: the fields that hold paths (``teacher`` too, when it is not a teacher name)
PATH_FIELDS = ("weights", "data", "student")
#: which command writes a run folder's ``run.json``, for the error messages
_WRITERS = "protopool collect, distill, demo or train-teacher"


class RunError(ProtopoolError, FileNotFoundError):
    """A run folder lacks its ``run.json``, or the ``run.json`` names a file that is gone."""


def _is_teacher_name(teacher: str) -> bool:
    return teacher in BUNDLED_TEACHERS or teacher in TEACHER_LOADERS or teacher.startswith(_SPEC_PREFIXES)


def _spec_absolute(teacher: str) -> str:
    """An ``sb3:`` / ``cleanrl:`` ``ENV_ID:PATH`` spec with its path made absolute (the next
    command may run elsewhere)."""
    prefix = next(p for p in _SPEC_PREFIXES if teacher.startswith(p))
    env_id, path = parse_checkpoint_spec(teacher, prefix)
    return f"{prefix}{env_id}:{Path(path).resolve()}"


def _store(folder: Path, path: str | Path) -> str:
    """``path`` relative to ``folder`` when inside it, or when both are inside the working
    directory's tree (so the folder, or the project, can move); else absolute."""
    absolute, base, project = Path(path).resolve(), folder.resolve(), Path.cwd().resolve()
    if absolute.is_relative_to(base) or (base.is_relative_to(project) and absolute.is_relative_to(project)):
        return Path(os.path.relpath(absolute, base)).as_posix()
    return str(absolute)


def write_run(folder: str | Path, **fields: Any) -> Path:
    """Write ``folder/run.json`` with ``fields`` (``teacher``, ``weights``, ``data``,
    ``student``, or any other JSON value); the paths among them may be given relative to the
    working directory or absolute, and are stored so that they resolve from ``folder``.
    Returns the path of the ``run.json``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    record = dict(fields)
    for key in PATH_FIELDS:
        if record.get(key) is not None:
            record[key] = _store(folder, record[key])
    teacher = record.get("teacher")
    if teacher is not None and str(teacher).startswith(_SPEC_PREFIXES):
        record["teacher"] = _spec_absolute(str(teacher))
    elif teacher is not None and not _is_teacher_name(str(teacher)):
        record["teacher"] = _store(folder, teacher)
    path = folder / RUN_FILE
    write_text_atomic(path, json.dumps(record, indent=2) + "\n")  # the next command never reads half of one
    return path


def write_metrics(folder: str | Path, metrics: dict) -> Path:
    """Write ``folder/metrics.json`` atomically; returns its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / METRICS_FILE
    write_text_atomic(path, json.dumps(metrics, indent=2))
    return path


def read_run(folder: str | Path, writer: str | None = None) -> dict[str, Any]:
    """Read ``folder/run.json``, with ``weights``/``data``/``student`` as absolute
    :class:`~pathlib.Path` s and ``teacher`` as a teacher name or an absolute path string.

    Raises :class:`RunError` when there is no ``run.json``; ``writer`` (e.g. ``"distill"``)
    names the command the message suggests."""
    folder = Path(folder)
    path = folder / RUN_FILE
    if not path.is_file():
        how = f"`protopool {writer} --out {folder}`" if writer else f"{_WRITERS} (--out {folder})"
        raise RunError(f"{path} not found: {folder} is not a run folder; {how} writes one.")
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunError(f"{path} is not valid JSON ({err}): rerun the command that wrote it.") from err
    base = folder.resolve()
    for key in PATH_FIELDS:
        if record.get(key) is not None:
            record[key] = Path(os.path.normpath(base / record[key]))  # an absolute stored path stays as it is
    teacher = record.get("teacher")
    if teacher is not None and not _is_teacher_name(str(teacher)):
        record["teacher"] = os.path.normpath(base / teacher)
    return record


def require(run: dict[str, Any], key: str, folder: str | Path, writer: str) -> Path:
    """The path ``run[key]`` of the ``run.json`` in ``folder``, checked to exist; a
    :class:`RunError` that names ``writer`` (the command that makes it) otherwise."""
    value = run.get(key)
    if value is None:
        raise RunError(
            f"{Path(folder) / RUN_FILE} names no {key}: `protopool {writer} --out {folder}` writes a run with one."
        )
    path = Path(value)
    if not path.exists():
        raise RunError(
            f"{Path(folder) / RUN_FILE} names {key} {path}, which does not exist: "
            f"rerun `protopool {writer}` for it, or pass --{key}."
        )
    return path


def teacher_of(run: dict[str, Any], folder: str | Path, writer: str) -> tuple[str, Path | None]:
    """The ``(teacher, weights)`` of a run read from ``folder``, for
    :func:`~torchrl_protopool.teachers.load_named_teacher`; a teacher or weights path that
    is gone raises a :class:`RunError` naming ``writer``."""
    teacher = run.get("teacher")
    if teacher is None:
        raise RunError(f"{Path(folder) / RUN_FILE} names no teacher: pass --teacher.")
    if not _is_teacher_name(str(teacher)):
        require(run, "teacher", folder, writer)
    weights = require(run, "weights", folder, writer) if run.get("weights") is not None else None
    return str(teacher), weights


def find_data(path: str | Path) -> tuple[Path, dict[str, Any], Path | None]:
    """Resolve a ``--data`` argument: a teacher dataset folder (``meta.json``) or a run
    folder (``run.json`` naming its ``data``). Returns the dataset folder, the run record that
    goes with it and that record's folder: the run folder's, else that of the dataset
    folder's parent (as ``protopool collect --out DIR`` lays out ``DIR/data``), else ``{}``
    and ``None``."""
    path = Path(path)
    if (path / "meta.json").is_file():
        if (path.parent / RUN_FILE).is_file():
            return path, read_run(path.parent), path.parent
        return path, {}, None
    if (path / RUN_FILE).is_file():
        run = read_run(path)
        return require(run, "data", path, "collect"), run, path
    raise RunError(
        f"{path} is neither a teacher dataset (meta.json) nor a run folder (run.json): "
        f"`protopool collect --out {path}` writes one."
    )
