"""Teacher dataset integrity: no pickle is ever loaded, damaged files and meta.json fields
are refused by name, and ``protopool verify`` checks everything (real files, real CLI)."""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_protopool import DatasetError, TeacherDataset, collect_teacher_dataset, make_env
from torchrl_protopool.data.teacher_dataset import FORMAT, new_buffer

STORAGE = Path("buffer", "storage")


@pytest.fixture(scope="module")
def source(teacher, tmp_path_factory) -> Path:
    """One real episode of the bundled teacher, collected once; each test damages a copy."""
    path = tmp_path_factory.mktemp("integrity") / "data"
    collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, path, seed=3, progress=False)
    return path


@pytest.fixture
def data(source, tmp_path) -> Path:
    return Path(shutil.copytree(source, tmp_path / "data"))


def _cli_verify(path: Path) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "torchrl_protopool.cli", "verify", str(path)]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=path.parent)


class _CreatesFile:
    """Unpickling this creates ``path``: the crafted file a shared dataset could carry."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def _plant_pickles(folder: Path, marker: Path) -> None:
    """Crafted pickles where ``ReplayBuffer.loads`` and TensorDict look for them."""
    payload = pickle.dumps(_CreatesFile(marker))
    for rel in ("prefetch.pkl", "sampler.pkl", "storage/other.pkl", "storage/teacher/other.pkl"):
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(payload)


def _retired_copy(data: Path, path: Path) -> Path:
    """The dataset as a development version's format /1 wrote it: ``ReplayBuffer.dumps()``
    output (pickles included) and a meta.json without sizes or hashes."""
    rows = TeacherDataset.load(data).all_rows.to_tensordict()
    buffer = new_buffer(len(rows), path / STORAGE)
    buffer.extend(rows.exclude("index"))
    buffer.dumps(path / "buffer")
    meta = json.loads((data / "meta.json").read_text())
    meta = {k: v for k, v in meta.items() if k != "files"} | {"format": "torchrl_protopool.teacher_dataset/1"}
    (path / "meta.json").write_text(json.dumps(meta))
    return path


def _edit_meta(data: Path, **fields) -> None:
    meta = json.loads((data / "meta.json").read_text())
    (data / "meta.json").write_text(json.dumps({**meta, **fields}))


def test_an_untouched_dataset_records_its_files_loads_and_verifies(data):
    meta = json.loads((data / "meta.json").read_text())
    assert meta["format"] == FORMAT
    records = {tuple(r["key"]) if isinstance(r["key"], list) else r["key"]: r for r in meta["files"]}
    latent = records["latent"]
    assert latent["file"] == "buffer/storage/latent.memmap" and latent["dtype"] == "float32"
    assert latent["shape"] == [meta["size"], meta["latent_dim"]] and latent["bytes"] == meta["size"] * 64 * 4
    assert (data / latent["file"]).stat().st_size == latent["bytes"] and len(latent["sha256"]) == 64
    assert {("teacher", "action"), ("teacher", "logits"), "step", "episode"} <= records.keys()
    assert not list(data.rglob("*.pkl"))  # nothing pickled is written
    loaded = TeacherDataset.load(data, verify=True)
    assert len(loaded) == meta["size"] and "files" not in loaded.meta
    check = TeacherDataset.verify(data)
    assert check.ok and not check.notes and (check.rows, check.files) == (meta["size"], len(records))


def test_a_crafted_pickle_in_the_buffer_is_never_run(data, tmp_path):
    marker, control = tmp_path / "pwned", tmp_path / "control"
    pickle.loads(pickle.dumps(_CreatesFile(control)))
    assert control.exists()  # the payload does run when something unpickles it
    _plant_pickles(data / "buffer", marker)
    retired = _retired_copy(data, tmp_path / "retired")
    _plant_pickles(retired / "buffer", marker)
    assert (retired / "buffer" / "prefetch.pkl").exists()
    TeacherDataset.load(data, verify=True)
    assert TeacherDataset.verify(data).ok
    with pytest.raises(DatasetError, match="no longer read"):
        TeacherDataset.load(retired)
    assert not TeacherDataset.verify(retired).ok
    assert not marker.exists()
    done = _cli_verify(data)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip().splitlines()[-1] == f"ok: {len(TeacherDataset.load(data))} rows, 9 files verified"
    assert not marker.exists()


def test_a_dataset_of_a_retired_format_is_refused_with_the_fix(data, tmp_path):
    retired = _retired_copy(data, tmp_path / "retired")
    named = r"format 'torchrl_protopool\.teacher_dataset/1'.*no longer read.*collect it again with `protopool collect`"
    with pytest.raises(DatasetError, match=named):
        TeacherDataset.load(retired)
    assert [re.search(named, p) is not None for p in TeacherDataset.verify(retired).problems] == [True]
    done = _cli_verify(retired)
    assert done.returncode == 1 and re.search(named, done.stdout), done.stdout + done.stderr


@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_a_truncated_memmap_is_refused_and_never_extended(data, fraction):
    latent = data / STORAGE / "latent.memmap"
    size = int(latent.stat().st_size * fraction)
    os.truncate(latent, size)
    with pytest.raises(DatasetError, match=r"buffer/storage/latent\.memmap \(entry 'latent'\).*truncated"):
        TeacherDataset.load(data)
    assert latent.stat().st_size == size  # not re-extended with zeros
    check = TeacherDataset.verify(data)
    assert [p for p in check.problems if "latent.memmap" in p] and not check.ok
    assert latent.stat().st_size == size


def test_random_bytes_in_the_labels_fail_verify_on_the_hash(data):
    labels = data / STORAGE / "teacher" / "action.memmap"
    labels.write_bytes(os.urandom(labels.stat().st_size))
    TeacherDataset.load(data)  # the size is right: only the hash tells
    with pytest.raises(DatasetError, match=r"teacher/action\.memmap \(entry \('teacher', 'action'\)\).*sha256"):
        TeacherDataset.load(data, verify=True)
    done = _cli_verify(data)
    assert done.returncode == 1
    lines = done.stdout.strip().splitlines()
    assert any("teacher/action.memmap" in line and "sha256" in line for line in lines), done.stdout
    assert any("invalid label" in line for line in lines)  # read anyway: not one action per row
    assert "problem(s)" in done.stderr


@pytest.mark.parametrize(("file", "key"), [("latent.memmap", "'latent'"), ("step.memmap", "'step'")])
def test_a_deleted_memmap_names_its_entry(data, file, key):
    (data / STORAGE / file).unlink()
    with pytest.raises(DatasetError, match=rf"corrupt or incomplete: .*{file}.*\(entry {key}\) is missing"):
        TeacherDataset.load(data)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"latent_dim": 32}, r"field 'latent_dim' is 32, but the stored latents 'latent' have size 64"),
        ({"num_actions": "four"}, r"field 'num_actions' should be a positive integer, got 'four'"),
        ({"num_actions": 3}, r"field 'num_actions' is 3, but the stored labels \('teacher', 'action'\) are 4 wide"),
        ({"discrete": "yes"}, r"field 'discrete' should be true or false"),
        ({"size": "236"}, r"field 'size' should be the number of rows"),
        ({"size": 10}, r"holds \d+ rows, but meta\.json field 'size' is 10"),
        ({"latent_key": "latents"}, r"field 'latent_key' names entry 'latents', which is not stored"),
        ({"teacher_returns": "high"}, r"field 'teacher_returns' should be a list of numbers"),
        ({"format": "other/9"}, r"format 'other/9'"),
        ({"files": []}, r"field 'files' should be a non-empty list of the stored files"),
        ({"files": [{"key": "latent", "file": "../../../etc/passwd"}]}, r"'files' entry 0 names file '\.\./"),
    ],
)
def test_wrong_meta_json_fields_are_named(data, fields, named):
    _edit_meta(data, **fields)
    with pytest.raises(DatasetError, match=named):
        TeacherDataset.load(data)
    assert any(re.search(named, problem) for problem in TeacherDataset.verify(data).problems)


def test_a_meta_json_that_is_not_a_json_object_is_refused(data):
    (data / "meta.json").write_bytes(os.urandom(256) + b"\xff")
    with pytest.raises(DatasetError, match=r"meta\.json is corrupt \(not UTF-8 JSON"):
        TeacherDataset.load(data)
    (data / "meta.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match=r"meta\.json is corrupt: it holds a JSON list"):
        TeacherDataset.load(data)
    assert not TeacherDataset.verify(data).ok


def test_verify_finds_nan_in_any_entry(data, tmp_path):
    copy = TeacherDataset.load(data).grown(len(TeacherDataset.load(data)))
    copy.all_rows["observation"][7, 1] = float("inf")  # a view of the copy's storage
    copy.save(tmp_path / "inf")
    TeacherDataset.load(tmp_path / "inf")  # load checks the latents, labels and logits only
    assert TeacherDataset.verify(tmp_path / "inf").problems == [
        "buffer/storage/observation.memmap (entry 'observation') holds NaN/inf at row 7"
    ]


def test_a_dataset_saved_loaded_grown_and_appended_round_trips(data, tmp_path):
    loaded = TeacherDataset.load(data)
    n = len(loaded)
    grown = loaded.grown(n + 50)
    extra = loaded.rows(torch.arange(30)).exclude("index")
    extra["source"] = torch.ones(30, dtype=torch.long)
    grown.append(extra)
    grown.save(tmp_path / "grown")
    grown.save(tmp_path / "grown")  # saved twice, as the online rounds do: the second replaces the first
    back = TeacherDataset.load(tmp_path / "grown", verify=True)
    assert len(back) == n + 30 and back.meta["size"] == n + 30 and "capacity" not in back.meta
    for key in ("latent", ("teacher", "action"), "step"):
        assert torch.equal(back.all_rows[key][:n], loaded.all_rows[key])
        assert torch.equal(back.all_rows[key][n:], extra[key])
    assert back.all_rows["source"].tolist() == [0] * n + [1] * 30
    assert sorted(p.name for p in (tmp_path / "grown").iterdir()) == ["buffer", "meta.json"]
    # a loaded dataset saved over its own folder keeps reading its rows, now from the new files
    back.save(tmp_path / "grown")
    assert TeacherDataset.verify(tmp_path / "grown").ok
    assert torch.equal(back.rows([n, n + 29])["latent"], extra["latent"][[0, 29]])
    # a loaded dataset's files are mapped copy-on-write: writing into it never changes them
    back.all_rows["latent"][0] = 0.0
    assert TeacherDataset.verify(tmp_path / "grown").ok
