"""One ``device`` through collection, train-teacher, explanations and the CLI: each test runs
on the CPU with an explicit ``device="cpu"``, and on CUDA where there is one (the ``device``
fixture); a teacher on another device than the one asked is refused with the fix."""

from __future__ import annotations

import copy

import pytest
import torch

from torchrl_protopool import SharedPWNet, collect_teacher_dataset, explain_decisions, keys, make_env
from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.cli import main as cli
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.teachers import PPOConfig, load_ppo_teacher, train_ppo_teacher


def test_collection_on_a_device_gives_the_rows_of_the_default(teacher, device):
    """The teacher acts and labels on ``device``, the envs step and the rows are kept on the CPU."""
    env = make_env("LunarLander-v3")
    reference = collect_teacher_dataset(env, teacher, 2, seed=3, progress=False).all_rows
    moved = copy.deepcopy(teacher).to(device)
    assert moved.device.type == device.type
    rows = collect_teacher_dataset(env, moved, 2, seed=3, progress=False, device=device).all_rows
    assert rows["latent"].device.type == "cpu" and len(rows) == len(reference) > 0
    assert torch.equal(rows[keys.TEACHER_ACTION], reference[keys.TEACHER_ACTION])
    torch.testing.assert_close(rows["latent"], reference["latent"])


def test_a_teacher_elsewhere_than_the_device_asked_is_refused(teacher):
    """The meta device stands in for a GPU on a CPU-only machine."""
    with pytest.raises(ValueError, match=r"teacher\.to\('meta'\)"):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, progress=False, device="meta")


def test_train_teacher_on_a_device_loads_anywhere(tmp_path, device):
    cfg = PPOConfig(total_frames=128, num_envs=2, frames_per_batch=64, ppo_epochs=1, minibatch_size=64)
    actor, summary = train_ppo_teacher(cfg, tmp_path, progress=False, device=device)
    assert summary["frames"] == 128
    assert {p.device.type for p in actor.parameters()} == {device.type}
    saved = load_checkpoint(tmp_path / "checkpoint.pt", "ppo_trainer", map_location="cpu").state
    assert all(t.device.type == "cpu" for t in saved["actor"].values())
    loaded = load_ppo_teacher(tmp_path / "teacher.pt")  # onto the CPU, whatever it trained on
    for key, value in actor.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value.cpu()), key


def test_explanations_of_a_student_on_a_device_are_those_on_the_cpu(teacher, device):
    with torch.random.fork_rng():
        torch.manual_seed(0)
        student = SharedPWNet(teacher, 6, 2).eval()
    states = make_env("LunarLander-v3").rollout(5, student)
    on_cpu = explain_decisions(student, states)
    moved = copy.deepcopy(student).to(device)
    on_device = explain_decisions(moved, states.to(device))
    assert on_device["states", "prototype_contribution"].device.type == "cpu"
    torch.testing.assert_close(
        on_device["states", "prototype_contribution"], on_cpu["states", "prototype_contribution"]
    )
    assert torch.equal(on_device["slots", "prototype"], on_cpu["slots", "prototype"])


def test_devices_are_resolved_with_the_fix():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None) == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu0'"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU here: use device 'cpu'"):
            resolve_device("cuda:1")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for machines without CUDA")
def test_the_cli_refuses_a_missing_gpu_in_one_line(tmp_path, capsys):
    assert cli(["--device", "cuda", "collect", "--out", str(tmp_path / "c"), "--episodes", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: device 'cuda' was asked but torch sees no CUDA GPU here: use device 'cpu'."]
    assert not (tmp_path / "c").exists()  # refused before anything was written
