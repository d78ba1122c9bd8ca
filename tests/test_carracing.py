"""Car Racing: the env pipeline, the action mapping, the paper's protocol, a tiny PPO run."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.box2d.car_racing import CarRacing
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss

from torchrl_protopool import SharedPWNet, make_env
from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.teachers import carracing_config, load_named_teacher, train_ppo_teacher
from torchrl_protopool.teachers.carracing import (
    BetaToCarRacing,
    CarRacingGray,
    RenderLastFrameRepeat,
    build_carracing_actor_critic,
    carracing_loss_networks,
    make_carracing,
)


def test_pipeline_shapes_gray_and_stack():
    pixels = torch.randint(0, 256, (96, 96, 3), dtype=torch.uint8)
    gray = CarRacingGray()._apply_transform(pixels)
    expected = (pixels.float() * torch.tensor([0.299, 0.587, 0.114])).sum(-1) / 255
    assert gray.shape == (1, 96, 96)
    torch.testing.assert_close(gray[0], expected)
    env = make_env("CarRacing-v3")
    td = env.reset(seed=0)
    obs = td["observation"]
    assert obs.shape == (4, 96, 96) and obs.dtype == torch.float32 and 0 <= obs.min() and obs.max() <= 1
    assert all(torch.equal(obs[0], obs[k]) for k in range(4))  # reset: the first frame repeated
    nxt = env.step(td.set("action", torch.tensor([0.0, 1.0, 0.0])))["next"]
    torch.testing.assert_close(nxt["observation"][-1], CarRacingGray()._apply_transform(nxt["pixels"])[0])
    assert torch.equal(nxt["observation"][:3], obs[1:])  # oldest first
    env.close()


def test_action_repeat_draws_only_the_seen_frame_and_matches_the_plain_env(monkeypatch):
    # 20 frames in an episode: two full repeats of 8, then the time limit inside the third
    fast = RenderLastFrameRepeat(gym.make("CarRacing-v3", continuous=True, max_episode_steps=20), 8)
    plain = gym.make("CarRacing-v3", continuous=True, max_episode_steps=20)
    obs, _ = fast.reset(seed=3)
    expected, _ = plain.reset(seed=3)
    assert np.array_equal(obs, expected)
    drawn = []
    original = CarRacing._render

    def counted(self, mode, *args, **kwargs):
        drawn.append(self)
        return original(self, mode, *args, **kwargs)

    monkeypatch.setattr(CarRacing, "_render", counted)
    for action in ([0.3, 1.0, 0.0], [-0.5, 0.2, 0.0], [0.0, 0.0, 0.8]):
        obs, reward, terminated, truncated, _ = fast.step(np.array(action))
        total, done = 0.0, False
        for _ in range(8):
            if done:
                break
            expected, r, term, trunc, _ = plain.step(np.array(action))
            total += r
            done = term or trunc
        assert np.array_equal(obs, expected) and reward == total and (terminated, truncated) == (term, trunc)
    assert (
        truncated and sum(env is fast.unwrapped for env in drawn) == 3
    )  # one drawn frame per agent step, the last one where the episode ended
    with pytest.raises(ValueError, match="frame_skip"):
        RenderLastFrameRepeat(plain, 0)
    # the paper's protocol clips each frame's reward, then sums the repeat (the first tiles
    # give more than 1 per frame, so clipping after the sum would differ)
    clipped = RenderLastFrameRepeat(gym.make("CarRacing-v3", continuous=True), 8, reward_clip=(-1.0, 1.0))
    plain = gym.make("CarRacing-v3", continuous=True)
    clipped.reset(seed=4)
    plain.reset(seed=4)
    tiles = 0
    for _ in range(6):
        _, reward, *_ = clipped.step(np.array([0.0, 1.0, 0.0]))
        frames = [plain.step(np.array([0.0, 1.0, 0.0]))[1] for _ in range(8)]
        assert reward == pytest.approx(sum(float(np.clip(r, -1.0, 1.0)) for r in frames))
        tiles += sum(r > 1.0 for r in frames)
    assert tiles > 0  # some frames were clipped


def test_action_mapping():
    a = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.75, 0.25]])
    expected = torch.tensor([[-1.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.0, 0.5]])
    torch.testing.assert_close(BetaToCarRacing()(a), expected)


def test_paper_protocol_clips_rewards_and_stops_without_progress():
    env = make_carracing(protocol="paper")
    rollout = env.rollout(200, lambda td: td.set("action", torch.tensor([0.0, 0.0, 1.0])), break_when_any_done=True)
    rewards = rollout["next", "reward"]
    assert rewards.max() <= 8.0 and rewards.min() >= -8.0  # each of the 8 frames clipped to [-1, 1]
    assert rollout["next", "done"][-1].item() and len(rollout) < 80  # braking in place: no tile, no reward
    with pytest.raises(ValueError, match="standard"):
        make_carracing(protocol="clipped")


def test_train_protocol_keeps_tile_rewards_floors_leaving_and_terminates_without_progress():
    def full_gas(protocol: str) -> torch.Tensor:
        env = make_carracing(protocol=protocol)
        env.set_seed(0)  # the same track and the same drive under both protocols
        policy = lambda td: td.set("action", torch.tensor([0.0, 1.0, 0.0]))  # noqa: E731
        return env.rollout(20, policy, break_when_any_done=True)["next", "reward"]

    train, paper = full_gas("train"), full_gas("paper")
    assert train.shape == paper.shape and (train >= paper).all()
    assert train.max() > paper.max() + 1.0  # a new tile pays ~3.4, not the clipped 1
    env = make_carracing(protocol="train")
    brake = env.rollout(200, lambda td: td.set("action", torch.tensor([0.0, 0.0, 1.0])), break_when_any_done=True)
    # the start tile pays on the first step, then 12 steps without a tile end the episode
    idle = brake["next", "reward"].squeeze(-1)[1:]
    assert len(idle) == 12 and (idle <= 0).all()
    assert brake["next", "terminated"][-1].item() and not brake["next", "truncated"][-1].item()
    car = RenderLastFrameRepeat(gym.make("CarRacing-v3", continuous=True), 8, reward_clip=(-1.0, None))
    car.reset(seed=0)
    car.unwrapped.car.hull.position = (1e4, 1e4)  # off the playfield: gymnasium gives -100 and ends
    _, reward, terminated, _, _ = car.step(np.zeros(3, dtype=np.float32))
    assert terminated and reward == pytest.approx(-1.0)


def test_ppo_loss_runs_the_conv_trunk_once_and_the_critic_loss_trains_it():
    env = make_carracing()
    actor, critic = build_carracing_actor_critic(env)
    trunk = actor.module[0].module[0].module[0].module  # ProbabilisticActor → sequence → trunk
    calls = []
    trunk.register_forward_hook(lambda *_: calls.append(1))
    batch = env.fake_tensordict().expand(8).clone()
    batch["observation"] = torch.rand(8, 4, 96, 96)
    with torch.no_grad():
        actor(batch)
    batch["advantage"], batch["value_target"] = torch.randn(8, 1), torch.randn(8, 1)
    loss = ClipPPOLoss(*carracing_loss_networks(actor, critic), entropy_coeff=0.0)
    loss.set_keys(action="beta_action", sample_log_prob="beta_action_log_prob")
    calls.clear()
    out = loss(batch)
    assert len(calls) == 1
    out["loss_critic"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in trunk.parameters())


def test_tiny_ppo_run_checkpoints_resumes_and_wraps(tmp_path):
    # parallel: the real layout, two collector workers of one env each
    tiny = dict(num_envs=2, frames_per_batch=64, ppo_epochs=1, minibatch_size=32, checkpoint_every=1, parallel=True)
    actor, summary = train_ppo_teacher(carracing_config(total_frames=128, **tiny), tmp_path, progress=False)
    assert summary["frames"] == 128 and math.isfinite(summary["wall_s"])
    assert load_checkpoint(tmp_path / "checkpoint.pt", "ppo_trainer").state["batch"] == 2
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    train_ppo_teacher(carracing_config(total_frames=192, **tiny), tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt", "ppo_trainer").state["batch"] == 3
    with pytest.raises(ValueError, match="frame_skip=8, not frame_skip=4"):
        train_ppo_teacher(carracing_config(total_frames=256, frame_skip=4, **tiny), tmp_path, progress=False)
    with pytest.raises(ValueError, match="even number"):
        train_ppo_teacher(carracing_config(**{**tiny, "num_envs": 3}), tmp_path / "odd", progress=False)
    with pytest.raises(ValueError, match="train_protocol='train', not train_protocol='standard'"):
        train_ppo_teacher(
            carracing_config(total_frames=256, train_protocol="standard", **tiny), tmp_path, progress=False
        )
    teacher, env_factory = load_named_teacher(tmp_path / "teacher.pt")
    named, _ = load_named_teacher("carracing-ppo", tmp_path / "teacher.pt")
    assert all(torch.equal(v, named.actor.state_dict()[k]) for k, v in teacher.actor.state_dict().items())
    with pytest.raises(FileNotFoundError, match=r"missing\.pt does not exist.*--weights"):
        load_named_teacher("carracing-ppo", tmp_path / "missing.pt")
    assert any(not torch.equal(before[k], v) for k, v in teacher.actor.state_dict().items())
    assert all(torch.isfinite(v).all() for v in teacher.actor.state_dict().values())
    assert teacher.latent_dim == 256 and not teacher.discrete and teacher.num_actions == 3
    env = env_factory()
    td = teacher.label(env.reset(seed=1))
    assert env.action_spec.is_in(td["teacher", "action"]) and td["latent"].shape == (256,)
    # the paper's student outputs: steer tanh, accelerate and brake ReLU
    assert SharedPWNet(teacher, 6, 2).head.activations == ["tanh", "relu", "relu"]


def test_shipped_teacher_loads_acts_within_spec_and_drives():
    teacher, env_factory = load_named_teacher("carracing-ppo")
    assert teacher.latent_dim == 256 and not teacher.discrete and teacher.num_actions == 3
    env = env_factory(protocol="standard")
    env.set_seed(3)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(60, teacher.actor, break_when_any_done=True)
    assert env.action_spec.is_in(rollout["action"])
    assert torch.isfinite(rollout["concentration0"]).all() and torch.isfinite(rollout["concentration1"]).all()
    # an untrained policy loses ~0.8 per agent step (0.1 per frame); the teacher collects tiles
    assert rollout["next", "reward"].sum() > 50
