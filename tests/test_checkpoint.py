"""The one checkpoint format: kinds, versions, files of older releases, devices."""

from __future__ import annotations

import pytest
import torch

from torchrl_protopool import CheckpointError, SharedPWNet, StudentPolicy
from torchrl_protopool.checkpoint import FORMAT, VERSION, load_checkpoint, save_checkpoint


def test_round_trip_and_kind_and_version_checks(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, "distiller", {"lr": 0.1}, {"w": torch.ones(2)})
    ckpt = load_checkpoint(path, "distiller", required=("w",))
    assert (ckpt.kind, ckpt.version, ckpt.config) == ("distiller", VERSION, {"lr": 0.1})
    assert torch.equal(ckpt.state["w"], torch.ones(2))
    with pytest.raises(CheckpointError, match="is a distiller checkpoint, not a student"):
        load_checkpoint(path, "student")
    with pytest.raises(CheckpointError, match="lacks"):
        load_checkpoint(path, "distiller", required=("missing",))
    torch.save({"format": FORMAT, "version": VERSION + 1, "kind": "student", "config": {}, "state": {}}, path)
    with pytest.raises(CheckpointError, match="upgrade torchrl-protopool"):
        load_checkpoint(path, "student")
    torch.save([1, 2], path)
    with pytest.raises(CheckpointError, match="holds a list"):
        load_checkpoint(path, "student")
    with pytest.raises(ValueError, match="kind"):
        save_checkpoint(path, "optimizer", {}, {})


def test_student_of_an_older_release_still_loads(teacher, tmp_path):
    student = SharedPWNet(teacher, 4, 2)
    legacy = {"kind": "SharedPWNet", "config": student.student_config(), "head": student.head.state_dict()}
    torch.save(legacy, tmp_path / "old.pt")
    with pytest.warns(DeprecationWarning, match="older torchrl-protopool"):
        loaded = StudentPolicy.load(tmp_path / "old.pt", teacher)
    before, after = student.head.state_dict(), loaded.head.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    loaded.save(tmp_path / "new.pt")  # saving it again upgrades it
    assert torch.load(tmp_path / "new.pt", weights_only=True)["format"] == FORMAT


def test_tensors_saved_on_another_device_load_where_asked(teacher, tmp_path):
    """A GPU-trained student loads on a CPU-only machine: ``map_location`` moves every
    tensor (simulated here through the meta device, which CPU-only torch has)."""
    student = SharedPWNet(teacher, 4, 2)
    student.save(tmp_path / "s.pt")
    ckpt = load_checkpoint(tmp_path / "s.pt", "student", map_location="meta")
    assert all(t.device.type == "meta" for t in ckpt.state["head"].values())
    loaded = StudentPolicy.load(tmp_path / "s.pt", teacher, map_location="cpu")
    assert all(t.device.type == "cpu" for t in loaded.head.state_dict().values())


def test_changed_bytes_and_diverged_weights_are_refused(teacher, tmp_path):
    student = SharedPWNet(teacher, 4, 2)
    path = tmp_path / "s.pt"
    student.save(path)
    raw = torch.load(path, weights_only=True)
    raw["state"]["head"]["weight"] = raw["state"]["head"]["weight"] + 1e-3  # what flipped bytes do to a tensor
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="does not match its sha256"):
        StudentPolicy.load(path, teacher)
    with torch.no_grad():
        student.head.prototypes[0, 0] = float("nan")
    student.save(path)
    with pytest.raises(CheckpointError, match=r"NaN or inf in head\.prototypes"):
        StudentPolicy.load(path, teacher)


def test_flipped_bytes_in_the_file_are_refused(teacher, tmp_path):
    path = tmp_path / "s.pt"
    SharedPWNet(teacher, 4, 2).save(path)
    data = bytearray(path.read_bytes())
    # flip 64 bytes inside the largest tensor's stored data (past the zip headers)
    start = data.find(b"data/") + 2048
    for i in range(start, start + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        StudentPolicy.load(path, teacher)
