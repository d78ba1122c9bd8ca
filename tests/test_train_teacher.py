"""train_ppo_teacher: real TorchRL PPO on LunarLander, a tiny budget, and resume."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import make_env, wrap_teacher
from torchrl_protopool.checkpoint import VERSION, load_checkpoint
from torchrl_protopool.teachers import (
    BUNDLED_TEACHERS,
    PPOConfig,
    bundled_teacher_path,
    load_named_teacher,
    load_ppo_teacher,
    train_ppo_teacher,
)
from torchrl_protopool.teachers.ppo import _linear_lr_decay, halfcheetah_config


def test_ppo_trains_checkpoints_and_resumes(tmp_path):
    cfg = PPOConfig(total_frames=512, num_envs=2, frames_per_batch=256, ppo_epochs=1, checkpoint_every=1)
    actor, summary = train_ppo_teacher(cfg, tmp_path, progress=False)
    assert summary["frames"] == 512
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt", "ppo_trainer").state
    assert ckpt["batch"] == 2 and isinstance(ckpt["recent_returns"], list)
    # the moments are stored in bfloat16 (a CarRacing checkpoint small enough to commit) and come back as float32
    moments = ckpt["optim"]["state"][0]
    assert moments["exp_avg"].dtype == moments["exp_avg_sq"].dtype == torch.bfloat16
    adam = torch.optim.Adam([torch.nn.Parameter(torch.zeros(moments["exp_avg"].shape))])
    adam.load_state_dict({"state": {0: moments}, "param_groups": [{**ckpt["optim"]["param_groups"][0], "params": [0]}]})
    assert adam.state_dict()["state"][0]["exp_avg_sq"].dtype == torch.float32
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    longer = PPOConfig(**{**cfg.__dict__, "total_frames": 768})
    resumed, _ = train_ppo_teacher(longer, tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt", "ppo_trainer").state["batch"] == 3  # one more batch, not three
    loaded = load_ppo_teacher(tmp_path / "teacher.pt")
    after = loaded.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert all(torch.equal(resumed.state_dict()[k], after[k]) for k in after)
    teacher = wrap_teacher(loaded, env=make_env("LunarLander-v3"))
    assert teacher.latent_dim == cfg.hidden
    assert any((tmp_path / "logs").rglob("*.csv"))


def test_learning_rate_decays_linearly_and_resumes_from_the_batch_index():
    lr, n_batches = 3e-4, 123
    for start in (0, 1, 60):
        param = torch.nn.Parameter(torch.zeros(1))
        optim = torch.optim.Adam([param], lr=lr)
        optim.param_groups[0]["lr"] = 1.0  # what a restored optimizer state may hold
        scheduler = _linear_lr_decay(optim, lr, n_batches, start)
        rates = []
        for _ in range(start, n_batches):
            rates.append(optim.param_groups[0]["lr"])
            param.grad = torch.ones(1)
            optim.step()
            scheduler.step()
        assert rates == [lr * (1.0 - i / n_batches) for i in range(start, n_batches)]  # bit for bit


def test_training_is_seeded_and_leaves_the_callers_random_stream_alone(tmp_path):
    cfg = PPOConfig(total_frames=64, num_envs=1, frames_per_batch=32, ppo_epochs=1, minibatch_size=32)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    first, _ = train_ppo_teacher(cfg, tmp_path / "a", progress=False)
    assert torch.equal(torch.rand(3), expected)
    again, _ = train_ppo_teacher(cfg, tmp_path / "b", progress=False)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in first.state_dict().items())


def test_shipped_teachers_are_in_the_versioned_format():
    for name in BUNDLED_TEACHERS:
        ckpt = load_checkpoint(bundled_teacher_path(name), "teacher", required=("actor",))
        env_name = PPOConfig(**ckpt.config).env_name
        assert ckpt.version == VERSION and env_name in ("LunarLander-v3", "CarRacing-v3", "HalfCheetah-v5")


def test_the_halfcheetah_teacher_runs_forward():
    """The shipped 6-d continuous teacher: split automatically, and it runs forward (a random
    policy drifts around 0 in 100 steps; the teacher covers tens of metres' worth of reward)."""
    pytest.importorskip("mujoco")
    teacher, env_factory = load_named_teacher("halfcheetah-ppo")
    assert (teacher.num_actions, teacher.latent_dim, teacher.discrete) == (6, 64, False)
    assert (
        PPOConfig(**load_checkpoint(bundled_teacher_path("halfcheetah-ppo"), "teacher").config) == halfcheetah_config()
    )
    env = env_factory()
    env.set_seed(0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(100, teacher.actor)
    assert rollout["observation"].dtype == torch.float32  # MuJoCo's float64, cast for torch policies
    assert float(rollout["next", "episode_reward"][-1]) > 50
