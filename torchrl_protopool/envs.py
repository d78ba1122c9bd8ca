"""Environment factories shared by teachers, datasets, students and evaluation.

Every factory returns a TorchRL env with a :class:`~torchrl.envs.transforms.RewardSum`
(``episode_reward``) and a :class:`~torchrl.envs.transforms.StepCounter` so that
collection and evaluation read episode returns and step indices the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torchrl.envs import EnvBase, GymEnv, RewardSum, StepCounter, TransformedEnv

__all__ = ["ENV_FACTORIES", "keep_num_threads", "make_env", "make_lunarlander", "with_counters"]


@contextmanager
def keep_num_threads() -> Iterator[None]:
    """Restore torch's thread count on exit. Closing a batched env (``SerialEnv``,
    ``ParallelEnv``, e.g. by ``collector.shutdown()``) resets it to the count torchrl was
    imported with: a worker that chose 1 thread would run on 2 from there on, and stall
    beside other processes on a busy machine (measured: 3 ms vs 216 ms per Pong forward)."""
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def with_counters(env: EnvBase) -> TransformedEnv:
    """Append the ``StepCounter`` and ``RewardSum`` every env of the project carries."""
    env = TransformedEnv(env, StepCounter())
    env.append_transform(RewardSum())
    return env


def make_lunarlander(continuous: bool = False, from_pixels: bool = False, **kwargs) -> TransformedEnv:
    """``LunarLander-v3`` (gymnasium 1.4, Box2D), discrete by default.

    Args:
        continuous: the continuous-action variant (2 actions in [-1, 1]).
        from_pixels: also return rendered frames under ``"pixels"``.
        **kwargs: forwarded to :class:`~torchrl.envs.GymEnv`.
    """
    env = GymEnv(
        "LunarLander-v3",
        continuous=continuous,
        from_pixels=from_pixels,
        pixels_only=False,
        **kwargs,
    )
    return with_counters(env)


def _carracing(**kwargs) -> EnvBase:
    from torchrl_protopool.teachers.carracing import make_carracing  # it builds on this module

    return make_carracing(**kwargs)


ENV_FACTORIES: dict[str, Callable[..., EnvBase]] = {
    "CarRacing-v3": _carracing,
    "LunarLander-v3": make_lunarlander,
    "LunarLanderContinuous-v3": lambda **kw: make_lunarlander(continuous=True, **kw),
}


def make_env(name: str, **kwargs) -> EnvBase:
    """Build a registered env by name, or any gymnasium id wrapped the same way."""
    if name in ENV_FACTORIES:
        return ENV_FACTORIES[name](**kwargs)
    return with_counters(GymEnv(name, **kwargs))
