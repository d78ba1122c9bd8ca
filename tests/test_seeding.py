"""Library calls leave the caller's random stream alone, and stay deterministic."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from torchrl_protopool import DistillConfig, Distiller, SharedPWNet, make_env
from torchrl_protopool.evaluation import run_episodes
from torchrl_protopool.seeding import STREAMS, TORCH_STREAMS, derive


def _stream_after(fn) -> torch.Tensor:
    torch.manual_seed(123)
    fn()
    return torch.rand(4)


def test_fit_and_episodes_leave_the_callers_stream(dataset, teacher):
    """Building a module draws its initial weights, as any torch module does; training and
    evaluating it draw from a stream of their own."""
    untouched = _stream_after(lambda: None)
    cfg = DistillConfig(epochs=2, freeze_last=1)
    runs = [Distiller(SharedPWNet(teacher, 4, 1), dataset, cfg, logger=None, progress=False) for _ in range(3)]
    assert torch.equal(_stream_after(runs[0].fit), untouched)
    episodes = lambda: run_episodes(lambda: make_env("LunarLander-v3"), teacher.actor, 1)  # noqa: E731
    assert torch.equal(_stream_after(episodes), untouched)
    # and the runs are still determined by their own seed, whatever the caller's state
    torch.manual_seed(1)
    a = runs[1].fit()
    torch.manual_seed(2)
    b = runs[2].fit()
    assert a[-1]["loss"] == b[-1]["loss"] == runs[0].history[-1]["loss"]


def test_every_derived_seed_comes_from_derive():
    """A seed computed from a run's seed outside :func:`derive` (``seed * 1_000_003 + ...``,
    ``seed + 10_000``) is a stream nobody lists: the package has none."""
    package = Path(__file__).resolve().parents[1] / "torchrl_protopool"
    pattern = re.compile(r"seed\w*(\[0\])?\s*[*+]\s*\d")
    hits = [
        f"{path.relative_to(package)}:{n}: {line.strip()}"
        for path in package.rglob("*.py")
        if path.name != "seeding.py"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line) and not line.lstrip().startswith(("#", ">>>"))
    ]
    assert not hits, f"derive these with seeding.derive(seed, purpose, ...): {hits}"


def test_derive_pins_the_streams_the_results_were_made_with():
    assert derive(3, "shuffle", 7) == 3 * 1_000_003 + 7 and derive(3, "gumbel", 7) == 3 * 1_000_003 + 700_007
    assert derive(3, "evaluation") == 10_003 and derive(3, "round_env", 2) == 103_002
    with pytest.raises(ValueError, match="unknown seed purpose"):
        derive(0, "nothing")


def _torch_seeds(members: range, epochs: int, rounds: int) -> list[int]:
    """Every seed a run with these members draws torch's generator from."""
    counts = {"shuffle": epochs, "gumbel": epochs, "round_mixture": rounds, "round_holdout": rounds}
    return [
        derive(seed, purpose, *([i] if purpose in counts else []))
        for seed in members
        for purpose in TORCH_STREAMS
        for i in range(counts.get(purpose, 1))
    ]


@pytest.mark.parametrize("first", [0, 1, 7, 1234])
def test_no_two_torch_streams_of_a_run_share_a_seed(first):
    """Epoch e's Gumbel noise once reused member 0's shuffle of epoch e + 1, and seed 0's
    initial weights its first shuffle: a run's streams must be apart at any epoch and round."""
    seeds = _torch_seeds(range(first, first + 5), epochs=3_000, rounds=50)
    assert len(set(seeds)) == len(seeds)
    assert set(TORCH_STREAMS) <= set(STREAMS)
