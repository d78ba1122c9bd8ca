"""Reading a teacher dataset's rows: by index through memory maps renewed as they fill
(:class:`RowReader`), or from tensors loaded once into memory (:class:`InMemoryRows`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_protopool.data.storage import remapped

if TYPE_CHECKING:
    from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["IN_MEMORY_BYTES", "InMemoryRows", "RowReader", "in_memory_limit"]

#: where the free memory cannot be read: the size up to which training loads the entries it
#: reads into memory once instead of reading rows from the memory maps per batch
IN_MEMORY_BYTES = 4 * 2**30
#: pages the kernel maps around each page fault of a file map (Linux's fault_around_bytes)
_FAULT_AROUND = 64 * 1024


def in_memory_limit(device: torch.device | str = "cpu") -> int:
    """Bytes a training run may load onto ``device`` (see ``TeacherDataset.batch_rows``):
    half of what is free there now (the GPU's free memory, or Linux's ``MemAvailable``), so
    the model, the optimiser and the OS page cache keep the rest; :data:`IN_MEMORY_BYTES`
    where it cannot be read."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0] // 2
    try:
        with open("/proc/meminfo") as meminfo:
            fields = dict(line.split(":", 1) for line in meminfo)
        return int(fields["MemAvailable"].split()[0]) * 1024 // 2
    except (OSError, KeyError, ValueError):
        return IN_MEMORY_BYTES


class RowReader:
    """Rows of a dataset by index (a tensor of indices or a slice), as in-memory copies.

    Pages read through a memory map count towards the process's RSS until the map is
    dropped, however large the dataset: the reader renews its maps once it may have made
    ``remap_bytes`` resident (a random row costs up to 64 KiB per entry, as the kernel
    maps the pages around each fault), so reading a dataset larger than RAM keeps RSS
    bounded; the OS page cache still keeps whatever fits.

    Args:
        dataset: the dataset to read.
        keys: the entries to read (default: all).
        remap_bytes: resident bytes allowed before the maps are renewed; ``0`` renews them
            on every read.

    Examples:
        >>> reader = dataset.reader(["latent", ("teacher", "action")])
        >>> batch = reader[torch.randint(len(dataset), (32,))]  # 32 rows, in memory
        >>> first = reader[0:1024]  # a slice is copied too
    """

    def __init__(
        self, dataset: TeacherDataset, keys: Sequence[NestedKey] | None = None, remap_bytes: int = 256 * 2**20
    ) -> None:
        source = dataset.all_rows  # views of the storage's files: each leaf knows its file
        self._source = source if keys is None else source.select(*keys)
        self._keys = list(keys) if keys is not None else list(self._source.keys(True, True))
        self._len = len(dataset)
        self._row_bytes = [t[0].numel() * t.element_size() for t in self._source.values(True, True)]
        self.remap_bytes = remap_bytes
        self._view: TensorDictBase | None = None
        self._resident = 0

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: torch.Tensor | slice) -> TensorDictBase:
        if self._view is None or self._resident >= self.remap_bytes:
            self._view, self._resident = None, 0  # drop the old maps first
            self._view = remapped(self._source)
        if isinstance(index, slice):
            rows = self._view[index].clone()  # a slice is a view into the map
            cost = [rows.numel() * b for b in self._row_bytes]
        else:
            rows = self._view[torch.as_tensor(index)]  # advanced indexing copies
            cost = [rows.numel() * max(b, _FAULT_AROUND) for b in self._row_bytes]
        self._resident += sum(min(c, self._len * b) for c, b in zip(cost, self._row_bytes, strict=True))
        return rows

    def tensors(self, index: torch.Tensor) -> list[torch.Tensor]:
        """The entries at ``index`` as plain tensors, in the order of the reader's keys."""
        rows = self[index]
        return [rows.get(k).as_subclass(torch.Tensor) for k in self._keys]

    @property
    def nbytes(self) -> int:
        """Bytes of the entries read, over the whole dataset."""
        return sum(b * self._len for b in self._row_bytes)


def _empty_like_rows(rows: torch.Tensor, n: int, pin: bool) -> torch.Tensor:
    return torch.empty((n, *rows.shape[1:]), dtype=rows.dtype, pin_memory=pin)


class InMemoryRows:
    """The dataset's ``keys`` loaded once into plain tensors on ``device`` (pinned first
    when it is a GPU), read by indexing: what a training step needs when they fit in memory.

    Reading a batch from the memory maps costs a row gather per entry and a TensorDict per
    step; indexing a tensor in memory costs neither. Rows come back in the dataset's order,
    so the same indices give the same batches as a :class:`RowReader`.

    Examples:
        >>> from torchrl_protopool.data import InMemoryRows
        >>> rows = InMemoryRows(dataset, ["latent", ("teacher", "action")])
        >>> latent, label = rows.tensors(torch.arange(32))
    """

    def __init__(self, dataset: TeacherDataset, keys: Sequence[NestedKey], device: torch.device | str = "cpu") -> None:
        self.keys = list(keys)
        self.device = torch.device(device)
        pin = self.device.type == "cuda"
        self._tensors: list[torch.Tensor] = []
        # filled chunk by chunk into tensors of the final size: the peak is the data once, not twice
        for start, chunk in dataset.iter_chunks(keys=self.keys):
            if not self._tensors:
                self._tensors = [_empty_like_rows(chunk.get(k), len(dataset), pin) for k in self.keys]
            for whole, k in zip(self._tensors, self.keys, strict=True):
                whole[start : start + len(chunk)] = chunk.get(k).as_subclass(torch.Tensor)
        self._tensors = [t.to(self.device) for t in self._tensors]
        self._len = len(dataset)

    def __len__(self) -> int:
        return self._len

    def tensors(self, index: torch.Tensor) -> list[torch.Tensor]:
        """The entries at ``index``, in the order of ``keys``."""
        index = index.to(self.device)
        return [t[index] for t in self._tensors]
