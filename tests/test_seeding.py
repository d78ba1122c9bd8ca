"""Library calls leave the caller's random stream alone, and stay deterministic."""

from __future__ import annotations

import torch

from torchrl_protopool import DistillConfig, Distiller, SharedPWNet, make_env
from torchrl_protopool.evaluation import run_episodes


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
