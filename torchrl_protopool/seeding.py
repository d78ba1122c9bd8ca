"""Seeded randomness that leaves the caller's random stream alone.

A library call that needs randomness (shuffles, Gumbel noise, a sampling teacher,
epsilon-greedy actions) runs inside :func:`isolated_rng`: torch's global generator is
seeded for the block and restored afterwards, so calling the library never changes what
the user's next ``torch.rand`` returns, and the same seed gives the same run. The global
generator is forked rather than replaced by ``torch.Generator`` objects because TorchRL's
distributions (a ``ProbabilisticActor`` sampling its action), ``EGreedyModule`` and
``vmap(randomness="different")`` draw from it and take no generator.

Every seed the library derives from a run's seed comes from :func:`derive`, by purpose, so
that the streams are listed in one place (:data:`STREAMS`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

__all__ = ["STREAMS", "TORCH_STREAMS", "derive", "isolated_rng"]

#: purpose → the seed derived from a run's ``seed`` and the purpose's integers. Each purpose
#: has its own offset so that no two streams of a run share a seed at any epoch or round a run
#: can reach (a test checks it): a stream that repeats another's seed repeats its draws.
STREAMS: dict[str, Callable[..., int]] = {
    # torch's generator, within one distillation run (a member's seed; epochs and rounds < 100,000)
    "shuffle": lambda seed, epoch: seed * 1_000_003 + epoch,  # a member's permutation of an epoch
    "split": lambda seed: seed * 1_000_003 + 200_000,  # the held-out episodes
    "prototypes": lambda seed: seed * 1_000_003 + 300_000,  # where a member's prototypes start
    "round_mixture": lambda seed, r: seed * 1_000_003 + 500_000 + r,  # an online round's β draws
    "round_holdout": lambda seed, r: seed * 1_000_003 + 600_000 + r,  # an online round's held-out episodes
    "gumbel": lambda seed, epoch: seed * 1_000_003 + 700_000 + epoch,  # an epoch's Gumbel noise
    "reference": lambda seed: seed * 1_000_003 + 800_000,  # the fidelity gate's MLP head
    "init": lambda seed: seed * 1_000_003 + 900_000,  # a member's initial weights
    # env seeds (a space of their own), apart from the collected episodes' seed, seed + i
    "evaluation": lambda seed: seed + 10_000,  # evaluation episodes
    "evaluation_more": lambda seed, batch: seed + 20_000 + 1_000 * batch,  # the closed-loop gate's extra batches
    "round_env": lambda seed, r: seed * 1_000 + 100_000 + r,  # an online round's env
    "round_eval": lambda seed, r: seed + 30_000 + 1_000 * r,  # an online round's evaluation episodes
}

#: the purposes whose seeds feed torch's generator (the others seed envs)
TORCH_STREAMS = ("shuffle", "split", "prototypes", "round_mixture", "round_holdout", "gumbel", "reference", "init")


def derive(seed: int, purpose: str, *ints: int) -> int:
    """The seed of ``purpose`` (a key of :data:`STREAMS`) for a run seeded ``seed``, at
    ``ints`` (an epoch, a round).

    Examples:
        >>> from torchrl_protopool.seeding import derive
        >>> derive(0, "evaluation"), derive(2, "shuffle", 5)
        (10000, 2000011)
    """
    if purpose not in STREAMS:
        raise ValueError(f"unknown seed purpose {purpose!r}: use one of {', '.join(STREAMS)}.")
    return STREAMS[purpose](seed, *ints)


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
