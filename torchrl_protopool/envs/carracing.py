"""Car Racing as the paper's teacher and its students see it: action repeat that draws only the
observed frame, gray frames, 4 stacked, and the evaluation protocols' reward clip and
no-progress end."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import CatFrames, GymWrapper, Transform, TransformedEnv

from torchrl_protopool.envs.counters import with_counters

__all__ = ["GRAY", "CarRacingGray", "NoProgressTermination", "RenderLastFrameRepeat", "make_carracing"]

GRAY = (0.299, 0.587, 0.114)


class CarRacingGray(Transform):
    """RGB ``pixels`` [.., 96, 96, 3] uint8 → ``frame`` [.., 1, 96, 96] = RGB · (0.299,
    0.587, 0.114) / 255 (the reference agent's preprocessing)."""

    def __init__(self, in_key: str = "pixels", out_key: str = "frame") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.register_buffer("weights", torch.tensor(GRAY) / 255.0)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        return (pixels.float() @ self.weights).unsqueeze(-3)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        pixels = observation_spec[self.in_keys[0]]
        shape = (*pixels.shape[:-3], 1, *pixels.shape[-3:-1])
        observation_spec[self.out_keys[0]] = Bounded(0.0, 1.0, shape=shape, dtype=torch.float32, device=pixels.device)
        return observation_spec


class NoProgressTermination(Transform):
    """End the episode after ``patience`` agent steps in a row without a positive reward.

    ``terminate=False`` (the paper's evaluation wrapper) marks it ``truncated``;
    ``terminate=True`` (a training env) marks it ``terminated``, so that the value of stalling
    off the track is the loss of every tile after it, not a bootstrap."""

    def __init__(self, patience: int = 30, terminate: bool = False) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.patience, self.terminate = patience, terminate
        self._idle: torch.Tensor | None = None

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if self._idle is None or reset is None or self._idle.shape != shape:
            self._idle = torch.zeros(shape, dtype=torch.long)
        else:
            self._idle = torch.where(reset.reshape(shape), 0, self._idle)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward").reshape(next_tensordict.batch_size)
        self._idle = torch.where(reward > 0, 0, self._idle + 1)
        stop = (self._idle >= self.patience).unsqueeze(-1)
        for key in ("terminated" if self.terminate else "truncated", "done"):
            next_tensordict.set(key, next_tensordict.get(key) | stop)
        return next_tensordict


class RenderLastFrameRepeat(gym.Wrapper):
    """Repeat each action ``frame_skip`` times (rewards summed, stopping where the episode
    ends) and draw only the frame the agent sees; ``reward_clip`` (low, high; ``None``: no
    bound) clips each frame's reward before the sum.

    CarRacing renders its 96×96 state on every frame, which is nearly all of a frame's cost,
    while the frames inside an action repeat are never observed. Physics,
    rewards and the returned frame are gymnasium's own: the test compares them, bit for bit,
    with the plain env stepped ``frame_skip`` times.
    """

    def __init__(self, env: gym.Env, frame_skip: int, reward_clip: tuple[float, float] | None = None) -> None:
        if frame_skip < 1:
            raise ValueError(f"frame_skip must be ≥ 1, got {frame_skip}.")
        super().__init__(env)
        self.frame_skip, self.reward_clip = frame_skip, reward_clip

    def step(self, action):
        car = self.env.unwrapped
        total = 0.0
        for i in range(self.frame_skip):
            if i < self.frame_skip - 1:  # an unseen frame: keep the last drawn state
                car._render = lambda mode: car.state
            try:
                obs, reward, terminated, truncated, info = self.env.step(action)
            finally:
                car.__dict__.pop("_render", None)  # back to the class's renderer
            total += float(np.clip(reward, *self.reward_clip)) if self.reward_clip else reward
            if terminated or truncated:
                if i < self.frame_skip - 1:  # the episode ended on an unseen frame: draw it
                    obs = car.state = car._render("state_pixels")
                break
        return obs, total, terminated, truncated, info


#: per protocol: each frame's reward clip, and (patience, terminate) of the no-progress end
_PROTOCOLS = {
    "standard": (None, None),
    "paper": ((-1.0, 1.0), (30, False)),
    "train": ((-1.0, None), (12, True)),
}


def make_carracing(protocol: str = "standard", frame_skip: int = 8, **kwargs) -> TransformedEnv:
    """``CarRacing-v3`` (continuous) as the teacher and its students see it: action repeat
    ``frame_skip`` (gymnasium's frames; only the last of each repeat is drawn, see
    :class:`RenderLastFrameRepeat`), gray frames, 4 stacked as ``observation`` [4, 96, 96]
    (oldest first, the first repeated on reset).

    Args:
        protocol: ``"standard"`` (gymnasium's reward, full episode), ``"paper"`` (each
            frame's reward clipped to [−1, 1] and summed over the action repeat, episode
            ended after 30 agent steps without a positive reward, as the paper's evaluation
            wrapper: a full lap is then about 280 tiles × 1 − 0.1 per other frame, the
            scale of the paper's 218.41) or ``"train"`` (the teacher's training env, as the
            public PPO driver of xtma/pytorch_car_caring: gymnasium's reward but the −100 of
            leaving the playfield, which ends the episode anyway, floored at −1; episode
            terminated after 12 agent steps, about 100 frames, without a new tile).
        frame_skip: env frames per agent step (rewards summed).
        **kwargs: forwarded to :class:`~torchrl.envs.GymWrapper`.
    """
    if protocol not in _PROTOCOLS:
        raise ValueError(f"protocol must be one of {sorted(_PROTOCOLS)}, got {protocol!r}.")
    clip, cut = _PROTOCOLS[protocol]
    # the unseen frames hand back the same array: gymnasium's checker would warn about sharing
    car = gym.make("CarRacing-v3", continuous=True, disable_env_checker=True)
    env = GymWrapper(RenderLastFrameRepeat(car, frame_skip, reward_clip=clip), **kwargs)
    env = TransformedEnv(env, CarRacingGray())
    env.append_transform(CatFrames(N=4, dim=-3, in_keys=["frame"], out_keys=["observation"]))
    if cut is not None:
        env.append_transform(NoProgressTermination(*cut))
    return with_counters(env)
