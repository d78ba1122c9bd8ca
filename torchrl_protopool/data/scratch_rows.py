"""The rows of a collection on disk: a scratch buffer that grows with the rows kept, and
their compact copy, the dataset's buffer.

:class:`ScratchRows` holds the rows as episodes are stored (memory-mapped, doubled when
full, so a run allocates about what it keeps rather than ``max_frames``); :func:`compact`
copies them into a buffer of exactly their size, written where the dataset is saved.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from torchrl_protopool.data.storage import ensure_room, new_buffer
from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["ScratchRows", "compact"]


class ScratchRows:
    """The rows kept so far, in a memory-mapped buffer sized from the request: room for
    ``episodes`` × the first stored episodes' mean length (+25 %) at first, then twice the capacity
    whenever it is full (the rows are copied over, the old files deleted), so a run
    allocates about the rows it keeps rather than ``max_frames``.

    Args:
        folder: where the buffers' files go (one subfolder per size), or ``None`` for a
            temporary folder.
        episodes: the episodes the run keeps (for the first estimate).
    """

    def __init__(self, folder: Path | None, episodes: int) -> None:
        self.folder, self.episodes = folder, episodes
        self.buffer: TensorDictReplayBuffer | None = None
        self.capacity, self._grown = 0, 0

    def __len__(self) -> int:
        return 0 if self.buffer is None else len(self.buffer)

    def extend(self, rows: TensorDictBase, episodes: int = 1) -> None:
        """Store ``rows``, which hold ``episodes`` whole episodes (for the first estimate)."""
        needed = len(self) + len(rows)
        if needed > self.capacity:
            first = math.ceil(1.25 * self.episodes * len(rows) / episodes)
            estimate = first if self.buffer is None else 2 * self.capacity
            self._grow(max(needed, estimate), rows)
        self.buffer.extend(rows)

    def _grow(self, capacity: int, layout: TensorDictBase) -> None:
        """Move the rows into a buffer of ``capacity`` rows shaped as ``layout``'s, once the disk
        is found to have room for it."""
        old, old_dir = self.buffer, self._dir()
        self._grown += 1
        ensure_room(self._dir(), capacity, layout)
        self.buffer, self.capacity = new_buffer(capacity, self._dir()), capacity
        if old is not None:
            for _, chunk in TeacherDataset(old, {"size": len(old)}).iter_chunks():
                self.buffer.extend(chunk)
            del old
            if old_dir is not None:
                shutil.rmtree(old_dir, ignore_errors=True)

    def _dir(self) -> Path | None:
        return self.folder / f"rows-{self._grown}" if self.folder is not None and self._grown else None


def compact(buffer: TensorDictReplayBuffer, meta: dict, path: Path | None) -> TeacherDataset:
    """Copy the rows into a buffer of exactly their size, chunk by chunk; with ``path``,
    the buffer's files are written where the dataset is saved (so saving copies nothing
    and no copy sits in RAM)."""
    size = len(buffer)
    rows = TeacherDataset(buffer, {"size": size})
    folder = path / "buffer" / "storage" if path is not None else None
    ensure_room(folder, size, rows.all_rows)
    final = new_buffer(size, folder)
    for _, chunk in rows.iter_chunks():
        final.extend(chunk)
    return TeacherDataset(final, meta)
