"""The baselines of the paper, as the same kind of TorchRL policy as Shared-PW-Net.

- :class:`PWNet` (Kenny et al., ICLR 2023): fixed, human-defined prototypes (real dataset
  states), one projection network per prototype, a fixed human-defined W'; only the
  projections train.
- :class:`PWNetStar`: one shared projection, trainable prototypes owned by fixed action
  slots, trainable W. :meth:`PWNetStar.pwnet_star` pushes its prototypes onto real states
  once, at the end of training; :meth:`PWNetStar.pwnet_star_star` on Shared-PW-Net's
  schedule.
- :class:`BCMLP`: the uninterpretable reference, an MLP head on the same frozen latent.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_protopool import keys
from torchrl_protopool.modules.policy import StudentPolicy, default_activations
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.similarity import PerPrototypeProjection, activation
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["BCMLP", "MLPHead", "PWNet", "PWNetStar", "slots_from_weight"]


def slots_from_weight(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Turn a W' of shape [N, P] (prototype p feeds action n with weight W'[n, p]) into the
    slot form of :class:`PrototypeHead`: a fixed assignment [N, P, K] (action n's slots hold
    the prototypes with a non-zero W'[n, ·], K the most any action has, the rest empty) and
    the matching [N, N·K] weight, so that ``output = similarity @ W'.T`` exactly."""
    n, p = weight.shape
    k = max(1, int((weight != 0).sum(1).max()))
    assignment = torch.zeros(n, p, k)
    slot_weight = torch.zeros(n, n * k)
    for a in range(n):
        for slot, proto in enumerate((weight[a] != 0).nonzero().reshape(-1).tolist()):
            assignment[a, proto, slot] = 1.0
            slot_weight[a, a * k + slot] = weight[a, proto]
    return assignment, slot_weight


class PWNet(StudentPolicy):
    """PW-Net: prototypes fixed to given dataset states, one projection per prototype, fixed W'.

    Args:
        teacher: the wrapped teacher.
        prototype_indices: dataset rows used as prototypes (see
            :func:`~torchrl_protopool.data.select_pwnet_prototypes`).
        weight: W' as [N, P] (rows: actions / action dimensions, columns: prototypes).

    Keyword Args:
        prototype_latents: [P, D] the latents of those rows, which become the prototypes
            (``dataset.latents(prototype_indices)``; :meth:`load` restores them from the
            checkpoint instead).
        activations: as :class:`SharedPWNet`.
        hidden: width of each projection. Defaults to 50.

    Examples:
        >>> indices, w_prime = select_pwnet_prototypes(dataset)
        >>> student = PWNet(teacher, indices, w_prime, prototype_latents=dataset.latents(indices))
    """

    def __init__(
        self,
        teacher: Teacher,
        prototype_indices: Sequence[int],
        weight: Sequence[Sequence[float]],
        *,
        prototype_latents: torch.Tensor | None = None,
        activations: str | Sequence[str] | None = None,
        hidden: int = 50,
        logits_key: NestedKey = keys.LOGITS,
    ) -> None:
        w = torch.as_tensor(weight, dtype=torch.float32)
        m = len(prototype_indices)
        if w.shape != (teacher.num_actions, m):
            raise ValueError(f"W' must be [N={teacher.num_actions}, P={m}], got {tuple(w.shape)}.")
        assignment, slot_weight = slots_from_weight(w)
        head = PrototypeHead(
            teacher.latent_dim,
            teacher.num_actions,
            m,
            assignment.shape[-1],
            projection=PerPrototypeProjection(m, teacher.latent_dim, hidden),
            activations=activations if activations is not None else default_activations(teacher),
            fixed_assignment=assignment,
            fixed_weight=slot_weight,
            train_prototypes=False,
        )
        if prototype_latents is not None:
            with torch.no_grad():
                head.prototypes.copy_(prototype_latents)
                head.prototype_index.copy_(torch.as_tensor(list(prototype_indices)))
        config = {
            "prototype_indices": [int(i) for i in prototype_indices],
            "weight": w.tolist(),
            "activations": head.activations,
            "hidden": hidden,
        }
        super().__init__(teacher, head, config, logits_key)


class PWNetStar(StudentPolicy):
    """PW-Net* / PW-Net**: shared φ, trainable prototypes each owned by one action slot
    (prototype ``k·N + n`` in slot k of action n: the order in which k-means
    initialisation lays out each action's centroids), trainable W.

    The two differ only in when their prototypes are pushed onto real training states:
    PW-Net* once, after its last free epoch (:meth:`pwnet_star`, ``push_at_end_only``);
    PW-Net** on the distiller's schedule, as Shared-PW-Net (:meth:`pwnet_star_star`).

    Args:
        teacher: the wrapped teacher.
        num_slots: K prototypes per action (M = N·K).

    Keyword Args:
        push_at_end_only: push once at the end (PW-Net*); the :class:`Distiller` reads it.
        activations: as :class:`SharedPWNet`.

    Examples:
        >>> star = PWNetStar.pwnet_star(teacher, num_slots=1)
        >>> star.push_at_end_only, PWNetStar.pwnet_star_star(teacher).push_at_end_only
        (True, False)
    """

    @classmethod
    def pwnet_star(cls, teacher: Teacher, num_slots: int = 1, **kwargs: Any) -> PWNetStar:
        """PW-Net*: prototypes pushed onto real states once, at the end of training."""
        return cls(teacher, num_slots, push_at_end_only=True, **kwargs)

    @classmethod
    def pwnet_star_star(cls, teacher: Teacher, num_slots: int = 1, **kwargs: Any) -> PWNetStar:
        """PW-Net**: prototypes pushed on Shared-PW-Net's schedule."""
        return cls(teacher, num_slots, push_at_end_only=False, **kwargs)

    def __init__(
        self,
        teacher: Teacher,
        num_slots: int = 1,
        *,
        push_at_end_only: bool = False,
        activations: str | Sequence[str] | None = None,
        logits_key: NestedKey = keys.LOGITS,
    ) -> None:
        n = teacher.num_actions
        assignment = torch.zeros(n, n * num_slots, num_slots)
        for a in range(n):
            for k in range(num_slots):
                assignment[a, k * n + a, k] = 1.0
        head = PrototypeHead(
            teacher.latent_dim,
            n,
            n * num_slots,
            num_slots,
            activations=activations if activations is not None else default_activations(teacher),
            fixed_assignment=assignment,
        )
        config = {"num_slots": num_slots, "push_at_end_only": push_at_end_only, "activations": head.activations}
        super().__init__(teacher, head, config, logits_key)
        self.push_at_end_only = push_at_end_only


class MLPHead(nn.Module):
    """latent → MLP → per-dimension activation (no prototypes)."""

    def __init__(self, latent_dim: int, num_actions: int, hidden: Sequence[int], activations: Sequence[str]) -> None:
        super().__init__()
        sizes = [latent_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.net = nn.Sequential(*layers, nn.Linear(sizes[-1], num_actions))
        self.latent_dim, self.num_actions, self.activations = latent_dim, num_actions, list(activations)
        self._activation_fns = [activation(a) for a in self.activations]

    def reset_parameters(self) -> None:
        for m in self.net:
            if isinstance(m, nn.Linear):
                m.reset_parameters()

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        out = self.net(latent)
        return torch.stack([fn(out[..., i]) for i, fn in enumerate(self._activation_fns)], -1)


class BCMLP(StudentPolicy):
    """BC-MLP: what a user would pick without interpretability, a plain MLP head of
    similar size (two hidden layers of 50 by default) on the same frozen latent.

    Keyword Args:
        hidden: hidden layer sizes. Defaults to ``(50, 50)``.
        activations: as :class:`SharedPWNet`.
    """

    def __init__(
        self,
        teacher: Teacher,
        *,
        hidden: Sequence[int] = (50, 50),
        activations: str | Sequence[str] | None = None,
        logits_key: NestedKey = keys.LOGITS,
    ) -> None:
        acts = activations if activations is not None else default_activations(teacher)
        names = [acts] * teacher.num_actions if isinstance(acts, str) else list(acts)
        head = MLPHead(teacher.latent_dim, teacher.num_actions, list(hidden), names)
        super().__init__(teacher, head, {"hidden": list(hidden), "activations": names}, logits_key)
