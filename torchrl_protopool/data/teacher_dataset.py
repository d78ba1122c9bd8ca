"""Teacher datasets: states the teacher visits, its latents and answers, in a TorchRL
replay buffer on disk (``LazyMemmapStorage`` while it is written, a read-only
``TensorStorage`` over the files once loaded).

Each row holds ``latent`` (encoded once: the encoder is frozen), ``("teacher", "action")``
(the teacher's deterministic answer on that state, the distillation label),
``("teacher", "logits")`` for discrete teachers, ``action`` (what was executed, which
differs from the label under epsilon-greedy exploration), ``episode``, ``step``, the
observation keys, and optionally a small rendered ``frame`` (uint8, H×W×3). The folder's
format is :mod:`torchrl_protopool.data.format`'s; its files, :mod:`~torchrl_protopool.data.storage`'s;
the row readers, :mod:`~torchrl_protopool.data.readers`'.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorDictReplayBuffer

from torchrl_protopool import keys
from torchrl_protopool.data.format import (
    FORMAT,
    STORAGE_DIR,
    DatasetCheck,
    DatasetError,
    Leaf,
    check_storage,
    content_problems,
    corrupt_message,
    first_flagged,
    header_problem,
    nonfinite,
    read_meta,
)
from torchrl_protopool.data.readers import IN_MEMORY_BYTES, InMemoryRows, RowReader, in_memory_limit
from torchrl_protopool.data.storage import (
    INDEX,
    ensure_room,
    file_of,
    hashed_in_place,
    mapped_buffer,
    new_buffer,
    remove_leftovers,
    write_aside,
)
from torchrl_protopool.data.storage import swap_in as _swap_in  # the step of a save a kill test interrupts
from torchrl_protopool.modules.teacher import action_index

__all__ = [
    "FORMAT",
    "IN_MEMORY_BYTES",
    "DatasetCheck",
    "DatasetError",
    "InMemoryRows",
    "RowReader",
    "TeacherDataset",
    "in_memory_limit",
    "new_buffer",
]


def _with_source(rows: TensorDictBase) -> TensorDictBase:
    """``rows`` in memory, with a ``source`` of 0 (the teacher's own episodes) where they have none."""
    rows = rows.to_tensordict()
    if keys.SOURCE not in rows.keys():
        rows[keys.SOURCE] = torch.zeros(len(rows), dtype=torch.long)
    return rows


class TeacherDataset:
    """A teacher dataset on disk: the replay buffer and its metadata.

    :meth:`iter_chunks` streams the rows in order and :meth:`rows` / :meth:`reader` read
    them by index, both with bounded memory however large the dataset (see
    :class:`RowReader`); training draws its own shuffles of the row indices.
    """

    def __init__(self, buffer: TensorDictReplayBuffer, meta: dict, path: Path | None = None) -> None:
        self.buffer, self.meta, self.path = buffer, meta, path
        self._read_only = False  # whether the buffer maps a saved dataset's files (copy-on-write)

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def all_rows(self) -> TensorDictBase:
        """Every stored row as one memory-mapped TensorDict (a view of the files, not a copy;
        the replay buffer's own torchrl ``Storage`` is ``buffer.storage``)."""
        return self.buffer.storage[: len(self)]

    @property
    def latent_key(self) -> NestedKey:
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
        return self.meta.get("exploration_type", "deterministic") != "deterministic" or self.meta.get("epsilon", 0) > 0

    @property
    def discrete(self) -> bool:
        return self.meta["discrete"]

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

    def grown(self, capacity: int, scratch_dir: str | Path | None = None, size: int | None = None) -> TeacherDataset:
        """A copy of this dataset in a buffer with room for ``capacity`` rows, for
        :meth:`append` (online distillation); with ``size``, of its first ``size`` rows only.
        Rows without a ``source`` get 0 (the teacher's own episodes).

        Raises:
            ValueError: ``size`` or ``capacity`` out of range.
            DatasetError: no room for ``capacity`` rows where the copy's files go.
        """
        size = len(self) if size is None else size
        if not 0 <= size <= len(self):
            raise ValueError(f"size {size} is not in [0, {len(self)}] (the rows of the dataset).")
        if capacity < size:
            raise ValueError(f"capacity {capacity} is smaller than the dataset ({size} rows).")
        folder = Path(scratch_dir) if scratch_dir is not None else None
        ensure_room(folder, capacity, _with_source(self.all_rows[:0]))
        buffer = new_buffer(capacity, folder)
        for _, chunk in self.iter_chunks(rows=(0, size)):
            buffer.extend(_with_source(chunk))
        return TeacherDataset(buffer, {**self.meta, "size": size, "capacity": capacity})

    def first_episodes(self, episodes: int) -> TeacherDataset:
        """A copy holding only episodes ``0 .. episodes - 1`` (in memory)."""
        if not 1 <= episodes <= self.meta["episodes"]:
            raise ValueError(f"episodes must be in [1, {self.meta['episodes']}], got {episodes}.")
        rows = self.all_rows[self.all_rows[keys.EPISODE] < episodes].to_tensordict()
        ensure_room(None, len(rows), rows)
        buffer = new_buffer(len(rows))
        buffer.extend(rows)
        returns = self.meta["teacher_returns"][:episodes]
        meta = {**self.meta, "size": len(rows), "episodes": episodes, "teacher_returns": returns}
        return TeacherDataset(buffer, meta)

    def append(self, rows: TensorDictBase) -> None:
        """Append labelled rows (the same keys as the stored ones) to a :meth:`grown` dataset.

        Raises:
            DatasetError: the rows exceed its capacity, or the disk has no room left for them.
        """
        capacity = self.meta.get("capacity", self.meta["size"])
        if len(self) + len(rows) > capacity:
            raise DatasetError(
                f"appending {len(rows)} rows to a dataset of {len(self)} would exceed its capacity {capacity}: "
                "grow it first with TeacherDataset.grown(capacity)."
            )
        stored = self.all_rows.exclude(INDEX)  # the buffer writes each row's index itself
        # the storage's files are sparse: the disk may have filled up since grown() made them
        file = file_of(next(iter(stored.values(True, True))))
        ensure_room(Path(file).parent if file is not None else None, len(rows), stored)
        self.buffer.extend(rows.select(*stored.keys(True, True)))
        self.meta["size"] = len(self)

    def save(self, path: str | Path) -> None:
        """Write the rows under ``path/buffer/storage`` (TensorDict's memmap format) and
        ``meta.json``, which records each file's entry, dtype, shape, bytes and sha256 for
        :meth:`load` and :meth:`verify` (a :meth:`grown` dataset writes its rows only).

        The files are written beside the old ones and swapped in, so a dataset mapped from
        ``path`` (e.g. the one being saved) keeps reading the old files until it is dropped.
        A freshly collected dataset whose buffer already lies there is hashed in place.

        Args:
            path: the dataset folder (created if missing; a dataset there is replaced).

        Raises:
            DatasetError: no room on the disk for the new files (the dataset there is kept).

        Examples:
            >>> dataset.grown(len(dataset) + 100).save("copy")  # a folder of the working directory
            >>> TeacherDataset.verify("copy").ok
            True
        """
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        remove_leftovers(path)
        if self._lies_in(path / STORAGE_DIR) and not self._read_only and self.buffer.storage.max_size == len(self):
            leaves = hashed_in_place(self.all_rows, path)
        else:
            own = self._lies_in(path / "buffer")
            leaves = self._write_storage(path)
            if own:  # the old files are gone: map the new ones
                self.buffer, self._read_only = mapped_buffer(leaves, len(self)), True
                self.meta.pop("capacity", None)
        meta = {k: v for k, v in self.meta.items() if k not in ("capacity", "files")}
        meta |= {"format": FORMAT, "size": len(self), "files": [leaf.record() for leaf in leaves]}
        tmp = path / f".meta-{uuid.uuid4().hex[:8]}.json"
        tmp.write_text(json.dumps(meta, indent=2))
        os.replace(tmp, path / "meta.json")  # a reader sees the old meta.json or the new one, never half of one
        remove_leftovers(path)  # the old storage: only now that meta.json no longer names it
        self.path = path

    def _lies_in(self, folder: Path) -> bool:
        """Whether every stored entry's file lies under ``folder``."""
        root = folder.resolve()
        names = [file_of(t) for t in self.all_rows.values(True, True)]
        return all(name is not None and Path(name).resolve().is_relative_to(root) for name in names)

    def _write_storage(self, path: Path) -> list[Leaf]:
        """Write the rows into a new storage folder beside ``path/buffer``, then swap it in;
        returns the records of its files."""
        tmp, leaves = write_aside(self, path)
        try:
            _swap_in(tmp, path / "buffer")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return [leaf._replace(file=path / leaf.rel) for leaf in leaves]

    @classmethod
    def load(cls, path: str | Path, *, check_finite: bool = True, verify: bool = False) -> TeacherDataset:
        """Load and validate a dataset written by :func:`collect_teacher_dataset` or :meth:`save`.

        Nothing in the folder is unpickled: ``meta.json`` and TensorDict's metadata are JSON,
        the entries raw files. Before anything is mapped, ``meta.json``'s fields are checked
        and every stored file must be there with exactly the bytes its shape needs (a stat per
        file); ``verify`` also checks each file's sha256 (reading every byte once).

        The files are memory-mapped copy-on-write from read-only descriptors, not copied:
        loading costs no memory however large the dataset, and the loaded dataset is read-only
        (a write into its storage never reaches the files, and readers, which map the files
        afresh, do not see it): :meth:`grown` makes a writable copy. ``check_finite`` streams
        the latents, labels and logits once.

        Args:
            path: the dataset folder.
            check_finite: raise on NaN/inf in the latents, labels or logits.
            verify: check the files' hashes too (see :meth:`verify` for every check).

        Raises:
            DatasetError: the folder is not a dataset, is empty, of a retired format, corrupt,
                incomplete or inconsistent with its ``meta.json``, or holds NaN/inf; the
                message names the file, entry or field.

        Examples:
            >>> loaded = TeacherDataset.load(dataset.path)
            >>> loaded = TeacherDataset.load(dataset.path, verify=True)  # e.g. from elsewhere: check the bytes
            >>> len(loaded) == len(dataset)
            True
        """
        path = Path(path)
        meta = read_meta(path)
        header = header_problem(path, meta)
        if header is not None:
            raise DatasetError(header)
        leaves, check, _ = check_storage(path, meta, hashes=verify)
        if not check.ok:
            raise DatasetError(corrupt_message(path, check.problems))
        if verify and check.notes:
            warnings.warn(f"{path}: {' '.join(check.notes)}", stacklevel=2)
        meta = {k: v for k, v in meta.items() if k != "files"}  # they describe these files, not the rows
        dataset = cls(mapped_buffer(leaves, meta["size"]), meta, path)
        dataset._read_only = True
        if check_finite:
            dataset.check_finite()
        return dataset

    @classmethod
    def verify(cls, path: str | Path) -> DatasetCheck:
        """Every check of the dataset at ``path``, collecting the problems rather than raising:
        ``meta.json``'s fields, each file's presence, size and sha256, the entries ``meta.json``
        names and their widths, then (when the files are sound) one pass over the rows for
        NaN/inf in any floating entry and discrete labels that are not one action each.

        Args:
            path: the dataset folder.

        Returns:
            A :class:`DatasetCheck`: ``ok`` when no problem was found; ``notes`` say what could
            not be checked (the bytes of files whose sha256 is not recorded).

        Examples:
            >>> check = TeacherDataset.verify(dataset.path)
            >>> print(check.problems or f"ok: {check.rows == len(dataset)}")
            ok: True
        """
        path = Path(path)
        try:
            meta = read_meta(path)
        except DatasetError as err:
            return DatasetCheck(path, problems=[str(err)])
        header = header_problem(path, meta)
        if header is not None:
            return DatasetCheck(path, problems=[header])
        leaves, check, mappable = check_storage(path, meta, hashes=True)
        if mappable:  # read the rows once, even when a hash differs: what changed may show
            dataset = cls(mapped_buffer(leaves, meta["size"]), meta, path)
            check.problems += content_problems(dataset, leaves)
        return check

    def check_finite(self) -> None:
        """Raise :class:`DatasetError` naming the first row and key holding NaN or inf (of the
        latents, labels and logits)."""
        checked = [self.latent_key, self.label_key] + ([self.logits_key] if self.meta.get("has_logits") else [])
        stored = self.all_rows  # a dataset need not hold labels when meta.json names none (see verify)
        tests = [
            (key, nonfinite) for key in checked if key in stored.keys(True) and stored.get(key).is_floating_point()
        ]
        for (key, _), row in zip(tests, first_flagged(self, tests, first_only=True), strict=True):
            if row is not None:
                raise DatasetError(
                    f"dataset {self.path or ''} holds NaN/inf in {key!r} at row {row}: check the teacher "
                    "and its encoder on that state, then collect again."
                )
