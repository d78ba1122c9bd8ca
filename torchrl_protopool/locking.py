"""One writer per run folder: an OS file lock held while a run writes there.

Two ``protopool distill`` on one ``--out`` used to interleave their logs and keep whichever
seed wrote last (or fail renaming the checkpoint). :func:`run_lock` takes an exclusive
``fcntl.flock`` on ``FOLDER/.lock`` for the duration of the run; a second process asking for
it stops at once with a :class:`RunLockedError` naming the holder's PID. The OS releases the
lock when its process dies, so a ``kill -9``'d run never leaves a stale one behind. Nested
calls in one process (the CLI locks its ``--out``, then ``Distiller.fit`` the same folder)
share the lock.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from torchrl_protopool.errors import ProtopoolError

__all__ = ["RunLockedError", "run_lock"]

#: the locks this process holds: folder → (open lock file, nesting depth)
_HELD: dict[Path, tuple[int, int]] = {}


class RunLockedError(ProtopoolError, RuntimeError):
    """Another process is writing to the same run folder."""


def _holder(lock_file: Path) -> str:
    try:
        pid = lock_file.read_text().strip()
    except OSError:
        return "another process"
    return f"process {pid}" if pid else "another process"


@contextmanager
def run_lock(folder: str | Path | None) -> Iterator[None]:
    """Hold the write lock of ``folder`` (created if missing) for the block; ``None``: no lock.

    Raises:
        RunLockedError: another process holds it; the message names its PID.
    """
    if folder is None:
        yield
        return
    folder = Path(folder).resolve()
    if folder in _HELD:
        fd, depth = _HELD[folder]
        _HELD[folder] = (fd, depth + 1)
        try:
            yield
        finally:
            _HELD[folder] = (fd, _HELD[folder][1] - 1)
        return
    folder.mkdir(parents=True, exist_ok=True)
    lock_file = folder / ".lock"
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise RunLockedError(
            f"{folder} is being written by {_holder(lock_file)}: wait for it to finish (or stop it), or use "
            "another output folder."
        ) from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    _HELD[folder] = (fd, 1)
    try:
        yield
    finally:
        depth = _HELD[folder][1] - 1
        if depth == 0:
            del _HELD[folder]
            os.close(fd)  # closing the descriptor releases the lock
        else:
            _HELD[folder] = (fd, depth)
