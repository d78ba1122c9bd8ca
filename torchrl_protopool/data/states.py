"""Which dataset states belong to each action, which serve as PW-Net's prototypes, and which
episodes are held out for validation."""

from __future__ import annotations

import math

import torch

from torchrl_protopool import keys
from torchrl_protopool.data.teacher_dataset import TeacherDataset

__all__ = ["action_groups", "episode_split", "select_pwnet_prototypes"]


def episode_split(dataset: TeacherDataset, fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """``(train rows, validation rows, validation episodes)``: ``ceil(fraction · episodes)``
    whole episodes drawn with ``seed`` are held out (states of one episode are too alike to
    split between the two sides). ``fraction=0``, or a dataset of one episode, holds none out.

    Examples:
        >>> train, val, episodes = episode_split(dataset, 0.5, seed=0)
        >>> len(train) + len(val) == len(dataset)
        True
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"the validation fraction must be in [0, 1), got {fraction}.")
    episode = torch.cat([c.get(keys.EPISODE).reshape(-1) for _, c in dataset.iter_chunks(keys=[keys.EPISODE])])
    ids = torch.unique(episode)
    held = min(math.ceil(fraction * len(ids)), len(ids) - 1) if fraction > 0 else 0
    chosen = ids[torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed))[:held]].sort().values
    is_val = torch.isin(episode, chosen)
    rows = torch.arange(len(dataset))
    return rows[~is_val], rows[is_val], chosen.tolist()


def action_groups(labels: torch.Tensor, discrete: bool, num_actions: int) -> list[torch.Tensor]:
    """Dataset indices of the states that belong to each action.

    Discrete: the states where the teacher chose that action. Continuous: per action
    dimension, the states whose |action| exceeds that dimension's mean |action| over the
    dataset (the paper's rule; the reference code takes the threshold from the last
    transition only, which is a bug); where none does (a saturated, bang-bang dimension whose
    |action| is constant), the states at the mean, i.e. all of them.

    Examples:
        >>> bang_bang = torch.tensor([[0.4, 0.1], [-0.4, 0.9], [0.4, 0.0]])
        >>> [g.tolist() for g in action_groups(bang_bang, discrete=False, num_actions=2)]
        [[0, 1, 2], [1]]
    """
    if discrete:
        return [(labels == a).nonzero().reshape(-1) for a in range(num_actions)]
    magnitude = labels.abs()
    threshold = magnitude.mean(0)
    everyone = torch.arange(len(labels))
    groups = []
    for n in range(num_actions):
        above = (magnitude[:, n] > threshold[n]).nonzero().reshape(-1)
        # none above the mean: every |action| is the mean, up to the mean's rounding (which can
        # put it above them all: comparing with it would then keep no state)
        groups.append(above if len(above) else everyone)
    return groups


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
