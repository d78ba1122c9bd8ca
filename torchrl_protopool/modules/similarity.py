"""The similarity pieces a prototype head is made of: output activations, the projection
of latents and prototypes, squared distances and their log-similarity.

Shapes: B states, D latent size, M prototypes.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "ACTIVATIONS",
    "PerPrototypeProjection",
    "activation",
    "default_projection",
    "log_similarity",
    "pairwise_sq_distance",
    "pass_through_relu",
]


def pass_through_relu(x: torch.Tensor) -> torch.Tensor:
    """``relu(x)`` exactly, with the identity's gradient where it clamps.

    A plain ReLU output that goes negative on every state (a push of the prototypes can send it
    there) gets no gradient again and stays at zero for good: on CarRacing, 6 of 10 seeds of
    a student ended with gas (or brake) dead at 0 and a car that never moves. Passed through,
    an MSE target above zero pulls the output back, and a target of zero gives no gradient
    (the clamped output already equals it)."""
    return x + (x.clamp(min=0) - x).detach()


ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "identity": lambda x: x,
    "tanh": torch.tanh,
    "relu": pass_through_relu,
    "sigmoid": torch.sigmoid,
}


def activation(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """The function of an output activation: a name of :data:`ACTIVATIONS`, or
    ``"tanh:LOW:HIGH"``, a tanh scaled onto the box [LOW, HIGH] (an action dimension with
    finite bounds other than [-1, 1], e.g. a TD3 actor's ±0.4)."""
    if name in ACTIVATIONS:
        return ACTIVATIONS[name]
    kind, *bounds = name.split(":")
    try:
        low, high = (float(b) for b in bounds)
    except ValueError:
        low = high = None
    if kind != "tanh" or low is None or not low < high:
        raise ValueError(
            f"unknown activation {name!r}: activations are one of {sorted(ACTIVATIONS)} or 'tanh:LOW:HIGH' "
            "(LOW < HIGH) per action dimension."
        )
    half, middle = (high - low) / 2, (high + low) / 2
    return lambda x: middle + half * torch.tanh(x)


def default_projection(latent_dim: int, hidden: int = 50) -> nn.Sequential:
    """φ of the paper: Linear(D, 50) → per-row normalisation → ReLU → Linear(50, 50).

    The reference applies ``InstanceNorm1d(50)`` to (B, 50) rows, which normalises each row
    over its own features: that is a LayerNorm without affine parameters.
    """
    return nn.Sequential(
        nn.Linear(latent_dim, hidden),
        nn.LayerNorm(hidden, elementwise_affine=False),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
    )


def pairwise_sq_distance(x: torch.Tensor, y: torch.Tensor, y_sq: torch.Tensor | None = None) -> torch.Tensor:
    """[B, M] squared distances; unlike ``cdist(...)**2`` its gradient is finite at 0,
    which matters right after a prototype is pushed onto a training state. ``y_sq``: the
    rows' squared norms of ``y`` when already known (the prototypes' while acting)."""
    y_sq = y.pow(2).sum(-1) if y_sq is None else y_sq
    # one addmm for ‖x‖² + ‖y‖² − 2 x·y: scaling by −2 is exact, so it equals the three ops
    return torch.addmm(x.pow(2).sum(-1, keepdim=True) + y_sq, x, y.T, alpha=-2).clamp_min(0.0)


def log_similarity(sq_distance: torch.Tensor) -> torch.Tensor:
    """PW-Net's similarity ``log((d² + 1) / (d² + 1e-5))``: large when close, → 0 when far."""
    if torch.is_grad_enabled() and sq_distance.requires_grad:
        return torch.log((sq_distance + 1.0) / (sq_distance + 1e-5))
    return (sq_distance + 1.0).div_(sq_distance + 1e-5).log_()  # the same values, two buffers fewer


class PerPrototypeProjection(nn.Module):
    """PW-Net's projections: one network h_m per prototype, evaluated as one batched op.

    Each h_m is Linear(D, H) → per-row normalisation → ReLU → Linear(H, H), like
    :func:`default_projection`; states go through every h_m, prototype m through its own.
    """

    def __init__(self, num_prototypes: int, latent_dim: int, hidden: int = 50) -> None:
        super().__init__()
        self.hidden = hidden
        self.w1 = nn.Parameter(torch.empty(num_prototypes, latent_dim, hidden))
        self.b1 = nn.Parameter(torch.empty(num_prototypes, hidden))
        self.w2 = nn.Parameter(torch.empty(num_prototypes, hidden, hidden))
        self.b2 = nn.Parameter(torch.empty(num_prototypes, hidden))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """As ``nn.Linear`` does, per prototype: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
        for w, b in ((self.w1, self.b1), (self.w2, self.b2)):
            bound = 1.0 / w.shape[1] ** 0.5
            nn.init.uniform_(w, -bound, bound)
            nn.init.uniform_(b, -bound, bound)

    def _mlp(self, h: torch.Tensor, pattern1: str, pattern2: str) -> torch.Tensor:
        h = torch.einsum(pattern1, h, self.w1) + self.b1
        h = torch.relu(F.layer_norm(h, (self.hidden,)))
        return torch.einsum(pattern2, h, self.w2) + self.b2

    def sq_distance(self, latent: torch.Tensor, prototypes: torch.Tensor) -> torch.Tensor:
        """[B, M] ``‖h_m(z_b) − h_m(p_m)‖²``."""
        states = self._mlp(latent, "bd,mdh->bmh", "bmh,mhk->bmk")
        protos = self._mlp(prototypes, "md,mdh->mh", "mh,mhk->mk")
        return (states - protos).pow(2).sum(-1)
