"""Small frames stored per state: shrinking a rendered frame, and the env transform that
shrinks it on every step.

:func:`shrink_frame` averages each area of a frame (``F.interpolate(mode="area")``'s bytes,
no torchvision needed); :class:`ShrinkPixels` replaces an env's rendered ``"pixels"`` by the
stored ``"frame"`` as the env returns it (:class:`GymShrinkPixels` inside a gymnasium env);
:func:`framed` and :func:`framed_factory` put it around an env, or around the envs of a
workers' factory.

Examples:
    >>> pixels = torch.arange(4 * 6 * 3, dtype=torch.uint8).reshape(1, 4, 6, 3)
    >>> shrink_frame(pixels, (2, 3)).shape  # each pixel the rounded mean of a 2×2 block
    torch.Size([1, 2, 3, 3])
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase, Transform, TransformedEnv

from torchrl_protopool import keys

__all__ = ["PIXELS", "GymShrinkPixels", "ShrinkPixels", "area_interpolate", "framed", "framed_factory", "shrink_frame"]

#: where a TorchRL env built with ``from_pixels=True`` puts its rendered frame
PIXELS = "pixels"
#: frames shrunk at once by :func:`shrink_frame`
_CHUNK = 8


def area_interpolate(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, C] uint8 → [B, h, w, C] uint8 by ``F.interpolate(mode="area")``, any sizes."""
    x = F.interpolate(pixels.permute(0, 3, 1, 2).float(), size=size, mode="area")
    return x.round().clamp(0, 255).byte().permute(0, 2, 3, 1)


def shrink_frame(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, C] uint8 → [B, h, w, C] uint8, each pixel the rounded mean of its area
    (``F.interpolate(mode="area")``'s values; no torchvision needed). Where ``size`` divides
    the frame, the rows of each block are summed in int16 and its columns by one matmul, which
    is faster than ``F.interpolate`` and gives the same bytes. Frames are shrunk a few at a
    time: the sums of a large batch do not stay in the CPU's cache (a batch of 128
    LunarLander frames shrinks several times slower at once than in chunks)."""
    if len(pixels) > _CHUNK:
        return torch.cat([_shrink(chunk, size) for chunk in pixels.split(_CHUNK)])
    return _shrink(pixels, size)


def _shrink(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    batch, height, width, channels = pixels.shape
    (h, w), (fh, fw) = size, (height // size[0], width // size[1])
    if (h * fh, w * fw) != (height, width):
        return area_interpolate(pixels, size)
    blocks = pixels.reshape(batch, h, fh, width * channels)
    rows = blocks[:, :, 0].to(torch.int16 if fh <= 128 else torch.int32)  # sums ≤ 255 · fh
    for i in range(1, fh):
        rows += blocks[:, :, i]
    columns = torch.eye(channels).repeat(fw, 1)  # sums the fw pixels of each channel
    sums = rows.reshape(-1, fw * channels).float() @ columns
    return (sums / (fh * fw)).round().to(torch.uint8).reshape(batch, h, w, channels)


class ShrinkPixels(Transform):
    """Replace the rendered ``"pixels"`` ([*batch, H, W, 3] uint8) by the stored ``"frame"``
    ([*batch, h, w, 3]) on every step and reset, all envs of a batch in one
    :func:`shrink_frame` call: the collector then never holds a full-size frame (LunarLander
    renders 400×600×3 bytes per step). The frame of a state is the one it was rendered with,
    bit-identical to shrinking an episode's frames afterwards (each frame is averaged alone).

    Args:
        size: (height, width) of the stored frame.
    """

    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__(in_keys=[PIXELS], out_keys=[keys.FRAME])
        self.size = (int(size[0]), int(size[1]))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pixels = next_tensordict.pop(PIXELS)
        batch = pixels.shape[:-3]
        frame = shrink_frame(pixels.reshape(-1, *pixels.shape[-3:]), self.size)
        return next_tensordict.set(keys.FRAME, frame.reshape(*batch, *frame.shape[1:]))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        pixels = observation_spec[PIXELS]
        del observation_spec[PIXELS]
        shape = (*pixels.shape[:-3], *self.size, pixels.shape[-1])
        observation_spec[keys.FRAME] = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=pixels.device)
        return observation_spec


class GymShrinkPixels(gymnasium.ObservationWrapper):
    """:class:`ShrinkPixels` inside one gymnasium env (of a dict observation that holds
    ``"pixels"``, as ``from_pixels=True`` builds it), for the envs of a vector env: each frame
    is shrunk once, when rendered, and the vector env stacks and copies small frames, not full
    ones (nor those an idle env repeats). The same bytes as :class:`ShrinkPixels` stores.

    Args:
        env: the gymnasium env.
        size: (height, width) of the stored frame.
    """

    def __init__(self, env: gymnasium.Env, size: tuple[int, int]) -> None:
        super().__init__(env)
        self.size = (int(size[0]), int(size[1]))
        spaces = dict(env.observation_space.spaces)
        channels = spaces.pop(PIXELS).shape[-1]
        spaces[keys.FRAME] = gymnasium.spaces.Box(0, 255, (*self.size, channels), np.uint8)
        self.observation_space = gymnasium.spaces.Dict(spaces)

    def observation(self, observation: dict) -> dict:
        observation = dict(observation)
        pixels = torch.from_numpy(observation.pop(PIXELS))[None]
        observation[keys.FRAME] = shrink_frame(pixels, self.size)[0].numpy()
        return observation


def framed(env: EnvBase, frame_size: tuple[int, int] | None) -> EnvBase:
    """``env`` storing small frames (:class:`ShrinkPixels`), or itself without ``frame_size``.
    A new env around it (``auto_unwrap=False``): a caller's env keeps its own transforms."""
    return env if frame_size is None else TransformedEnv(env, ShrinkPixels(frame_size), auto_unwrap=False)


def framed_factory(factory: Callable[[], EnvBase], frame_size: tuple[int, int] | None) -> Callable[[], EnvBase]:
    """A picklable factory of :func:`framed` envs, for the workers: frames cross from the
    worker processes already small."""
    return factory if frame_size is None else functools.partial(_make_framed, factory, frame_size)


def _make_framed(factory: Callable[[], EnvBase], frame_size: tuple[int, int]) -> EnvBase:
    return framed(factory(), frame_size)
