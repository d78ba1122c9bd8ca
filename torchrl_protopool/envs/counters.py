"""What every env of the project carries, and a guard for torch's thread count."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torchrl.envs import EnvBase, RewardSum, StepCounter, TransformedEnv

__all__ = ["keep_num_threads", "with_counters"]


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


def with_counters(env: EnvBase) -> TransformedEnv:
    """Append the ``StepCounter`` and ``RewardSum`` every env of the project carries."""
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(StepCounter())
    env.append_transform(RewardSum())
    return env
