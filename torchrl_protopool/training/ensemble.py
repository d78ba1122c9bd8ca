"""Several students trained as one: their parameters copied into and out of the stacked
parameters the vmapped loss trains (TorchRL's ensemble idiom)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.objectives.distillation import PrototypeDistillationLoss

__all__ = ["from_stacked", "to_stacked"]


@torch.no_grad()
def to_stacked(loss_module: PrototypeDistillationLoss, students: Sequence[StudentPolicy]) -> None:
    """Copy the students' parameters, buffers and trainable flags into the loss's stacked
    parameters (after per-student work: init, push, schedules); nothing for one student,
    whose own parameters the loss holds."""
    if len(students) == 1:
        return
    stacked = loss_module.student_network_params
    for i, student in enumerate(students):
        for key, value in TensorDict.from_module(student.prototype_module).items(True, True):
            stacked.get(key)[i].copy_(value)
    for key, value in TensorDict.from_module(students[0].prototype_module).items(True, True):
        if isinstance(value, torch.nn.Parameter):
            stacked.get(key).requires_grad_(value.requires_grad)


@torch.no_grad()
def from_stacked(loss_module: PrototypeDistillationLoss, students: Sequence[StudentPolicy]) -> None:
    """Copy the trained stacked parameters back into each student (nothing for one)."""
    if len(students) == 1:
        return
    stacked = loss_module.student_network_params
    for i, student in enumerate(students):
        for key, value in TensorDict.from_module(student.prototype_module).items(True, True):
            value.copy_(stacked.get(key)[i])
