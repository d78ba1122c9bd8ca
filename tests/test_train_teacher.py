"""train_ppo_teacher: real TorchRL PPO on LunarLander, a tiny budget, and resume."""

from __future__ import annotations

import torch

from torchrl_protopool import make_env, wrap_teacher
from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.teachers import PPOConfig, load_ppo_teacher, train_ppo_teacher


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
