"""The baselines of the paper, as the same kind of TorchRL policy as Shared-PW-Net.

- :class:`PWNet` (Kenny et al., ICLR 2023): fixed, human-defined prototypes (real dataset
  states), one projection network per prototype, a fixed human-defined W'; only the
  projections train.
- :class:`PWNetStar`: one shared projection, trainable prototypes owned by fixed action
  slots, trainable W. PW-Net* projects its prototypes once, at the end of training
  (``ProjectionSchedule(final_only=True)``); PW-Net** uses Shared-PW-Net's schedule.
- :class:`BCMLP`: the uninterpretable reference, an MLP head on the same frozen latent.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_protopool.modules.policy import StudentPolicy, default_activations
from torchrl_protopool.modules.prototype_head import ACTIVATIONS, PerPrototypeProjection, PrototypeHead
from torchrl_protopool.modules.teacher import Teacher

if TYPE_CHECKING:  # the data package imports this one
    from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["BCMLP", "MLPHead", "PWNet", "PWNetStar", "select_pwnet_prototypes", "slots_from_weight"]


def select_pwnet_prototypes(dataset: TeacherDataset) -> tuple[list[int], list[list[float]]]:
    """PW-Net's automatic human-defined prototypes and their W' ([N, P]).

    Discrete: for each action, the training state whose latent is nearest that action's
    mean latent; W' is the identity. Continuous: per action dimension, the state with the
    largest action (W' entry +1) and, where the teacher's actions go negative, the one with
    the smallest (W' entry −1): left / right / accelerate / brake for CarRacing.
    """
    labels = dataset.labels()
    latents = dataset.storage.get(dataset.latent_key).as_subclass(torch.Tensor).float()
    n = dataset.meta["num_actions"]
    indices: list[int] = []
    rows: list[tuple[int, float]] = []
    if dataset.discrete:
        for a in range(n):
            own = (labels == a).nonzero().reshape(-1)
            if len(own) == 0:
                raise ValueError(f"action {a} never occurs in the dataset: PW-Net needs one state per action.")
            mean = latents[own].mean(0)
            indices.append(int(own[(latents[own] - mean).pow(2).sum(-1).argmin()]))
            rows.append((a, 1.0))
    else:
        for d in range(n):
            if labels[:, d].min() < 0:
                indices.append(int(labels[:, d].argmin()))
                rows.append((d, -1.0))
            indices.append(int(labels[:, d].argmax()))
            rows.append((d, 1.0))
    weight = [[sign if action == i else 0.0 for action, sign in rows] for i in range(n)]
    return indices, weight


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
        prototype_indices: dataset rows used as prototypes (see :func:`select_pwnet_prototypes`).
        weight: W' as [N, P] (rows: actions / action dimensions, columns: prototypes).

    Keyword Args:
        dataset: the teacher dataset the indices refer to (needed to place the prototypes;
            :meth:`load` restores them from the checkpoint instead).
        activations: as :class:`SharedPWNet`.
        hidden: width of each projection. Defaults to 50.

    Examples:
        >>> indices, w_prime = select_pwnet_prototypes(dataset)
        >>> student = PWNet(teacher, indices, w_prime, dataset=dataset)
    """

    def __init__(
        self,
        teacher: Teacher,
        prototype_indices: Sequence[int],
        weight: Sequence[Sequence[float]],
        *,
        dataset: TeacherDataset | None = None,
        activations: str | Sequence[str] | None = None,
        hidden: int = 50,
        logits_key: NestedKey = "logits",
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
        if dataset is not None:
            with torch.no_grad():
                head.prototypes.copy_(dataset.latents(list(prototype_indices)))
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

    Args:
        teacher: the wrapped teacher.
        num_slots: K prototypes per action (M = N·K).

    Keyword Args:
        activations: as :class:`SharedPWNet`.
    """

    def __init__(
        self,
        teacher: Teacher,
        num_slots: int = 1,
        *,
        activations: str | Sequence[str] | None = None,
        logits_key: NestedKey = "logits",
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
        super().__init__(teacher, head, {"num_slots": num_slots, "activations": head.activations}, logits_key)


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

    def reset_parameters(self) -> None:
        for m in self.net:
            if isinstance(m, nn.Linear):
                m.reset_parameters()

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        out = self.net(latent)
        return torch.stack([ACTIVATIONS[a](out[..., i]) for i, a in enumerate(self.activations)], -1)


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
        logits_key: NestedKey = "logits",
    ) -> None:
        acts = activations if activations is not None else default_activations(teacher)
        names = [acts] * teacher.num_actions if isinstance(acts, str) else list(acts)
        head = MLPHead(teacher.latent_dim, teacher.num_actions, list(hidden), names)
        super().__init__(teacher, head, {"hidden": list(hidden), "activations": names}, logits_key)
