"""Stable-Baselines3 agents as teachers: tiny agents trained here (seconds), saved, loaded back
with from_sb3, acting exactly as SB3's own deterministic predict."""

from __future__ import annotations

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

from torchrl_protopool import SharedPWNet, TeacherSplitError, keys, make_env  # noqa: E402
from torchrl_protopool.teachers.sb3 import from_sb3  # noqa: E402

NET = {"net_arch": [16, 16]}  # copied per model: SB3 writes into the dict it is given


@pytest.fixture(autouse=True)
def _sb3_logs_in_tmp(tmp_path, monkeypatch):
    """SB3's ``learn`` makes a log folder (under /tmp unless SB3_LOGDIR says where), even silent."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3_logs"))


def _trained(algo: str, env_id: str, tmp_path):
    cls = getattr(sb3, algo)
    kwargs = {"DQN": {"learning_starts": 20}, "SAC": {"learning_starts": 20}, "TD3": {"learning_starts": 20}}
    kwargs |= {"PPO": {"n_steps": 64, "batch_size": 32}, "A2C": {"n_steps": 8}}
    model = cls("MlpPolicy", env_id, seed=0, verbose=0, policy_kwargs=dict(NET), **kwargs[algo])
    model.learn(64)
    model.save(tmp_path / f"{algo}.zip")
    return model, tmp_path / f"{algo}.zip"


def _states(env, n: int = 32) -> torch.Tensor:
    with torch.no_grad():
        return env.rollout(n, break_when_any_done=False)["observation"]


@pytest.mark.parametrize(
    ("algo", "env_id"),
    [
        ("DQN", "CartPole-v1"),
        ("PPO", "CartPole-v1"),
        ("A2C", "Pendulum-v1"),
        ("SAC", "Pendulum-v1"),
        ("TD3", "Pendulum-v1"),
    ],
)
def test_an_sb3_zip_acts_as_its_deterministic_predict(algo, env_id, tmp_path):
    torch.manual_seed(0)
    model, path = _trained(algo, env_id, tmp_path)
    env = make_env(env_id)
    teacher = from_sb3(path, env)
    obs = _states(env)
    expected, _ = model.predict(obs.numpy(), deterministic=True)
    labelled = teacher.label(env.reset().expand(len(obs)).clone().set("observation", obs))
    action = labelled[keys.TEACHER_ACTION]
    if teacher.discrete:
        assert (action.argmax(-1).numpy() == expected).all()
    else:
        np.testing.assert_allclose(action.numpy(), expected, atol=1e-5)
    assert teacher.latent_dim == 16
    student = SharedPWNet(teacher)  # a student builds on it, and acts in the env
    assert env.rollout(5, student)["action"].shape[0] == 5


def test_an_sb3_model_in_memory_and_vec_normalize(tmp_path):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=32, seed=0, verbose=0, policy_kwargs=dict(NET))
    model.learn(128)
    venv.save(tmp_path / "vecnormalize.pkl")
    env = make_env("Pendulum-v1")
    teacher = from_sb3(model, env, vec_normalize=tmp_path / "vecnormalize.pkl")
    obs = _states(env)
    expected, _ = model.predict(venv.normalize_obs(obs.numpy()), deterministic=True)
    labelled = teacher.label(env.reset().expand(len(obs)).clone().set("observation", obs))
    np.testing.assert_allclose(labelled[keys.TEACHER_ACTION].numpy(), expected, atol=1e-5)


def test_what_from_sb3_cannot_load_is_said(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"model\.save"):
        from_sb3(tmp_path / "missing.zip", make_env("CartPole-v1"))
    with pytest.raises(TeacherSplitError, match="not an SB3 policy"):
        from_sb3(type("Model", (), {"policy": torch.nn.Linear(2, 2)})(), make_env("CartPole-v1"))


def test_the_cli_collects_and_distils_an_sb3_zip(tmp_path):
    from torchrl_protopool import TeacherDataset
    from torchrl_protopool.cli import main

    _, path = _trained("DQN", "CartPole-v1", tmp_path)
    spec = f"sb3:CartPole-v1:{path}"
    assert main(["collect", "--teacher", spec, "--episodes", "2", "--out", str(tmp_path / "c")]) == 0
    assert len(TeacherDataset.load(tmp_path / "c" / "data")) > 0
    distill = ["--epochs", "2", "--freeze-last", "1", "--eval-episodes", "1", "--max-eval-episodes", "1"]
    distill += ["--out", str(tmp_path / "d")]
    assert main(["distill", "--data", str(tmp_path / "c"), *distill]) == 0
    assert main(["collect", "--teacher", "sb3:nothing", "--out", str(tmp_path / "bad")]) == 1


def test_an_unbounded_ppo_mean_is_clipped_or_refused_on_the_command_line(tmp_path, capsys):
    """SB3's PPO mean is unbounded (the env clips it): collect distils it clipped with a
    warning by default, and ``--out-of-bounds error`` refuses it in one line."""
    from torchrl_protopool import TeacherDataset
    from torchrl_protopool.cli import main

    model, _ = _trained("PPO", "Pendulum-v1", tmp_path)
    with torch.no_grad():
        model.policy.action_net.bias.fill_(5.0)  # Pendulum's box is [-2, 2]: every mean leaves it
    path = tmp_path / "ppo_out.zip"
    model.save(path)
    spec = f"sb3:Pendulum-v1:{path}"
    with pytest.warns(UserWarning, match="leave the env's action box"):
        assert main(["collect", "--teacher", spec, "--episodes", "1", "--out", str(tmp_path / "c")]) == 0
    data = TeacherDataset.load(tmp_path / "c" / "data")
    assert data.meta["clipped_labels"] > 0.9 and float(data.labels().max()) <= 2.0
    refused = ["collect", "--teacher", spec, "--out-of-bounds", "error", "--out", str(tmp_path / "e")]
    assert main(refused) == 1
    assert "out_of_bounds='clip'" in capsys.readouterr().err
    assert not (tmp_path / "e" / "data").exists()
