"""Seeded randomness that leaves the caller's random stream alone.

A library call that needs randomness (shuffles, Gumbel noise, a sampling teacher,
epsilon-greedy actions) runs inside :func:`isolated_rng`: torch's global generator is
seeded for the block and restored afterwards, so calling the library never changes what
the user's next ``torch.rand`` returns, and the same seed gives the same run. The global
generator is forked rather than replaced by ``torch.Generator`` objects because TorchRL's
distributions (a ``ProbabilisticActor`` sampling its action), ``EGreedyModule`` and
``vmap(randomness="different")`` draw from it and take no generator.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["isolated_rng"]


@contextmanager
def isolated_rng(seed: int | None = None) -> Iterator[None]:
    """Run the block on torch's global generator seeded with ``seed`` (``None``: as it is),
    then restore the generator's state (CPU, and CUDA devices already in use).

    Examples:
        >>> import torch
        >>> from torchrl_protopool.seeding import isolated_rng
        >>> state = torch.random.get_rng_state()
        >>> with isolated_rng(0):
        ...     a = torch.rand(1)
        >>> with isolated_rng(0):
        ...     b = torch.rand(1)
        >>> bool(a == b), bool((torch.random.get_rng_state() == state).all())
        (True, True)
    """
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices=devices):
        if seed is not None:
            torch.manual_seed(seed)
        yield
