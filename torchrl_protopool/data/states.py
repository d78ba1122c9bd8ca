"""Which dataset states belong to each action, and which serve as PW-Net's prototypes."""

from __future__ import annotations

import torch

from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["action_groups", "select_pwnet_prototypes"]


def action_groups(labels: torch.Tensor, discrete: bool, num_actions: int) -> list[torch.Tensor]:
    """Dataset indices of the states that belong to each action.

    Discrete: the states where the teacher chose that action. Continuous: per action
    dimension, the states whose |action| exceeds that dimension's mean |action| over the
    dataset (the paper's rule; the reference code takes the threshold from the last
    transition only, which is a bug).
    """
    if discrete:
        return [(labels == a).nonzero().reshape(-1) for a in range(num_actions)]
    magnitude = labels.abs()
    threshold = magnitude.mean(0)
    return [(magnitude[:, n] > threshold[n]).nonzero().reshape(-1) for n in range(num_actions)]


def select_pwnet_prototypes(dataset: TeacherDataset) -> tuple[list[int], list[list[float]]]:
    """PW-Net's automatic human-defined prototypes and their W' ([N, P]).

    Discrete: for each action, the training state whose latent is nearest that action's
    mean latent; W' is the identity. Continuous: per action dimension, the state with the
    largest action (W' entry +1) and, where the teacher's actions go negative, the one with
    the smallest (W' entry −1): left / right / accelerate / brake for CarRacing.
    """
    labels = dataset.labels()
    latents = dataset.latents(torch.arange(len(dataset)))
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
