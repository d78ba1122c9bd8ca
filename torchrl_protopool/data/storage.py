"""A teacher dataset's storage on disk: TorchRL replay buffers over memory-mapped files,
written beside the old ones and swapped in, with the free space checked before any is made.

A write through a memory map into a file of a full filesystem kills the process (``SIGBUS``),
so every storage this package allocates first asks :func:`ensure_room`, which raises a
:class:`~torchrl_protopool.data.format.DatasetError` naming the folder and the bytes.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
import tempfile
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage

from torchrl_protopool.data.format import DatasetError, Leaf, sha256

if TYPE_CHECKING:
    from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["new_buffer"]

#: where ``TensorDictReplayBuffer.extend`` stores each row's index, beside the rows' own entries
INDEX = "index"


def new_buffer(size: int, scratch_dir: Path | None = None) -> TensorDictReplayBuffer:
    """A replay buffer of the datasets' kind: ``LazyMemmapStorage(size)``, its files under
    ``scratch_dir`` (or tensordict's anonymous temporary files), allocated by the first
    ``extend``. Nothing samples from it: training draws its own permutation of the rows."""
    return TensorDictReplayBuffer(storage=LazyMemmapStorage(size, scratch_dir=scratch_dir))


def row_bytes(layout: TensorDictBase) -> int:
    """Bytes one row shaped as ``layout``'s takes in a storage: every entry, and the index the
    buffer adds when ``layout`` has none."""
    entries = sum(t.shape[1:].numel() * t.element_size() for t in layout.values(True, True))
    return entries + (0 if INDEX in layout.keys() else torch.int64.itemsize)


def _free_space(folder: Path | None) -> tuple[Path, int]:
    """Where the files of a storage in ``folder`` go (its nearest existing folder), and the
    bytes free there; for ``None``, the roomiest of the folders tensordict puts anonymous
    files in (``/dev/shm`` on Linux, else the temporary folder)."""
    if folder is None:
        shm = [Path("/dev/shm")] if sys.platform == "linux" and Path("/dev/shm").is_dir() else []
        return max(((d, shutil.disk_usage(d).free) for d in [*shm, Path(tempfile.gettempdir())]), key=lambda x: x[1])
    existing = folder.absolute()
    while not existing.exists():
        existing = existing.parent
    return folder, shutil.disk_usage(existing).free


def ensure_room(folder: Path | None, rows: int, layout: TensorDictBase) -> None:
    """Raise :class:`DatasetError` unless ``folder``'s filesystem has room for ``rows`` rows
    shaped as ``layout``'s (see :func:`_free_space` for ``None``): checked before a storage is
    mapped, since a write through a map into a full filesystem is a ``SIGBUS``, not an error."""
    needed = rows * row_bytes(layout)
    where, free = _free_space(folder)
    if needed > free:
        raise DatasetError(
            f"not enough free space for the teacher dataset's storage in {where}: {rows} rows need "
            f"{needed} bytes ({needed / 2**20:.1f} MiB) but {free} bytes ({free / 2**20:.1f} MiB) are free there. "
            "Free some space, or write the dataset to a larger disk."
        )


def map_read_only(file: str | Path, dtype: torch.dtype, shape: Sequence[int]) -> MemoryMappedTensor:
    """``file`` mapped copy-on-write from a read-only descriptor. Not
    ``MemoryMappedTensor.from_filename`` (nor ``TensorDict.load_memmap``), which map a
    writable file shared: they extend a short file with zeros and write into the dataset."""
    shape = torch.Size(shape)
    try:
        if shape.numel() == 0:
            tensor = torch.empty(shape, dtype=dtype)
        else:
            tensor = torch.from_file(str(file), shared=False, size=shape.numel(), dtype=dtype).view(shape)
    except RuntimeError as err:  # a file removed or shortened after the dataset was checked
        raise DatasetError(f"{file} changed on disk: {err}") from err
    out = MemoryMappedTensor(tensor)
    # what from_filename sets: the file (readers map it afresh from there) and its layout (pickling)
    out.filename, out.index, out.parent_shape = str(file), None, shape
    return out


def mapped_buffer(leaves: list[Leaf], size: int) -> TensorDictReplayBuffer:
    """A full replay buffer over the (checked) files of ``leaves``, mapped read-only: a
    ``TensorStorage`` of its rows, which torchrl never deletes (its files are the dataset's)."""
    rows = TensorDict({}, batch_size=[size], device="cpu")
    for leaf in leaves:
        rows.set(leaf.key, map_read_only(leaf.file, leaf.dtype, leaf.shape))
    return TensorDictReplayBuffer(storage=TensorStorage(rows))


def file_of(tensor: torch.Tensor) -> str | None:
    """The file a memory-mapped tensor maps, or ``None`` (an in-memory tensor, or an anonymous map)."""
    try:
        return tensor.filename if isinstance(tensor, MemoryMappedTensor) else None
    except RuntimeError:  # a memory-mapped tensor in anonymous shared memory
        return None


def remapped(td: TensorDictBase) -> TensorDictBase:
    """``td`` through fresh memory maps of its files (leaves without a file as they are). Each
    leaf is a view from a file's first row on, so mapping its shape maps exactly its rows."""

    def fresh(tensor: torch.Tensor) -> torch.Tensor:
        name = file_of(tensor)
        return map_read_only(name, tensor.dtype, tensor.shape) if name else tensor

    return td.apply(fresh)


def swap_in(new: Path, target: Path) -> None:
    """Put the folder ``new`` in place of ``target`` (two renames); the old folder stays as
    ``.NAME-old-*`` until :func:`remove_leftovers` (its files stay readable through any map
    of them until that map is dropped)."""
    old = target.with_name(f".{target.name}-old-{uuid.uuid4().hex[:8]}")
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)


def remove_leftovers(path: Path) -> None:
    """Delete what a save of the dataset folder ``path`` writes on the way: the storage being
    written (``.buffer-*``), the storage replaced (``.buffer-old-*``), ``meta.json``'s temporary.
    A save removes its own once its ``meta.json`` is in place, and those of a killed save first."""
    for leftover in path.glob(".buffer-*"):
        shutil.rmtree(leftover, ignore_errors=True)
    for leftover in path.glob(".meta-*.json"):
        leftover.unlink(missing_ok=True)


def hashed_in_place(rows: TensorDictBase, path: Path) -> list[Leaf]:
    """The records of ``rows`` (a full storage) whose files already lie under ``path``
    (collection writes them there), each file's size checked and its bytes hashed."""
    leaves = []
    for key, tensor in rows.items(True, True):
        file = Path(file_of(tensor)).resolve()
        leaf = Leaf(key, file, file.relative_to(path.resolve()).as_posix(), tensor.dtype, tensor.shape)
        if file.stat().st_size != leaf.nbytes:
            raise DatasetError(f"{leaf.name} holds {file.stat().st_size} bytes, expected {leaf.nbytes}.")
        leaves.append(leaf._replace(sha256=sha256(file)))
    return leaves


def write_aside(dataset: TeacherDataset, path: Path) -> tuple[Path, list[Leaf]]:
    """Write the rows of ``dataset`` into a new storage folder ``path/.buffer-*``, hashing them
    as they are written; returns the folder (for :func:`swap_in`) and the records of its files,
    as they will be named once it is ``path/buffer``. Nothing is left of it if this fails."""
    rows = dataset.all_rows
    tmp = path / f".buffer-{uuid.uuid4().hex[:8]}"
    ensure_room(tmp, len(rows), rows)
    try:
        # TensorDict lays the folder out (its JSON metadata, files of the right sizes) ...
        layout = rows.memmap_like(prefix=tmp / "storage")
        leaves = []
        for key, tensor in layout.items(True, True):
            rel = "buffer/" + Path(tensor.filename).resolve().relative_to(tmp.resolve()).as_posix()
            leaves.append(Leaf(key, Path(tensor.filename), rel, tensor.dtype, tensor.shape))
        del layout  # its maps: the files are written through plain writes below
        digests = [hashlib.sha256() for _ in leaves]
        # ... and the rows are streamed into its files with plain writes: memory stays bounded
        with contextlib.ExitStack() as stack:
            streams = [stack.enter_context(open(leaf.file, "r+b")) for leaf in leaves]
            for _, chunk in dataset.iter_chunks():
                for leaf, stream, digest in zip(leaves, streams, digests, strict=True):
                    data = chunk.get(leaf.key).as_subclass(torch.Tensor).contiguous().reshape(-1).view(torch.uint8)
                    stream.write(data.numpy())
                    digest.update(data.numpy())
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp, [leaf._replace(sha256=digest.hexdigest()) for leaf, digest in zip(leaves, digests, strict=True)]
