"""Teacher datasets: states the teacher visits, its latents and answers, in a TorchRL
replay buffer on disk (``LazyMemmapStorage``, ``SamplerWithoutReplacement`` for epochs).

Layout of a dataset folder::

    path/meta.json    what the dataset holds (sizes, keys, teacher returns)
    path/buffer/      TensorDictReplayBuffer.dumps() output

Each row holds ``latent`` (encoded once: the encoder is frozen), ``("teacher", "action")``
(the teacher's deterministic answer on that state, the distillation label),
``("teacher", "logits")`` for discrete teachers, ``action`` (what was executed, which
differs from the label under epsilon-greedy exploration), ``episode``, ``step``, the
observation keys, and optionally a small rendered ``frame`` (uint8, H×W×3).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

from torchrl_protopool import keys
from torchrl_protopool.modules.teacher import action_index

__all__ = [
    "IN_MEMORY_BYTES",
    "DatasetError",
    "InMemoryRows",
    "RowReader",
    "TeacherDataset",
    "in_memory_limit",
    "new_buffer",
]

#: where the free memory cannot be read: the size up to which training loads the entries it
#: reads into memory once instead of reading rows from the memory maps per batch
IN_MEMORY_BYTES = 4 * 2**30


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


FORMAT = "torchrl_protopool.teacher_dataset/1"


class DatasetError(RuntimeError):
    """A teacher dataset folder is missing, empty, corrupt or holds invalid values."""


def new_buffer(size: int, scratch_dir: Path | None = None, batch_size: int = 32) -> TensorDictReplayBuffer:
    """A replay buffer of the datasets' kind: ``LazyMemmapStorage(size)`` (its files under
    ``scratch_dir``, or a temporary folder) with ``SamplerWithoutReplacement``."""
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(size, scratch_dir=scratch_dir),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=batch_size,
    )


def _file_of(tensor: torch.Tensor) -> str | None:
    try:
        return tensor.filename if isinstance(tensor, MemoryMappedTensor) else None
    except RuntimeError:  # a memory-mapped tensor in anonymous shared memory
        return None


def _remapped(td: TensorDictBase) -> TensorDictBase:
    """``td`` through fresh memory maps of its files (leaves without a file as they are)."""

    def fresh(tensor: torch.Tensor) -> torch.Tensor:
        name = _file_of(tensor)
        return MemoryMappedTensor.from_filename(name, tensor.dtype, tensor.shape) if name else tensor

    return td.apply(fresh)


#: pages the kernel maps around each page fault of a file map (Linux's fault_around_bytes)
_FAULT_AROUND = 64 * 1024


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
        source = dataset.buffer.storage._storage  # the whole storage: its leaves know their files
        self._source = source if keys is None else source.select(*keys)
        self._keys = list(keys) if keys is not None else list(self._source.keys(True, True))
        self._len = len(dataset)
        leaves = list(self._source.values(True, True))
        self._row_bytes = [t[0].numel() * t.element_size() for t in leaves]
        self._file_bytes = [t.numel() * t.element_size() for t in leaves]
        self.remap_bytes = remap_bytes
        self._view: TensorDictBase | None = None
        self._resident = 0

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: torch.Tensor | slice) -> TensorDictBase:
        if self._view is None or self._resident >= self.remap_bytes:
            self._view, self._resident = None, 0  # drop the old maps first
            self._view = _remapped(self._source)[: self._len]
        if isinstance(index, slice):
            rows = self._view[index].clone()  # a slice is a view into the map
            cost = [rows.numel() * b for b in self._row_bytes]
        else:
            rows = self._view[torch.as_tensor(index)]  # advanced indexing copies
            cost = [rows.numel() * max(b, _FAULT_AROUND) for b in self._row_bytes]
        self._resident += sum(min(c, f) for c, f in zip(cost, self._file_bytes, strict=True))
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

    def __getitem__(self, index: torch.Tensor) -> TensorDictBase:
        """The rows at ``index`` as a TensorDict (for code that wants one)."""
        values = self.tensors(index)
        return TensorDict(dict(zip(self.keys, values, strict=True)), batch_size=index.shape, device=self.device)


class TeacherDataset:
    """A teacher dataset on disk: the replay buffer and its metadata.

    Iterating over :attr:`buffer` gives one epoch of shuffled batches
    (``SamplerWithoutReplacement``); :meth:`iter_chunks` streams it in order and
    :meth:`rows` / :meth:`reader` read rows by index, both with bounded memory however
    large the dataset (see :class:`RowReader`).
    """

    def __init__(self, buffer: TensorDictReplayBuffer, meta: dict, path: Path | None = None) -> None:
        self.buffer, self.meta, self.path = buffer, meta, path

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def all_rows(self) -> TensorDictBase:
        """Every stored row as one memory-mapped TensorDict (a view of the files, not a copy;
        the replay buffer's own torchrl ``Storage`` is ``buffer.storage``)."""
        return self.buffer.storage[: len(self)]

    @property
    def storage(self) -> TensorDictBase:
        """Deprecated name of :attr:`all_rows` (it returns rows, not a torchrl Storage)."""
        warnings.warn("TeacherDataset.storage is now TeacherDataset.all_rows", DeprecationWarning, stacklevel=2)
        return self.all_rows

    @property
    def latent_key(self):
        key = self.meta["latent_key"]
        return tuple(key) if isinstance(key, list) else key

    @property
    def label_key(self) -> NestedKey:
        """Where the teacher's labels are stored (its ``teacher_action_key``)."""
        key = self.meta.get("label_key", keys.TEACHER_ACTION)
        return tuple(key) if isinstance(key, list) else key

    @property
    def logits_key(self) -> NestedKey:
        """Where a discrete teacher's logits are stored (its ``teacher_logits_key``)."""
        key = self.meta.get("logits_key", keys.TEACHER_LOGITS)
        return tuple(key) if isinstance(key, list) else key

    @property
    def explored(self) -> bool:
        """Whether the teacher explored while collecting (sampling, epsilon-greedy): then the
        executed ``action`` may differ from the label."""
        meta = self.meta
        if "exploration_type" in meta:
            return meta["exploration_type"] != "deterministic" or meta.get("epsilon", 0.0) > 0
        return meta.get("exploration", "deterministic") != "deterministic"  # datasets of older versions

    @property
    def discrete(self) -> bool:
        return self.meta["discrete"]

    def batches(self, batch_size: int) -> TensorDictReplayBuffer:
        """A buffer over the same storage whose iteration is one epoch of shuffled batches."""
        return TensorDictReplayBuffer(
            storage=self.buffer.storage,
            sampler=SamplerWithoutReplacement(drop_last=False),
            batch_size=batch_size,
        )

    def iter_chunks(
        self,
        chunk_size: int = 16384,
        keys: Sequence[NestedKey] | None = None,
        rows: tuple[int, int] | None = None,
    ) -> Iterator[tuple[int, TensorDictBase]]:
        """Yield ``(start, rows[start:start + chunk_size])`` (in-memory copies) in dataset
        order; with ``keys`` only those entries are read from disk (e.g. the latents, not
        Pong's frame stacks); ``rows=(lo, hi)`` restricts to that range (a distributed
        rank's shard). Memory stays bounded by about two chunks."""
        reader = self.reader(keys, remap_bytes=0)
        lo, hi = rows if rows is not None else (0, len(self))
        for start in range(lo, hi, chunk_size):
            yield start, reader[start : min(start + chunk_size, hi)]

    def reader(self, keys: Sequence[NestedKey] | None = None, remap_bytes: int = 256 * 2**20) -> RowReader:
        """A :class:`RowReader` of ``keys`` (for many random reads, e.g. training batches)."""
        return RowReader(self, keys, remap_bytes)

    def batch_rows(
        self, keys: Sequence[NestedKey], device: torch.device | str = "cpu", in_memory: bool | None = None
    ) -> InMemoryRows | RowReader:
        """Where a training loop reads ``keys`` from: :class:`InMemoryRows` on ``device``
        when ``in_memory`` (default: when those entries fit in :func:`in_memory_limit`),
        else a :class:`RowReader` streaming them from the memory maps. Both give the same
        rows for the same indices."""
        reader = self.reader(keys)
        if in_memory is None:
            in_memory = reader.nbytes <= in_memory_limit(device)
        return InMemoryRows(self, keys, device) if in_memory else reader

    def rows(self, index: torch.Tensor | Sequence[int], keys: Sequence[NestedKey] | None = None) -> TensorDictBase:
        """The rows at ``index`` (an in-memory copy; only ``keys`` if given)."""
        return self.reader(keys, remap_bytes=0)[torch.as_tensor(index)]

    def latents(self, index: torch.Tensor | Sequence[int]) -> torch.Tensor:
        """The encoder latents at ``index``, as float32 [len(index), latent_dim]."""
        return self.rows(index, [self.latent_key]).get(self.latent_key).float()

    def labels(self) -> torch.Tensor:
        """The teacher's actions: class indices [n] (discrete) or actions [n, N]."""
        chunks = self.iter_chunks(keys=[self.label_key])
        out = [action_index(c.get(self.label_key)) if self.discrete else c.get(self.label_key) for _, c in chunks]
        return torch.cat(out)

    def grown(self, capacity: int, scratch_dir: str | Path | None = None) -> TeacherDataset:
        """A copy of this dataset in a buffer with room for ``capacity`` rows, for
        :meth:`append` (online distillation). Rows without a ``source`` get 0 (the teacher's
        own episodes)."""
        if capacity < len(self):
            raise ValueError(f"capacity {capacity} is smaller than the dataset ({len(self)} rows).")
        buffer = new_buffer(capacity, Path(scratch_dir) if scratch_dir is not None else None, 32)
        for _, chunk in self.iter_chunks():
            chunk = chunk.to_tensordict()
            if "source" not in chunk.keys():
                chunk["source"] = torch.zeros(len(chunk), dtype=torch.long)
            buffer.extend(chunk)
        return TeacherDataset(buffer, {**self.meta, "capacity": capacity})

    def first_episodes(self, episodes: int) -> TeacherDataset:
        """A copy holding only episodes ``0 .. episodes - 1`` (in memory)."""
        if not 1 <= episodes <= self.meta["episodes"]:
            raise ValueError(f"episodes must be in [1, {self.meta['episodes']}], got {episodes}.")
        rows = self.all_rows[self.all_rows[keys.EPISODE] < episodes].to_tensordict()
        buffer = new_buffer(len(rows), None, 32)
        buffer.extend(rows)
        returns = self.meta["teacher_returns"][:episodes]
        meta = {**self.meta, "size": len(rows), "episodes": episodes, "teacher_returns": returns}
        return TeacherDataset(buffer, meta)

    def append(self, rows: TensorDictBase) -> None:
        """Append labelled rows (the same keys as the stored ones) to a :meth:`grown` dataset."""
        capacity = self.meta.get("capacity", self.meta["size"])
        if len(self) + len(rows) > capacity:
            raise DatasetError(
                f"appending {len(rows)} rows to a dataset of {len(self)} would exceed its capacity {capacity}: "
                "grow it first with TeacherDataset.grown(capacity)."
            )
        stored = [k for k in self.all_rows.keys(include_nested=True, leaves_only=True) if k != "index"]  # buffer's own
        self.buffer.extend(rows.select(*stored))
        self.meta["size"] = len(self)

    def save(self, path: str | Path) -> None:
        """Write the buffer (``dumps``) and ``meta.json`` under ``path`` (a :meth:`grown`
        dataset writes its rows only, so that :meth:`load` reads it back)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        buffer = self.buffer
        if buffer.storage.max_size != len(self):
            buffer = new_buffer(len(self), None, 32)
            for _, chunk in self.iter_chunks():
                buffer.extend(chunk)
        buffer.dumps(path / "buffer")
        meta = {k: v for k, v in self.meta.items() if k != "capacity"}
        (path / "meta.json").write_text(json.dumps({**meta, "size": len(self)}, indent=2))
        self.path = path

    @classmethod
    def load(cls, path: str | Path, batch_size: int | None = None, check_finite: bool = True) -> TeacherDataset:
        """Load and validate a dataset written by :func:`collect_teacher_dataset`.

        The buffer's files are memory-mapped in place, not copied: loading costs no memory
        however large the dataset, and writing into the loaded storage writes the files
        (:meth:`grown` makes a writable copy). ``check_finite`` streams every row once.

        ``batch_size`` is deprecated and ignored: the training batch size is
        :class:`~torchrl_protopool.DistillConfig`'s.

        Raises:
            DatasetError: the folder is not a dataset, is empty or corrupt, or holds NaN/inf.
        """
        if batch_size is not None:
            warnings.warn(
                "TeacherDataset.load(batch_size=) has no effect and is deprecated: set DistillConfig.batch_size",
                DeprecationWarning,
                stacklevel=2,
            )
        path = Path(path)
        meta_file = path / "meta.json"
        if not meta_file.is_file():
            raise DatasetError(
                f"{path} is not a teacher dataset (no meta.json): create one with "
                "`protopool collect` or torchrl_protopool.collect_teacher_dataset."
            )
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{meta_file} is corrupt ({err}): collect the dataset again.") from err
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path} holds format {meta.get('format')!r}, expected {FORMAT!r}.")
        if meta.get("size", 0) < 1:
            raise DatasetError(f"{path} is an empty dataset: collect at least one teacher episode.")
        # scratch_dir = the saved storage: TorchRL maps its files in place instead of copying them
        buffer = new_buffer(meta["size"], path / "buffer" / "storage")
        try:
            buffer.loads(path / "buffer")
        except Exception as err:  # memmap/json/pickle errors of a damaged folder
            raise DatasetError(
                f"the replay buffer under {path / 'buffer'} is corrupt or incomplete "
                f"({type(err).__name__}: {err}): collect the dataset again."
            ) from err
        if len(buffer) != meta["size"]:
            raise DatasetError(
                f"{path} should hold {meta['size']} rows but its buffer has {len(buffer)}: "
                "it was truncated; collect the dataset again."
            )
        dataset = cls(buffer, meta, path)
        if check_finite:
            dataset.check_finite()
        return dataset

    def check_finite(self) -> None:
        """Raise :class:`DatasetError` naming the first row and key holding NaN or inf."""
        checked = [self.latent_key, self.label_key] + ([self.logits_key] if self.meta.get("has_logits") else [])
        for start, chunk in self.iter_chunks(keys=checked):
            for key in checked:
                value = chunk.get(key)
                if value.is_floating_point() and not torch.isfinite(value).all():
                    row = start + int((~torch.isfinite(value)).flatten(1).any(1).nonzero()[0])
                    raise DatasetError(
                        f"dataset {self.path or ''} holds NaN/inf in {key!r} at row {row}: check the teacher "
                        "and its encoder on that state, then collect again."
                    )
