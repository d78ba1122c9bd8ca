"""The teacher dataset format: ``meta.json``'s schema, the integrity checks and the hashes.

Layout of a dataset folder::

    path/meta.json          what the dataset holds (sizes, keys, teacher returns) and, under
                            ``files``, each stored file's entry, dtype, shape, bytes and sha256
    path/buffer/storage/    the storage in TensorDict's memmap format: one raw ``.memmap``
                            file per entry and JSON ``meta.json`` files, nothing pickled

Every check here reads JSON and stats files; nothing in a folder is unpickled or mapped
before its files were found whole (:func:`check_storage`).
"""

from __future__ import annotations

import hashlib
import json
import re
import stat
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from tensordict.utils import NestedKey

from torchrl_protopool import keys
from torchrl_protopool.errors import ProtopoolError

if TYPE_CHECKING:
    from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["FORMAT", "STORAGE_DIR", "DatasetCheck", "DatasetError"]

#: what :meth:`TeacherDataset.save` writes and :meth:`TeacherDataset.load` reads: the
#: storage alone, its files recorded in ``meta.json``
FORMAT = "torchrl_protopool.teacher_dataset/2"
#: the formats of development versions, no longer read (``/1``: ``ReplayBuffer.dumps()`` output)
_RETIRED_FORMATS = ("torchrl_protopool.teacher_dataset/1",)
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


class DatasetError(ProtopoolError, RuntimeError):
    """A teacher dataset folder is missing, empty, corrupt or holds invalid values, or there is
    no room to write one."""


@dataclass
class DatasetCheck:
    """What :meth:`TeacherDataset.verify` found in a dataset folder.

    Attributes:
        path: the dataset folder.
        rows: the rows ``meta.json`` declares.
        files: the stored files checked.
        problems: one line per problem found (none: the dataset is sound).
        notes: what could not be checked, e.g. the bytes of files whose sha256 is not recorded.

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


class Leaf(NamedTuple):
    """One stored entry: its key, its file (absolute, and relative to the dataset folder for
    messages and ``meta.json``), its layout and, when known, the sha256 of its bytes."""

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


def plain_key(key: NestedKey) -> NestedKey:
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


def read_meta(path: Path) -> dict[str, Any]:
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


def header_problem(path: Path, meta: dict[str, Any]) -> str | None:
    """What makes the folder unreadable at all: a retired or unknown format, no rows."""
    if meta.get("format") in _RETIRED_FORMATS:
        return (
            f"{path} holds a dataset of format {meta['format']!r}, written by a development version and no "
            f"longer read (this version reads {FORMAT!r}): collect it again with `protopool collect` or "
            "torchrl_protopool.collect_teacher_dataset."
        )
    if meta.get("format") != FORMAT:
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
            got = repr(meta[name]) if name in meta else "nothing"
            problems.append(f"meta.json field {name!r} should be {expected}, got {got[:80]}")
    return problems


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


def _recorded_leaf(path: Path, i: int, record: Any) -> Leaf | str:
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
    leaf = Leaf(_as_key(record["key"]), file, record["file"], dtype, torch.Size(shape), record.get("sha256"))
    if record.get("bytes") != leaf.nbytes:
        got = record.get("bytes")
        return f"{where} ({record['file']}) records {got!r} bytes, but its shape and dtype make {leaf.nbytes}"
    if leaf.sha256 is not None and not (isinstance(leaf.sha256, str) and re.fullmatch("[0-9a-f]{64}", leaf.sha256)):
        return f"{where} ({record['file']}) has sha256 {leaf.sha256!r}, not 64 hex digits"
    return leaf


def _recorded_leaves(path: Path, records: Any) -> tuple[list[Leaf], list[str]]:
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


def _file_problem(leaf: Leaf, size: int) -> str | None:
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


def _entry_problems(meta: dict[str, Any], leaves: list[Leaf]) -> list[str]:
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


def _width_problem(meta: dict[str, Any], name: str, leaf: Leaf) -> str | None:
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


def sha256(file: Path) -> str:
    """The sha256 of ``file``, read in blocks (plain reads: no map stays resident)."""
    digest = hashlib.sha256()
    with open(file, "rb") as stream:
        while block := stream.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def check_storage(path: Path, meta: dict[str, Any], hashes: bool) -> tuple[list[Leaf], DatasetCheck, bool]:
    """The stored entries as ``meta.json`` records them, what is wrong with them (its fields,
    each file's presence and size, a stat each, and with ``hashes`` each file's sha256,
    reading every byte), and whether every file can be mapped (each is there, of its size)."""
    check = DatasetCheck(path, rows=meta["size"])
    check.problems += _field_problems(meta)
    leaves, problems = _recorded_leaves(path, meta.get("files"))
    if unhashed := sum(leaf.sha256 is None for leaf in leaves):
        check.notes.append(
            f"{unhashed} of the {len(leaves)} files have no recorded sha256: their bytes are not checked"
        )
    mappable = not problems
    check.problems += problems
    for leaf in leaves:
        problem = _file_problem(leaf, meta["size"])
        mappable = mappable and problem is None
        if problem is None and hashes and leaf.sha256 is not None and sha256(leaf.file) != leaf.sha256:
            problem = f"{leaf.name} does not match its recorded sha256: its bytes changed after it was saved"
        check.problems += [problem] if problem is not None else []
    check.problems += _entry_problems(meta, leaves)
    check.files = len(leaves)
    return leaves, check, mappable


def corrupt_message(path: Path, problems: list[str]) -> str:
    """The :class:`DatasetError` message of a dataset with ``problems``: the first few, and the fix."""
    shown = "; ".join(problems[:4]) + (f"; and {len(problems) - 4} more" if len(problems) > 4 else "")
    return (
        f"the teacher dataset {path} is corrupt or incomplete: {shown}. Restore its files or collect it again "
        f"(`protopool verify {path}` lists every problem)."
    )


# ---- the rows' values: NaN/inf and invalid labels -------------------------------------------------------------------

#: a test of rows: an entry's values for a chunk of rows → which of those rows it flags
RowTest = Callable[[torch.Tensor], torch.Tensor]


def nonfinite(value: torch.Tensor) -> torch.Tensor:
    """Which rows of ``value`` hold NaN or inf."""
    return ~torch.isfinite(value.reshape(len(value), -1)).all(1)


def bad_labels(num_actions: Any) -> RowTest:
    """The test of a discrete teacher's labels: rows neither one-hot nor a class index in range."""

    def flagged(label: torch.Tensor) -> torch.Tensor:
        flat = label.reshape(len(label), -1)
        if flat.shape[1] > 1:  # one-hot
            return ~(((flat == 0) | (flat == 1)).all(1) & (flat.sum(1) == 1))
        index = flat[:, 0]
        bad = index < 0
        if index.is_floating_point():
            bad |= index != index.round()
        return bad | (index >= num_actions) if _is_int(num_actions) else bad

    return flagged


def first_flagged(
    dataset: TeacherDataset, tests: Sequence[tuple[NestedKey, RowTest]], first_only: bool = False
) -> list[int | None]:
    """One pass over the rows of the entries that ``tests`` name: for each ``(key, test)``, the
    first row its test flags (``None``: none). With ``first_only`` the pass ends at the first
    chunk where any test flags a row (the rows of the others may then be ``None``)."""
    found: list[int | None] = [None] * len(tests)
    for start, chunk in dataset.iter_chunks(keys=list(dict.fromkeys(key for key, _ in tests))):
        for i, (key, test) in enumerate(tests):
            if found[i] is None and (bad := test(chunk.get(key).as_subclass(torch.Tensor))).any():
                found[i] = start + int(bad.nonzero()[0])
        if (first_only and any(row is not None for row in found)) or None not in found:
            break
    return found


def content_problems(dataset: TeacherDataset, leaves: list[Leaf]) -> list[str]:
    """One pass over the rows: the first NaN/inf of each floating entry and the first invalid
    label (discrete teachers), one line each."""
    names = {leaf.key: leaf.name for leaf in leaves}
    tests: list[tuple[NestedKey, RowTest]] = [(leaf.key, nonfinite) for leaf in leaves if leaf.dtype.is_floating_point]
    label = plain_key(dataset.label_key)
    if dataset.meta.get("discrete") is True and label in names:
        tests.append((label, bad_labels(dataset.meta.get("num_actions"))))
    problems = []
    for (key, test), row in zip(tests, first_flagged(dataset, tests), strict=True):
        if row is not None:
            what = "NaN/inf" if test is nonfinite else "an invalid label"
            problems.append(f"{names[key]} holds {what} at row {row}")
    return problems
