"""A teacher dataset's storage: a full disk is refused by name before anything is mapped
(the old dataset kept, nothing half-made left), and the TorchRL and tensordict behaviour the
storage relies on, pinned against the installed versions."""

from __future__ import annotations

import collections
import json
import pickle
import re
import shutil
from pathlib import Path

import gymnasium
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.envs import GymWrapper

from torchrl_protopool import DatasetError, TeacherDataset, collect_teacher_dataset, make_env
from torchrl_protopool.cli import main
from torchrl_protopool.data import storage
from torchrl_protopool.data.storage import map_read_only, new_buffer, row_bytes

_Usage = collections.namedtuple("_Usage", "total used free")
#: the message of a full disk: the folder, the bytes needed and the bytes free
NO_ROOM = (
    r"not enough free space for the teacher dataset's storage in (?P<folder>\S+): "
    r"\d+ rows need (?P<needed>\d+) bytes.* but (?P<free>\d+) bytes"
)


def _full_disk(monkeypatch, free: int = 4096, roomy: int = 0) -> list[Path]:
    """``shutil.disk_usage`` in the storage module says ``free`` bytes are left, after plenty
    for its first ``roomy`` calls (the storages made before); returns the folders asked about."""
    asked = []

    def usage(path):
        asked.append(Path(path))
        left = 2**40 if len(asked) <= roomy else free
        return _Usage(2**40, 2**40 - left, left)

    monkeypatch.setattr(storage.shutil, "disk_usage", usage)
    return asked


def _collect(teacher, path: Path, **kwargs) -> TeacherDataset:
    return collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, path, progress=False, **kwargs)


@pytest.fixture
def old(teacher, tmp_path) -> tuple[Path, str, torch.Tensor]:
    """A dataset already at ``tmp_path/data``: its folder, meta.json and latents."""
    path = tmp_path / "data"
    data = _collect(teacher, path, seed=0)
    return path, (path / "meta.json").read_text(), data.all_rows["latent"].as_subclass(torch.Tensor).clone()


def _kept(old: tuple[Path, str, torch.Tensor]) -> None:
    """The old dataset is whole and nothing of the refused one is left beside it."""
    path, meta, latents = old
    assert (path / "meta.json").read_text() == meta
    assert torch.equal(TeacherDataset.load(path, verify=True).all_rows["latent"], latents)
    assert sorted(p.name for p in path.iterdir()) == ["buffer", "meta.json"]


def test_a_full_disk_stops_a_collection_before_any_map_and_leaves_no_folder(teacher, tmp_path, monkeypatch):
    asked = _full_disk(monkeypatch)
    path = tmp_path / "data"
    with pytest.raises(DatasetError, match=NO_ROOM) as err:
        _collect(teacher, path)
    found = re.search(NO_ROOM, str(err.value))
    assert Path(found["folder"]).is_relative_to(path / ".scratch") and int(found["free"]) == 4096
    assert int(found["needed"]) > 4096 and asked
    assert not path.exists()  # no half-made dataset folder
    # the rows fit in the scratch folder but not where the dataset goes: refused there, all removed
    _full_disk(monkeypatch, roomy=1)
    with pytest.raises(DatasetError, match=re.escape(f"{path / 'buffer' / 'storage'}: ")):
        _collect(teacher, path)
    assert not path.exists()


def test_a_full_disk_keeps_the_dataset_an_overwrite_would_replace(teacher, old, monkeypatch):
    path = old[0]
    _full_disk(monkeypatch)
    with pytest.raises(DatasetError, match=NO_ROOM):
        _collect(teacher, path, seed=1, overwrite=True)
    _kept(old)
    # the new rows fit in the scratch folder (twice): the save's own copy of them is refused
    _full_disk(monkeypatch, roomy=2)
    with pytest.raises(DatasetError, match=rf"{path}/\.buffer-\w+: "):
        _collect(teacher, path, seed=1, overwrite=True)
    _kept(old)
    monkeypatch.undo()
    assert _collect(teacher, path, seed=1, overwrite=True).meta["seed"] == 1


def test_a_full_disk_is_refused_by_save_grown_and_append(old, tmp_path, monkeypatch):
    loaded = TeacherDataset.load(old[0])
    copy = loaded.grown(len(loaded) + 10, scratch_dir=tmp_path / "scratch")
    _full_disk(monkeypatch)
    with pytest.raises(DatasetError, match=NO_ROOM):
        copy.save(old[0])
    _kept(old)
    with pytest.raises(DatasetError, match=rf"{tmp_path / 'grown'}: {len(loaded) + 5} rows need"):
        loaded.grown(len(loaded) + 5, scratch_dir=tmp_path / "grown")
    assert not (tmp_path / "grown").exists()
    with pytest.raises(DatasetError, match=NO_ROOM):
        loaded.grown(len(loaded) + 5)  # tensordict's anonymous files: /dev/shm or the temporary folder
    extra = loaded.rows(torch.arange(3)).exclude("index")
    extra["source"] = torch.ones(3, dtype=torch.long)
    # the grown files are sparse: an online round's rows need room when they are written
    _full_disk(monkeypatch, free=64)
    with pytest.raises(DatasetError, match=rf"{tmp_path / 'scratch'}\S*: 3 rows need"):
        copy.append(extra)
    assert len(copy) == len(loaded)
    monkeypatch.undo()
    copy.append(extra)
    assert len(copy) == len(loaded) + 3


def test_protopool_collect_on_a_full_disk_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    _full_disk(monkeypatch, free=3 * 2**20)
    out = tmp_path / "run"
    assert main(["collect", "--episodes", "2", "--frame-size", "80x120", "--out", str(out)]) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("error: not enough free space") and f"{out / 'data'}" in error
    assert not (out / "data").exists()


def test_the_room_asked_for_is_what_the_storage_takes(tmp_path):
    """Every entry's bytes per row, and the index the buffer adds: the files' sizes."""
    rows = TensorDict({"x": torch.zeros(5, 3), ("teacher", "action"): torch.zeros(5, 2, dtype=torch.uint8)}, [5])
    buffer = new_buffer(7, tmp_path / "s")
    buffer.extend(rows)
    files = sum(f.stat().st_size for f in (tmp_path / "s").rglob("*.memmap"))
    assert files == 7 * row_bytes(rows) == 7 * (3 * 4 + 2 + 8)
    assert row_bytes(buffer.storage[:5]) == row_bytes(rows)  # a stored row's index counts once


# ---- what the storage relies on in torchrl and tensordict -----------------------------------------------------------


def test_torchrl_storages_behave_as_the_datasets_rely_on(tmp_path):
    """``new_buffer``: files made by the first ``extend`` (so checking the room before it is
    enough), an ``index`` stored per row; ``storage[:n]`` views that keep their files (readers
    remap them); ``TensorStorage(rows)``: full, never deleting the files it is given."""
    lazy = LazyMemmapStorage(10, scratch_dir=tmp_path / "lazy")
    buffer = TensorDictReplayBuffer(storage=lazy)
    assert not (tmp_path / "lazy").exists()
    buffer.extend(TensorDict({"x": torch.arange(4.0)}, [4]))
    assert sorted(p.name for p in (tmp_path / "lazy").glob("*.memmap")) == ["index.memmap", "x.memmap"]
    view = buffer.storage[:4]["x"]
    assert isinstance(view, MemoryMappedTensor) and Path(view.filename) == tmp_path / "lazy" / "x.memmap"
    view[1] = 7.0
    assert buffer.storage[:4]["x"][1] == 7.0  # a view, not a copy: tests write through it
    rows = TensorDict({"x": map_read_only(tmp_path / "lazy" / "x.memmap", torch.float32, [10])}, [10])
    full = TensorDictReplayBuffer(storage=TensorStorage(rows))
    assert len(full) == full.storage.max_size == 10
    del full, rows
    assert (tmp_path / "lazy" / "x.memmap").exists()


def test_read_only_maps_keep_their_file_and_pickle_as_from_filename(tmp_path):
    """``map_read_only`` sets the public fields ``from_filename`` sets (no private one): the
    file, which a slice keeps, and what pickling maps again."""
    file = tmp_path / "x.memmap"
    torch.arange(6.0).numpy().tofile(file)
    mapped = map_read_only(file, torch.float32, [3, 2])
    assert mapped.filename == str(file) and mapped[:2].filename == str(file)
    again = pickle.loads(pickle.dumps(mapped))
    assert isinstance(again, MemoryMappedTensor) and torch.equal(again, torch.arange(6.0).reshape(3, 2))
    mapped[0, 0] = 9.0  # copy-on-write: the file is unchanged
    assert torch.equal(torch.from_file(str(file), size=6, dtype=torch.float32), torch.arange(6.0))


def test_the_private_fields_of_torchrl_gym_wrapper_that_collection_reads():
    """``vector_envs.gym_vector_env`` rebuilds the vector env from the wrapper's gymnasium env and
    action encoding, which ``GymWrapper`` keeps only as ``_env`` and
    ``_categorical_action_encoding`` (it has no public accessor): they must still be those."""
    made = gymnasium.make("CartPole-v1")
    for encoding in (False, True):
        wrapper = GymWrapper(made, categorical_action_encoding=encoding)
        assert wrapper._env is made and wrapper._categorical_action_encoding is encoding


def test_the_dataset_meta_records_the_stored_files(tmp_path):
    """A dataset made from a buffer is saved in the current format whatever its origin."""
    buffer = new_buffer(4, tmp_path / "scratch")
    buffer.extend(TensorDict({"latent": torch.ones(4, 2)}, [4]))
    TeacherDataset(buffer, {"size": 4, "latent_key": "latent"}).save(tmp_path / "d")
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    assert sorted(r["file"] for r in meta["files"]) == ["buffer/storage/index.memmap", "buffer/storage/latent.memmap"]
    assert TeacherDataset.verify(tmp_path / "d").ok
    shutil.rmtree(tmp_path / "scratch")
    assert torch.equal(TeacherDataset.load(tmp_path / "d").all_rows["latent"], torch.ones(4, 2))
