"""What every env of the project carries, and a guard for torch's thread count."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torchrl.envs import EnvBase, RewardSum, StepCounter, TransformedEnv

from torchrl_protopool import keys

__all__ = ["has_counters", "keep_num_threads", "with_counters"]


@contextmanager
def keep_num_threads() -> Iterator[None]:
    """Restore torch's thread count on exit. Closing a batched env (``SerialEnv``,
    ``ParallelEnv``, e.g. by ``collector.shutdown()``) resets it to the count torchrl was
    imported with: a worker that chose 1 thread would run on 2 from there on, and stall
    beside other processes on a busy machine."""
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def has_counters(env: EnvBase) -> bool:
    """Whether ``env`` writes the step count and the episode's return the library reads."""
    observed = env.observation_spec.keys(True, True)
    return keys.STEP_COUNT in observed and keys.EPISODE_REWARD in observed


def with_counters(env: EnvBase) -> EnvBase:
    """``env`` with the ``StepCounter`` and ``RewardSum`` every env of the project carries,
    added only where it lacks them (a user's own ``TransformedEnv`` may have either already):
    ``env`` itself when it has both."""
    if has_counters(env):
        return env
    observed = env.observation_spec.keys(True, True)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if keys.STEP_COUNT not in observed:
        env.append_transform(StepCounter())  # writes keys.STEP_COUNT, its default
    if keys.EPISODE_REWARD not in observed:
        env.append_transform(RewardSum())  # writes keys.EPISODE_REWARD, its default
    return env
