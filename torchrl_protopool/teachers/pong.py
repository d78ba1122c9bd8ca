"""The paper's Atari Pong teacher: a dueling DQN (bhctsntrk/OpenAIPong-DQN) in TorchRL.

The network is re-declared here with the layer names of its state dict; the weights are
read from the path the user gives. The env reproduces the original preprocessing with
TorchRL transforms: :class:`PongFrame` (gray, crop, resize, reshape, scale) and
:class:`NewestFirstFrameStack` (four frames, newest first, the first repeated on reset).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, GymEnv, Transform, TransformedEnv
from torchrl.modules import QValueActor

from torchrl_protopool import keys
from torchrl_protopool.envs import with_counters
from torchrl_protopool.modules.teacher import OutOfBounds, Teacher, wrap_teacher
from torchrl_protopool.teachers.third_party import load_state_dict_checked

__all__ = [
    "DuelCNN",
    "NewestFirstFrameStack",
    "PongFrame",
    "load_pong_dqn",
    "make_pong",
    "pong_frame_reference",
]

FRAME_H, FRAME_W = 64, 80  # after the original's reshape (not transpose) of an 80×64 image


def pong_frame_reference(rgb: np.ndarray) -> np.ndarray:
    """The original preprocessing of one [210, 160, 3] uint8 RGB frame, with OpenCV:
    ``cvtColor(BGR2GRAY)`` on the RGB frame (its channel weights swapped, as the original),
    rows 20:210, ``resize`` to 64 wide × 80 high (bilinear), ``reshape(64, 80)``, / 255."""
    import cv2  # the atari extra

    gray = cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY)[20:210]
    small = cv2.resize(gray, (64, 80), interpolation=cv2.INTER_LINEAR)
    return small.reshape(FRAME_H, FRAME_W).astype(np.float32) / 255.0


class PongFrame(Transform):
    """RGB ``pixels`` [.., 210, 160, 3] uint8 → one preprocessed frame [.., 64, 80] float
    in [0, 1], exactly :func:`pong_frame_reference` (OpenCV's fixed-point arithmetic is
    not re-implemented: the transform calls it)."""

    def __init__(self, in_key: str = "pixels", out_key: str = "frame") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        flat = pixels.reshape(-1, *pixels.shape[-3:]).cpu().numpy()
        frames = np.stack([pong_frame_reference(np.ascontiguousarray(f)) for f in flat])
        return torch.from_numpy(frames).reshape(*pixels.shape[:-3], FRAME_H, FRAME_W)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, FRAME_H, FRAME_W), dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec


class NewestFirstFrameStack(Transform):
    """Stack the last ``n`` frames, newest first, into ``out_key`` [.., n, 64, 80]; on
    reset the first frame fills the whole stack (the original's order and padding;
    TorchRL's ``CatFrames`` puts the newest last)."""

    def __init__(self, n: int = 4, in_key: str = "frame", out_key: str = "observation") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.n = n

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        frame = tensordict_reset.get(self.in_keys[0])
        stack = frame.unsqueeze(-3).expand(*frame.shape[:-2], self.n, *frame.shape[-2:]).clone()
        if "_reset" in tensordict.keys() and tensordict.get("_reset").numel() > 1:
            # partial reset of a batch: keep the running stacks of the envs not reset
            mask = tensordict.get("_reset").reshape(*frame.shape[:-2], 1, 1, 1)
            stack = torch.where(mask, stack, tensordict.get(self.out_keys[0]))
        tensordict_reset.set(self.out_keys[0], stack)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        frame = next_tensordict.get(self.in_keys[0]).unsqueeze(-3)
        previous = tensordict.get(self.out_keys[0])
        next_tensordict.set(self.out_keys[0], torch.cat([frame, previous[..., : self.n - 1, :, :]], -3))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        frame = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*frame.shape[:-2], self.n, *frame.shape[-2:]), dtype=frame.dtype, device=frame.device
        )
        return observation_spec


def make_pong(**kwargs) -> TransformedEnv:
    """ALE Pong as the teacher played it: frameskip 4 (ALE's own), no sticky actions, 6
    actions; ``observation`` is the [4, 64, 80] newest-first stack, ``pixels`` the RGB frame.

    Args:
        **kwargs: forwarded to :class:`~torchrl.envs.GymEnv`.
    """
    import ale_py  # noqa: F401  (registers the ALE envs; the atari extra)

    env = GymEnv("ALE/Pong-v5", frame_skip=4, repeat_action_probability=0.0, **kwargs)
    env = TransformedEnv(env, PongFrame())
    env.append_transform(NewestFirstFrameStack(4))
    return with_counters(env)


class DuelCNN(nn.Module):
    """The dueling DQN: three Conv → BatchNorm → ReLU blocks, flattened (1536-d, the
    latent), then advantage and value streams; ``q = V + (A − A.mean())`` with the mean over
    the whole tensor, as the original (a per-batch constant: it changes no argmax).

    Args:
        num_actions: 6 for Pong.
        per_frame_bn: normalise with each frame's own statistics, as the original did by
            never calling ``.eval()`` (BatchNorm in train mode with batch size 1). Here it
            is done per sample (BatchNorm's affine on instance statistics), so a batch of
            frames gives each the answer it would get alone. ``False`` uses the running
            statistics (eval mode).
    """

    def __init__(self, num_actions: int = 6, per_frame_bn: bool = False) -> None:
        super().__init__()
        self.per_frame_bn = per_frame_bn
        self.conv1, self.bn1 = nn.Conv2d(4, 32, 8, 4), nn.BatchNorm2d(32)
        self.conv2, self.bn2 = nn.Conv2d(32, 64, 4, 2), nn.BatchNorm2d(64)
        self.conv3, self.bn3 = nn.Conv2d(64, 64, 3, 1), nn.BatchNorm2d(64)
        self.Alinear1, self.Alinear2 = nn.Linear(1536, 128), nn.Linear(128, num_actions)
        self.Vlinear1, self.Vlinear2 = nn.Linear(1536, 128), nn.Linear(128, 1)

    def _norm(self, x: torch.Tensor, bn: nn.BatchNorm2d) -> torch.Tensor:
        if self.per_frame_bn:
            return F.instance_norm(x, weight=bn.weight, bias=bn.bias, eps=bn.eps)
        return bn(x)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """[.., 4, 64, 80] → [.., 1536]."""
        batch = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:])
        for conv, bn in ((self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)):
            x = torch.relu(self._norm(conv(x), bn))
        return x.flatten(1).reshape(*batch, -1)

    def q_values(self, latent: torch.Tensor) -> torch.Tensor:
        advantage = self.Alinear2(F.leaky_relu(self.Alinear1(latent)))
        value = self.Vlinear2(F.leaky_relu(self.Vlinear1(latent)))
        return value + (advantage - advantage.mean())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q_values(self.features(obs))


class _Features(nn.Module):
    def __init__(self, net: DuelCNN) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.features(obs)


def load_pong_dqn(
    path: str | Path, per_frame_bn: bool = True, out_of_bounds: OutOfBounds = "clip"
) -> tuple[Teacher, Callable[..., EnvBase]]:
    """The Pong DuelCNN as a TorchRL ``QValueActor`` (greedy over 6 actions, one-hot), its
    encoder the flattened conv3 features (1536-d), and :func:`make_pong`.

    Args:
        path: ``pong-cnn-900.pkl`` (saved from CUDA; loaded on the CPU).
        per_frame_bn: see :class:`DuelCNN`. The default is the original's per-frame
            statistics, which score closer to the paper's teacher under its protocol; the
            running statistics reproduce the original README's greedy score (both measured
            on the benchmarks page).
        out_of_bounds: as :func:`~torchrl_protopool.wrap_teacher`'s (a discrete teacher ignores it).
    """
    net = DuelCNN(per_frame_bn=per_frame_bn)
    load_state_dict_checked(net, path, "pong-dqn")
    env = make_pong()
    actor = QValueActor(net, in_keys=["observation"], spec=env.action_spec)
    encoder = TensorDictModule(_Features(net), ["observation"], [keys.LATENT])
    return wrap_teacher(actor, encoder, env=env, latent_dim=1536, out_of_bounds=out_of_bounds), make_pong
