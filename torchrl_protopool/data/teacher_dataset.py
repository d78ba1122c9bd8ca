"""Teacher datasets: states the teacher visits, its latents and answers, in a TorchRL
replay buffer on disk (``LazyMemmapStorage``, ``SamplerWithoutReplacement`` for epochs).

Layout of a dataset folder::

    path/meta.json          what the dataset holds (sizes, keys, teacher returns) and, under
                            ``files``, each stored file's entry, dtype, shape, bytes and sha256
    path/buffer/storage/    the storage in TensorDict's memmap format: one raw ``.memmap``
                            file per entry and JSON ``meta.json`` files, nothing pickled

Loading maps the files read-only and never unpickles anything: folders of the first format
(``ReplayBuffer.dumps()`` output) load too, their sampler and prefetch pickles left unread.

Each row holds ``latent`` (encoded once: the encoder is frozen), ``("teacher", "action")``
(the teacher's deterministic answer on that state, the distillation label),
``("teacher", "logits")`` for discrete teachers, ``action`` (what was executed, which
differs from the label under epsilon-greedy exploration), ``episode``, ``step``, the
observation keys, and optionally a small rendered ``frame`` (uint8, H×W×3).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import stat
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, NamedTuple

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

from torchrl_protopool import keys
from torchrl_protopool.errors import ProtopoolError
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


#: what :meth:`TeacherDataset.save` writes: the storage alone, its files recorded in ``meta.json``
FORMAT = "torchrl_protopool.teacher_dataset/2"
#: what :meth:`TeacherDataset.load` reads; ``/1`` is ``ReplayBuffer.dumps()`` output, read without its pickles
READABLE_FORMATS = ("torchrl_protopool.teacher_dataset/1", FORMAT)
#: where the storage lies in a dataset folder
STORAGE_DIR = PurePosixPath("buffer", "storage")

#: the dtypes a stored file may hold, by the name ``meta.json`` gives them
_DTYPES = {
    str(dtype).removeprefix("torch."): dtype
    for dtype in (
        *(torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64),
        *(torch.float16, torch.bfloat16, torch.float32, torch.float64),
    )
}
_HASH_BLOCK = 4 * 2**20
_TENSORDICT_FIELDS = ("shape", "device", "_type")  # a TensorDict meta.json's own fields, not entries
_MAX_DEPTH = 8  # nesting of entries: a crafted folder cannot make the walk recurse without end


class DatasetError(ProtopoolError, RuntimeError):
    """A teacher dataset folder is missing, empty, corrupt or holds invalid values."""


def new_buffer(size: int, scratch_dir: Path | None = None, batch_size: int = 32) -> TensorDictReplayBuffer:
    """A replay buffer of the datasets' kind: ``LazyMemmapStorage(size)`` (its files under
    ``scratch_dir``, or a temporary folder) with ``SamplerWithoutReplacement``."""
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(size, scratch_dir=scratch_dir),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=batch_size,
    )


# ---- integrity: the files a dataset stores, checked before they are mapped ------------------------------------------


@dataclass
class DatasetCheck:
    """What :meth:`TeacherDataset.verify` found in a dataset folder.

    Attributes:
        path: the dataset folder.
        rows: the rows ``meta.json`` declares.
        files: the stored files checked.
        problems: one line per problem found (none: the dataset is sound).
        notes: what could not be checked, e.g. the hashes of a dataset written before they were recorded.

    Examples:
        >>> check = TeacherDataset.verify(dataset.path)
        >>> check.ok, check.problems
        (True, [])
    """

    path: Path
    rows: int = 0
    files: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


class _Leaf(NamedTuple):
    """One stored entry: its key, its file (absolute, and relative to the dataset folder for
    messages and ``meta.json``), its layout and, when recorded, the sha256 of its bytes."""

    key: NestedKey
    file: Path
    rel: str
    dtype: torch.dtype
    shape: torch.Size
    sha256: str | None = None

    @property
    def nbytes(self) -> int:
        return self.shape.numel() * self.dtype.itemsize

    @property
    def name(self) -> str:
        return f"{self.rel} (entry {self.key!r})"

    def record(self) -> dict[str, Any]:
        """The entry of ``meta.json``'s ``files`` that describes this file."""
        record = {
            "key": list(self.key) if isinstance(self.key, tuple) else self.key,
            "file": self.rel,
            "dtype": str(self.dtype).removeprefix("torch."),
            "shape": list(self.shape),
            "bytes": self.nbytes,
        }
        return record | ({"sha256": self.sha256} if self.sha256 is not None else {})


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_key(value: Any) -> bool:
    """A ``NestedKey`` as JSON holds one: a name, or a non-empty list of names."""
    if isinstance(value, list):
        return bool(value) and all(isinstance(part, str) and part for part in value)
    return isinstance(value, str) and bool(value)


def _plain(key: NestedKey) -> NestedKey:
    """``key`` as TensorDict lists its leaves: a name, or a tuple of two names or more."""
    return key[0] if isinstance(key, tuple) and len(key) == 1 else key


def _as_key(value: str | list[str]) -> NestedKey:
    """A JSON key as TensorDict names it: ``"latent"``, or a tuple for a nested one."""
    if isinstance(value, list):
        return value[0] if len(value) == 1 else tuple(value)
    return value


#: the fields of ``meta.json`` besides ``format``, ``size`` and ``files``: the test each must
#: pass, and what it should be; fields not listed are kept, unchecked (a later version's)
_FIELDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "latent_key": (_is_key, "an entry name (a string or a list of strings)"),
    "label_key": (_is_key, "an entry name (a string or a list of strings)"),
    "logits_key": (_is_key, "an entry name (a string or a list of strings)"),
    "latent_dim": (lambda v: _is_int(v) and v >= 1, "a positive integer"),
    "num_actions": (lambda v: _is_int(v) and v >= 1, "a positive integer"),
    "episodes": (lambda v: _is_int(v) and v >= 0, "a non-negative integer"),
    "discrete": (lambda v: isinstance(v, bool), "true or false"),
    "has_logits": (lambda v: isinstance(v, bool), "true or false"),
    "teacher_returns": (lambda v: isinstance(v, list) and all(map(_is_number, v)), "a list of numbers"),
    "exploration_type": (lambda v: isinstance(v, str) and v in ("deterministic", "random"), "deterministic or random"),
    "epsilon": (lambda v: _is_number(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "exploration": (lambda v: isinstance(v, str) or _is_number(v), "a mode name or a number"),
    "seed": (lambda v: v is None or _is_int(v), "an integer"),
}
_REQUIRED = ("latent_key",)  # the others have defaults, or only some uses need them


def _read_meta(path: Path) -> dict[str, Any]:
    """``path/meta.json`` as a dict, or a :class:`DatasetError` saying why it is not one."""
    meta_file = path / "meta.json"
    if not meta_file.is_file():
        raise DatasetError(
            f"{path} is not a teacher dataset (no meta.json): create one with "
            "`protopool collect` or torchrl_protopool.collect_teacher_dataset."
        )
    try:
        meta = json.loads(meta_file.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise DatasetError(f"{meta_file} is corrupt (not UTF-8 JSON: {err}): collect the dataset again.") from err
    if not isinstance(meta, dict):
        raise DatasetError(
            f"{meta_file} is corrupt: it holds a JSON {type(meta).__name__}, not an object of the dataset's fields."
        )
    return meta


def _header_problem(path: Path, meta: dict[str, Any]) -> str | None:
    """What makes the folder unreadable at all: an unknown format, no rows."""
    if meta.get("format") not in READABLE_FORMATS:
        return f"{path} holds format {meta.get('format')!r} (meta.json field 'format'), expected {FORMAT!r}."
    size = meta.get("size")
    if not _is_int(size) or size < 0:
        return f"meta.json field 'size' should be the number of rows (an integer), got {size!r}."
    if size == 0:
        return f"{path} is an empty dataset: collect at least one teacher episode."
    return None


def _field_problems(meta: dict[str, Any]) -> list[str]:
    """The fields of ``meta.json`` whose type or value is wrong, one line each."""
    problems = []
    for name, (valid, expected) in _FIELDS.items():
        if (name in meta or name in _REQUIRED) and not valid(meta.get(name)):
            problems.append(_bad_field(meta, name, expected))
    return problems


def _bad_field(meta: dict[str, Any], name: str, expected: str) -> str:
    got = repr(meta[name]) if name in meta else "nothing"
    return f"meta.json field {name!r} should be {expected}, got {got[:80]}"


def _safe_file(path: Path, rel: Any) -> Path | None:
    """``path/rel`` if ``rel`` names a ``.memmap`` file under the storage folder (no ``..``,
    not absolute), else ``None``: a crafted ``meta.json`` cannot point outside the dataset."""
    if not isinstance(rel, str):
        return None
    parts = PurePosixPath(rel).parts
    inside = parts[: len(STORAGE_DIR.parts)] == STORAGE_DIR.parts and len(parts) > len(STORAGE_DIR.parts)
    if not inside or any(p in ("", ".", "..") or "\\" in p or "\0" in p for p in parts) or not rel.endswith(".memmap"):
        return None
    return path.joinpath(*parts)


def _recorded_leaf(path: Path, i: int, record: Any) -> _Leaf | str:
    """Entry ``i`` of ``meta.json``'s ``files``, or the line saying what is wrong with it."""
    where = f"meta.json field 'files' entry {i}"
    if not isinstance(record, dict):
        return f"{where} should be an object, got {type(record).__name__}"
    file = _safe_file(path, record.get("file"))
    if file is None:
        return f"{where} names file {record.get('file')!r}, not a .memmap file under {STORAGE_DIR}/"
    if not _is_key(record.get("key")):
        return f"{where} ({record['file']}) has key {record.get('key')!r}, not an entry name"
    dtype = _DTYPES.get(record.get("dtype")) if isinstance(record.get("dtype"), str) else None
    shape = record.get("shape")
    if dtype is None:
        return f"{where} ({record['file']}) has dtype {record.get('dtype')!r}, expected one of {sorted(_DTYPES)}"
    if not isinstance(shape, list) or not shape or not all(_is_int(d) and d >= 0 for d in shape):
        return f"{where} ({record['file']}) has shape {shape!r}, not a list of sizes"
    leaf = _Leaf(_as_key(record["key"]), file, record["file"], dtype, torch.Size(shape), record.get("sha256"))
    if record.get("bytes") != leaf.nbytes:
        got = record.get("bytes")
        return f"{where} ({record['file']}) records {got!r} bytes, but its shape and dtype make {leaf.nbytes}"
    if leaf.sha256 is not None and not (isinstance(leaf.sha256, str) and re.fullmatch("[0-9a-f]{64}", leaf.sha256)):
        return f"{where} ({record['file']}) has sha256 {leaf.sha256!r}, not 64 hex digits"
    return leaf


def _recorded_leaves(path: Path, records: Any) -> tuple[list[_Leaf], list[str]]:
    """The entries ``meta.json`` records, and the lines saying which records are wrong."""
    if not isinstance(records, list) or not records:
        return [], ["meta.json field 'files' should be a non-empty list of the stored files"]
    leaves, problems = [], []
    for i, record in enumerate(records):
        leaf = _recorded_leaf(path, i, record)
        (problems if isinstance(leaf, str) else leaves).append(leaf)
    keys_seen: set[NestedKey] = set()
    files_seen: set[str] = set()
    for leaf in leaves:
        if leaf.key in keys_seen or leaf.rel in files_seen:
            problems.append(f"meta.json field 'files' records {leaf.name} twice")
        keys_seen.add(leaf.key)
        files_seen.add(leaf.rel)
    return leaves, problems


def _legacy_leaves(path: Path) -> tuple[list[_Leaf], list[str]]:
    """The entries of a dataset whose ``meta.json`` records no files, from the JSON that
    TensorDict writes beside the memmaps (``buffer/storage/meta.json`` and those of nested
    entries); the folder's pickles are never opened."""
    leaves: list[_Leaf] = []
    problems: list[str] = []
    _walk_tensordict_meta(path, STORAGE_DIR, (), leaves, problems)
    file = path.joinpath(*STORAGE_DIR.parts, "storage_metadata.json")  # ReplayBuffer.dumps()'s filled length
    with contextlib.suppress(OSError, ValueError, RecursionError):
        filled = json.loads(file.read_bytes().decode("utf-8"))
        if isinstance(filled, dict) and _is_int(filled.get("len")) and leaves and filled["len"] != leaves[0].shape[0]:
            problems.append(f"{STORAGE_DIR}/storage_metadata.json says {filled['len']} rows were filled, not all")
    return leaves, problems


def _walk_tensordict_meta(
    path: Path, folder: PurePosixPath, prefix: tuple[str, ...], leaves: list[_Leaf], problems: list[str]
) -> None:
    """Add the tensors that ``folder/meta.json`` (TensorDict's memmap metadata) lists to
    ``leaves``, recursing into nested TensorDicts; anything else is a problem, not loaded."""
    try:
        entries = json.loads(path.joinpath(*folder.parts, "meta.json").read_bytes().decode("utf-8"))
    except FileNotFoundError:
        problems.append(f"{folder}/meta.json is missing")
        return
    except (OSError, ValueError, RecursionError) as err:  # ValueError: bad UTF-8 or JSON
        problems.append(f"{folder}/meta.json is corrupt ({err})")
        return
    if not isinstance(entries, dict):
        problems.append(f"{folder}/meta.json is corrupt: not a JSON object")
        return
    for name, entry in entries.items():
        if name in _TENSORDICT_FIELDS:
            continue
        key = _as_key([*prefix, name])
        dtype = entry.get("dtype") if isinstance(entry, dict) else None
        dtype = _DTYPES.get(dtype.removeprefix("torch.")) if isinstance(dtype, str) else None
        shape = entry.get("shape") if isinstance(entry, dict) else None
        plain_name = name not in ("", ".", "..") and not any(c in name for c in "/\\\0")
        if plain_name and isinstance(entry, dict) and entry.get("type") == "TensorDict" and len(prefix) < _MAX_DEPTH:
            _walk_tensordict_meta(path, folder / name, (*prefix, name), leaves, problems)
        elif (
            plain_name
            and dtype is not None
            and not entry.get("is_nested")
            and isinstance(shape, list)
            and shape
            and all(_is_int(d) and d >= 0 for d in shape)
        ):
            rel = f"{folder}/{name}.memmap"
            leaves.append(_Leaf(key, path / rel, rel, dtype, torch.Size(shape)))
        else:  # e.g. NonTensorData, which TensorDict may pickle: refused, not read
            kind = entry.get("type", entry.get("dtype")) if isinstance(entry, dict) else type(entry).__name__
            problems.append(f"{folder}/meta.json entry {key!r} is not a plain tensor ({kind!r}): it is not loaded")


def _storage_leaves(path: Path, meta: dict[str, Any]) -> tuple[list[_Leaf], list[str], list[str]]:
    """The stored entries ``(leaves, problems, notes)``: as ``meta.json`` records them, or
    for a dataset written before it did, as TensorDict's own metadata lists them."""
    if "files" in meta:
        leaves, problems = _recorded_leaves(path, meta["files"])
        unhashed = sum(leaf.sha256 is None for leaf in leaves)
        notes = [f"{unhashed} of the {len(leaves)} files have no recorded sha256: their bytes are not checked"]
        return leaves, problems, notes if unhashed else []
    leaves, problems = _legacy_leaves(path)
    note = (
        "meta.json records no file sizes or hashes (the dataset was written before they were): the files were "
        f"checked against the shapes in {STORAGE_DIR}/meta.json, not their bytes; "
        "TeacherDataset.load(path).save(path) records them"
    )
    return leaves, problems, [note]


def _file_problem(leaf: _Leaf, size: int) -> str | None:
    """Whether ``leaf``'s file is there with exactly the bytes its shape needs (a stat, no read)."""
    if leaf.shape[0] != size:
        return f"{leaf.name} holds {leaf.shape[0]} rows, but meta.json field 'size' is {size}"
    try:
        info = leaf.file.stat()
    except FileNotFoundError:
        return f"{leaf.name} is missing"
    except OSError as err:
        return f"{leaf.name} cannot be read ({err})"
    if not stat.S_ISREG(info.st_mode):
        return f"{leaf.name} is not a regular file"
    if info.st_size != leaf.nbytes:
        how = "truncated" if info.st_size < leaf.nbytes else "longer than its shape"
        return f"{leaf.name} holds {info.st_size} bytes, expected {leaf.nbytes}: it is {how}"
    return None


def _entry_problems(meta: dict[str, Any], leaves: list[_Leaf]) -> list[str]:
    """The entries ``meta.json`` names (latents, labels, logits) that are not stored, or
    whose width is not the ``latent_dim`` / ``num_actions`` it declares."""
    stored = {leaf.key: leaf for leaf in leaves}
    named = (
        ("latent_key", None, True),
        ("label_key", keys.TEACHER_ACTION, "label_key" in meta or "discrete" in meta),
        ("logits_key", keys.TEACHER_LOGITS, meta.get("has_logits") is True),
    )
    problems = []
    for name, default, required in named:
        key = _as_key(meta[name]) if _is_key(meta.get(name)) else default
        if not required or key is None:
            continue
        if key not in stored:
            problems.append(f"meta.json field {name!r} names entry {key!r}, which is not stored")
        elif (problem := _width_problem(meta, name, stored[key])) is not None:
            problems.append(problem)
    return problems


def _width_problem(meta: dict[str, Any], name: str, leaf: _Leaf) -> str | None:
    """Whether the entry that field ``name`` names is as wide as ``meta.json`` says."""
    width = leaf.shape[-1] if len(leaf.shape) >= 2 else None
    if name == "latent_key":
        dim = meta.get("latent_dim")
        if _is_int(dim) and width != dim:
            return f"meta.json field 'latent_dim' is {dim}, but the stored latents {leaf.key!r} have size {width}"
        return None
    actions, discrete = meta.get("num_actions"), meta.get("discrete")
    if not _is_int(actions) or not isinstance(discrete, bool):
        return None
    if name == "label_key" and discrete and width in (None, 1):
        return None  # class indices, not one-hot: their range is checked by TeacherDataset.verify
    if width != actions:
        what = "labels" if name == "label_key" else "logits"
        return f"meta.json field 'num_actions' is {actions}, but the stored {what} {leaf.key!r} are {width} wide"
    return None


def _sha256(file: Path) -> str:
    """The sha256 of ``file``, read in blocks (plain reads: no map stays resident)."""
    digest = hashlib.sha256()
    with open(file, "rb") as stream:
        while block := stream.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def _check_storage(path: Path, meta: dict[str, Any], hashes: bool) -> tuple[list[_Leaf], DatasetCheck, bool]:
    """The stored entries, what is wrong with them (``meta.json``'s fields, each file's
    presence and size, a stat each, and with ``hashes`` each file's sha256, reading every
    byte), and whether every file can be mapped (each is there, of its size)."""
    check = DatasetCheck(path, rows=meta["size"])
    check.problems += _field_problems(meta)
    leaves, problems, check.notes = _storage_leaves(path, meta)
    mappable = not problems
    check.problems += problems
    for leaf in leaves:
        problem = _file_problem(leaf, meta["size"])
        mappable = mappable and problem is None
        if problem is None and hashes and leaf.sha256 is not None and _sha256(leaf.file) != leaf.sha256:
            problem = f"{leaf.name} does not match its recorded sha256: its bytes changed after it was saved"
        check.problems += [problem] if problem is not None else []
    check.problems += _entry_problems(meta, leaves)
    check.files = len(leaves)
    return leaves, check, mappable


def _corrupt(path: Path, problems: list[str]) -> str:
    shown = "; ".join(problems[:4]) + (f"; and {len(problems) - 4} more" if len(problems) > 4 else "")
    return (
        f"the teacher dataset {path} is corrupt or incomplete: {shown}. Restore its files or collect it again "
        f"(`protopool verify {path}` lists every problem)."
    )


def _map_read_only(file: str | Path, dtype: torch.dtype, shape: Sequence[int]) -> MemoryMappedTensor:
    """``file`` mapped copy-on-write from a read-only descriptor: unlike
    ``MemoryMappedTensor.from_filename``, which maps a writable file shared and so extends a
    short one with zeros, a short file raises, and writes into the tensor never reach it."""
    shape = torch.Size(shape)
    try:
        if shape.numel() == 0:
            tensor = torch.empty(shape, dtype=dtype)
        else:
            tensor = torch.from_file(str(file), shared=False, size=shape.numel(), dtype=dtype).view(shape)
    except RuntimeError as err:  # a file removed or shortened after the dataset was checked
        raise DatasetError(f"{file} changed on disk: {err}") from err
    out = MemoryMappedTensor(tensor)
    out.filename, out._handler, out.index, out.parent_shape = str(file), None, None, shape
    return out


def _mapped_buffer(leaves: list[_Leaf], size: int) -> TensorDictReplayBuffer:
    """A full replay buffer of the datasets' kind over the (checked) files of ``leaves``."""
    rows = TensorDict({}, batch_size=[size], device="cpu")
    for leaf in leaves:
        rows.set(leaf.key, _map_read_only(leaf.file, leaf.dtype, leaf.shape))
    # what torchrl's own checkpointer sets when it loads a storage; no cleanup at exit, since
    # torchrl deletes the folder of a temporary storage's files, and these are the dataset's
    storage = LazyMemmapStorage(size, auto_cleanup=False)
    storage._storage, storage.initialized, storage._len = rows, True, size
    buffer = TensorDictReplayBuffer(storage=storage, sampler=SamplerWithoutReplacement(drop_last=False), batch_size=32)
    buffer._writer._cursor, buffer._writer._write_count = 0, size  # as after extending it with the rows
    return buffer


def _bad_label_rows(label: torch.Tensor, num_actions: Any) -> torch.Tensor:
    """Which rows of a discrete teacher's labels are neither one-hot nor a class index in range."""
    flat = label.reshape(len(label), -1)
    if flat.shape[1] > 1:  # one-hot
        return ~(((flat == 0) | (flat == 1)).all(1) & (flat.sum(1) == 1))
    index = flat[:, 0]
    bad = index < 0
    if index.is_floating_point():
        bad |= index != index.round()
    return bad | (index >= num_actions) if _is_int(num_actions) else bad


def _content_problems(dataset: TeacherDataset, leaves: list[_Leaf]) -> list[str]:
    """One pass over the rows: the first NaN/inf of each floating entry and the first invalid
    label (discrete teachers), one line each."""
    names = {leaf.key: leaf.name for leaf in leaves}
    checked = [leaf.key for leaf in leaves if leaf.dtype.is_floating_point]
    label = _plain(dataset.label_key)
    label = label if dataset.meta.get("discrete") is True and label in names else None
    found: dict[NestedKey, str] = {}
    labels_bad: str | None = None
    for start, chunk in dataset.iter_chunks(keys=list(dict.fromkeys([*checked, *([label] if label else [])]))):
        for key in checked:
            value = chunk.get(key).as_subclass(torch.Tensor)
            bad = ~torch.isfinite(value.reshape(len(value), -1)).all(1)
            if key not in found and bad.any():
                found[key] = f"{names[key]} holds NaN/inf at row {start + int(bad.nonzero()[0])}"
        if label is not None and labels_bad is None:
            bad = _bad_label_rows(chunk.get(label).as_subclass(torch.Tensor), dataset.meta.get("num_actions"))
            if bad.any():
                labels_bad = f"{names[label]} holds an invalid label at row {start + int(bad.nonzero()[0])}"
    return [*found.values(), *([labels_bad] if labels_bad else [])]


def _swap_in(new: Path, target: Path) -> None:
    """Put the folder ``new`` in place of ``target`` (two renames); the old folder stays as
    ``.NAME-old-*`` until :func:`_remove_leftovers` (its files stay readable through any map
    of them until that map is dropped)."""
    old = target.with_name(f".{target.name}-old-{uuid.uuid4().hex[:8]}")
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)


def _remove_leftovers(path: Path) -> None:
    """Delete what a save of the dataset folder ``path`` writes on the way: the storage being
    written (``.buffer-*``), the storage replaced (``.buffer-old-*``), ``meta.json``'s temporary.
    A save removes its own once its ``meta.json`` is in place, and those of a killed save first."""
    for leftover in path.glob(".buffer-*"):
        shutil.rmtree(leftover, ignore_errors=True)
    for leftover in path.glob(".meta-*.json"):
        leftover.unlink(missing_ok=True)


def _file_of(tensor: torch.Tensor) -> str | None:
    try:
        return tensor.filename if isinstance(tensor, MemoryMappedTensor) else None
    except RuntimeError:  # a memory-mapped tensor in anonymous shared memory
        return None


def _remapped(td: TensorDictBase) -> TensorDictBase:
    """``td`` through fresh memory maps of its files (leaves without a file as they are)."""

    def fresh(tensor: torch.Tensor) -> torch.Tensor:
        name = _file_of(tensor)
        return _map_read_only(name, tensor.dtype, tensor.shape) if name else tensor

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


class TeacherDataset:
    """A teacher dataset on disk: the replay buffer and its metadata.

    Iterating over :attr:`buffer` gives one epoch of shuffled batches
    (``SamplerWithoutReplacement``); :meth:`iter_chunks` streams it in order and
    :meth:`rows` / :meth:`reader` read rows by index, both with bounded memory however
    large the dataset (see :class:`RowReader`).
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

    def grown(self, capacity: int, scratch_dir: str | Path | None = None, size: int | None = None) -> TeacherDataset:
        """A copy of this dataset in a buffer with room for ``capacity`` rows, for
        :meth:`append` (online distillation); with ``size``, of its first ``size`` rows only.
        Rows without a ``source`` get 0 (the teacher's own episodes)."""
        size = len(self) if size is None else size
        if not 0 <= size <= len(self):
            raise ValueError(f"size {size} is not in [0, {len(self)}] (the rows of the dataset).")
        if capacity < size:
            raise ValueError(f"capacity {capacity} is smaller than the dataset ({size} rows).")
        buffer = new_buffer(capacity, Path(scratch_dir) if scratch_dir is not None else None, 32)
        for _, chunk in self.iter_chunks(rows=(0, size)):
            chunk = chunk.to_tensordict()
            if "source" not in chunk.keys():
                chunk["source"] = torch.zeros(len(chunk), dtype=torch.long)
            buffer.extend(chunk)
        return TeacherDataset(buffer, {**self.meta, "size": size, "capacity": capacity})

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
        """Write the rows under ``path/buffer/storage`` (TensorDict's memmap format) and
        ``meta.json``, which records each file's entry, dtype, shape, bytes and sha256 for
        :meth:`load` and :meth:`verify` (a :meth:`grown` dataset writes its rows only).

        The files are written beside the old ones and swapped in, so a dataset mapped from
        ``path`` (e.g. the one being saved) keeps reading the old files until it is dropped.
        A freshly collected dataset whose buffer already lies there is hashed in place.

        Args:
            path: the dataset folder (created if missing; a dataset there is replaced).

        Examples:
            >>> dataset.grown(len(dataset) + 100).save("copy")  # a folder of the working directory
            >>> TeacherDataset.verify("copy").ok
            True
        """
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        _remove_leftovers(path)
        if self._lies_in(path / STORAGE_DIR) and not self._read_only and self.buffer.storage.max_size == len(self):
            leaves = self._hashed_in_place(path)
        else:
            own = self._lies_in(path / "buffer")
            leaves = self._write_storage(path)
            if own:  # the old files are gone: map the new ones
                self.buffer, self._read_only = _mapped_buffer(leaves, len(self)), True
                self.meta.pop("capacity", None)
        meta = {k: v for k, v in self.meta.items() if k not in ("capacity", "files")}
        meta |= {"format": FORMAT, "size": len(self), "files": [leaf.record() for leaf in leaves]}
        tmp = path / f".meta-{uuid.uuid4().hex[:8]}.json"
        tmp.write_text(json.dumps(meta, indent=2))
        os.replace(tmp, path / "meta.json")  # a reader sees the old meta.json or the new one, never half of one
        _remove_leftovers(path)  # the old storage: only now that meta.json no longer names it
        self.path = path

    def _lies_in(self, folder: Path) -> bool:
        """Whether every stored entry's file lies under ``folder``."""
        root = folder.resolve()
        names = [_file_of(t) for t in self.buffer.storage._storage.values(True, True)]
        return all(name is not None and Path(name).resolve().is_relative_to(root) for name in names)

    def _hashed_in_place(self, path: Path) -> list[_Leaf]:
        """The records of a buffer whose files already are ``path``'s (collection writes them there)."""
        leaves = []
        for key, tensor in self.buffer.storage._storage.items(True, True):
            file = Path(_file_of(tensor)).resolve()
            leaf = _Leaf(key, file, file.relative_to(path.resolve()).as_posix(), tensor.dtype, tensor.shape)
            if file.stat().st_size != leaf.nbytes:
                raise DatasetError(f"{leaf.name} holds {file.stat().st_size} bytes, expected {leaf.nbytes}.")
            leaves.append(leaf._replace(sha256=_sha256(file)))
        return leaves

    def _write_storage(self, path: Path) -> list[_Leaf]:
        """Write the rows into a new storage folder beside ``path/buffer``, hashing them as they
        are written, then swap it in; returns the records of its files."""
        tmp = path / f".buffer-{uuid.uuid4().hex[:8]}"
        try:
            # TensorDict lays the folder out (its JSON metadata, files of the right sizes) ...
            layout = self.all_rows.memmap_like(prefix=tmp / "storage")
            leaves = []
            for key, tensor in layout.items(True, True):
                rel = "buffer/" + Path(tensor.filename).resolve().relative_to(tmp.resolve()).as_posix()
                leaves.append(_Leaf(key, Path(tensor.filename), rel, tensor.dtype, tensor.shape))
            del layout  # its maps: the files are written through plain writes below
            digests = [hashlib.sha256() for _ in leaves]
            # ... and the rows are streamed into its files with plain writes: memory stays bounded
            with contextlib.ExitStack() as stack:
                streams = [stack.enter_context(open(leaf.file, "r+b")) for leaf in leaves]
                for _, chunk in self.iter_chunks():
                    for leaf, stream, digest in zip(leaves, streams, digests, strict=True):
                        data = chunk.get(leaf.key).as_subclass(torch.Tensor).contiguous().reshape(-1).view(torch.uint8)
                        stream.write(data.numpy())
                        digest.update(data.numpy())
            _swap_in(tmp, path / "buffer")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return [
            leaf._replace(file=path / leaf.rel, sha256=digest.hexdigest())
            for leaf, digest in zip(leaves, digests, strict=True)
        ]

    @classmethod
    def load(
        cls, path: str | Path, batch_size: int | None = None, check_finite: bool = True, verify: bool = False
    ) -> TeacherDataset:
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
            batch_size: deprecated and ignored: the training batch size is
                :class:`~torchrl_protopool.DistillConfig`'s.
            check_finite: raise on NaN/inf in the latents, labels or logits.
            verify: check the files' hashes too (see :meth:`verify` for every check).

        Raises:
            DatasetError: the folder is not a dataset, is empty, corrupt, incomplete or
                inconsistent with its ``meta.json``, or holds NaN/inf; the message names the
                file, entry or field.

        Examples:
            >>> loaded = TeacherDataset.load(dataset.path)
            >>> loaded = TeacherDataset.load(dataset.path, verify=True)  # e.g. from elsewhere: check the bytes
            >>> len(loaded) == len(dataset)
            True
        """
        if batch_size is not None:
            warnings.warn(
                "TeacherDataset.load(batch_size=) has no effect and is deprecated: set DistillConfig.batch_size",
                DeprecationWarning,
                stacklevel=2,
            )
        path = Path(path)
        meta = _read_meta(path)
        header = _header_problem(path, meta)
        if header is not None:
            raise DatasetError(header)
        leaves, check, _ = _check_storage(path, meta, hashes=verify)
        if not check.ok:
            raise DatasetError(_corrupt(path, check.problems))
        if verify and check.notes:
            warnings.warn(f"{path}: {' '.join(check.notes)}", stacklevel=2)
        meta = {k: v for k, v in meta.items() if k != "files"}  # they describe these files, not the rows
        dataset = cls(_mapped_buffer(leaves, meta["size"]), meta, path)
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
            not be checked (a dataset written before hashes were recorded has none).

        Examples:
            >>> check = TeacherDataset.verify(dataset.path)
            >>> print(check.problems or f"ok: {check.rows == len(dataset)}")
            ok: True
        """
        path = Path(path)
        try:
            meta = _read_meta(path)
        except DatasetError as err:
            return DatasetCheck(path, problems=[str(err)])
        header = _header_problem(path, meta)
        if header is not None:
            return DatasetCheck(path, problems=[header])
        leaves, check, mappable = _check_storage(path, meta, hashes=True)
        if mappable:  # read the rows once, even when a hash differs: what changed may show
            dataset = cls(_mapped_buffer(leaves, meta["size"]), meta, path)
            check.problems += _content_problems(dataset, leaves)
        return check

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
