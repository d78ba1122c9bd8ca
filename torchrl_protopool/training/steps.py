"""One epoch's optimiser steps: the loss they take, their seeded batches, a diverged loss,
the members' means."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.distributed as dist

from torchrl_protopool.distributed import world
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.objectives.distillation import PrototypeDistillationLoss
from torchrl_protopool.seeding import derive

__all__ = ["NonFiniteLossError", "check_finite", "checked_loss", "epoch_batches", "member_means"]


class NonFiniteLossError(ProtopoolError, RuntimeError):
    """A loss term became NaN or infinite during distillation."""


def epoch_batches(rows: torch.Tensor, seeds: Sequence[int], batch_size: int, epoch: int) -> list[torch.Tensor]:
    """Per step, the [members, batch] dataset indices: each member's own shuffle of ``rows``,
    seeded from its seed and the epoch, in batches (the last one shorter)."""
    per_member = []
    for seed in seeds:
        torch.manual_seed(derive(seed, "shuffle", epoch))
        order = rows[torch.randperm(len(rows))]
        per_member.append(order.split(batch_size))
    return [torch.stack(step) for step in zip(*per_member, strict=True)]


def check_finite(epoch: int, terms: dict[str, torch.Tensor], total: torch.Tensor, lr: float) -> None:
    """Raise :class:`NonFiniteLossError`, naming the terms, when the loss diverged."""
    if not torch.isfinite(total).all():
        bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
        raise NonFiniteLossError(
            f"epoch {epoch}: {bad} became non-finite; lower the learning rate "
            f"(lr={lr}) or check the dataset with TeacherDataset.check_finite()."
        )


def member_means(sums: dict[str, torch.Tensor], n: int, members: int) -> list[dict]:
    """Per member, the epoch's mean of each term from its batch-weighted ``sums`` over ``n``
    rows (over the whole dataset under torch.distributed, identical on every rank)."""
    if world()[1] > 1:
        keys = sorted(sums)
        flat = torch.stack([sums[k].reshape(-1) for k in keys] + [torch.full_like(sums[keys[0]].reshape(-1), n)])
        dist.all_reduce(flat)
        sums, n = {k: flat[i] for i, k in enumerate(keys)}, flat[-1]
    means = {k: (v / n).reshape(-1).tolist() for k, v in sums.items()}
    return [{k: v[i] for k, v in means.items()} for i in range(members)]


def checked_loss(
    loss_module: PrototypeDistillationLoss | None, students: Sequence[StudentPolicy], config
) -> PrototypeDistillationLoss:
    """``loss_module`` (built from the students and ``config``'s loss settings when ``None``),
    checked to train as many students as there are."""
    stacked = len(students) > 1
    loss = loss_module or PrototypeDistillationLoss(
        list(students) if stacked else students[0],
        distill=config.distill,
        cluster_coeff=config.cluster_coeff,
        separation_coeff=config.separation_coeff,
    )
    if loss.num_members != (len(students) if stacked else None):
        raise ValueError(
            f"the loss module trains {loss.num_members or 1} students, the distiller "
            f"{len(students)} seeds: build it from the list of students."
        )
    return loss
