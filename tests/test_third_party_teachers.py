"""Third-party teachers: resolving their weights, and their loaders on the real weights
under $PROTOPOOL_TEACHERS_DIR (tests/conftest.py: ../shared/teachers; skipped when absent)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType

from torchrl_protopool import CheckpointError
from torchrl_protopool.evaluation import mean_se, run_seeded_episodes
from torchrl_protopool.teachers import WEIGHT_FILES, default_weights, load_named_teacher
from torchrl_protopool.teachers.third_party import load_lunarlander_ac, load_lunarlander_td3

AC, TD3 = default_weights("lunarlander-ac"), default_weights("lunarlander-td3")
needs_teachers = pytest.mark.skipif(
    not all(path is not None and path.is_file() for path in (AC, TD3)),
    reason="the LunarLander teachers' weights are not under $PROTOPOOL_TEACHERS_DIR",
)


def test_weights_come_from_the_argument_or_the_teachers_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("PROTOPOOL_TEACHERS_DIR", raising=False)
    assert default_weights("pong-dqn") is None
    unset = r"PROTOPOOL_TEACHERS_DIR is unset.*--weights.*folder holding pong_dqn/pong-cnn-900\.pkl"
    with pytest.raises(FileNotFoundError, match=unset):
        load_named_teacher("pong-dqn")
    monkeypatch.setenv("PROTOPOOL_TEACHERS_DIR", str(tmp_path))
    assert default_weights("lunarlander-ac") == tmp_path / "lunarlander_ac" / "LunarLander_TWO.pth"
    with pytest.raises(FileNotFoundError, match=r"LunarLander_TWO\.pth \(from PROTOPOOL_TEACHERS_DIR\) does not"):
        load_named_teacher("lunarlander-ac")
    with pytest.raises(FileNotFoundError, match=r"missing\.pth does not exist.*--weights"):
        load_named_teacher("lunarlander-ac", tmp_path / "missing.pth")


def test_an_unknown_teacher_lists_the_valid_names():
    with pytest.raises(ValueError, match=r"unknown teacher 'nosuch'.*demo.*lunarlander-ac.*pong-dqn.*teacher\.pt"):
        load_named_teacher("nosuch")


@needs_teachers
def test_named_teacher_found_under_the_teachers_dir(monkeypatch, tmp_path):
    target = tmp_path / WEIGHT_FILES["lunarlander-ac"]
    target.parent.mkdir(parents=True)
    target.symlink_to(AC)
    monkeypatch.setenv("PROTOPOOL_TEACHERS_DIR", str(tmp_path))
    teacher, _ = load_named_teacher("lunarlander-ac")
    state = torch.load(AC, map_location="cpu", weights_only=True)
    obs = TensorDict({"observation": torch.randn(3, 8)}, [3])
    latent = torch.relu(obs["observation"] @ state["affine.weight"].T + state["affine.bias"])
    torch.testing.assert_close(teacher.encoder(obs)["latent"], latent)


@needs_teachers
def test_actor_critic_loader():
    teacher, env_factory = load_lunarlander_ac(AC)
    assert teacher.latent_dim == 128 and teacher.num_actions == 4 and teacher.logits_key == "logits"
    env = env_factory()
    td = teacher.actor(env.reset())
    state = torch.load(AC, map_location="cpu", weights_only=True)
    latent = torch.relu(td["observation"] @ state["affine.weight"].T + state["affine.bias"])
    torch.testing.assert_close(teacher.encoder(td.clone())["latent"], latent)
    torch.testing.assert_close(td["logits"], latent @ state["action_layer.weight"].T + state["action_layer.bias"])


@needs_teachers
def test_td3_loader():
    teacher, env_factory = load_lunarlander_td3(TD3)
    assert teacher.latent_dim == 300 and not teacher.discrete and teacher.num_actions == 2
    env = env_factory()
    assert env.action_spec.is_in(teacher.actor(env.reset())["action"])


@needs_teachers
def test_wrong_weights_are_named(tmp_path):
    with pytest.raises(CheckpointError, match=r"missing \['l1.bias'"):
        load_lunarlander_td3(AC)
    state = torch.load(AC, map_location="cpu", weights_only=True)
    state["affine.weight"] = state["affine.weight"][:64]
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=r"affine.weight: file \(64, 8\) vs model \(128, 8\)"):
        load_lunarlander_ac(tmp_path / "bad.pth")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_lunarlander_ac(tmp_path / "junk.pth")


@needs_teachers
def test_wrapped_teachers_reproduce_the_measured_returns():
    """../shared/teachers/README.md, measured with a plain gymnasium loop: actor-critic greedy
    over seeds 1000-1029 219.1 ± 5.2 and sampling 256.3 ± 9.2 (SE); TD3 deterministic over
    seeds 0-19 260.5 ± 53.7 (std)."""
    teacher, env_factory = load_lunarlander_ac(AC)
    seeds = list(range(1000, 1030))
    mean, se = mean_se(run_seeded_episodes(env_factory, teacher.actor, seeds))
    assert abs(mean - 219.1) <= 5.2, (mean, se)
    torch.manual_seed(0)
    sampled = run_seeded_episodes(env_factory, teacher.actor, seeds, exploration_type=ExplorationType.RANDOM)
    mean, se = mean_se(sampled)
    assert abs(mean - 256.3) <= 9.2, (mean, se)
    teacher, env_factory = load_lunarlander_td3(TD3)
    returns = run_seeded_episodes(env_factory, teacher.actor, list(range(20)))
    mean, se = mean_se(returns)
    assert abs(mean - 260.5) <= 53.7 / len(returns) ** 0.5, (mean, se)


@needs_teachers
def test_cli_collects_from_a_third_party_teacher(tmp_path):
    import json

    from torchrl_protopool.cli import main

    assert (
        main(
            [
                "collect",
                "--teacher",
                "lunarlander-td3",
                "--weights",
                str(TD3),
                "--episodes",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["latent_dim"] == 300 and not meta["discrete"] and meta["episodes"] == 1
