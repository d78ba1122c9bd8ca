"""Prototype initialisation: random normal, or the paper's k-means over teacher latents."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from sklearn.cluster import KMeans

from torchrl_protopool.data import TeacherDataset, action_groups
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.seeding import derive

__all__ = ["align_assignment", "init_prototypes", "initialise_heads", "kmeans_centroids"]


def kmeans_centroids(
    dataset: TeacherDataset,
    num_slots: int,
    seed: int = 0,
    max_states: int = 50_000,
    rows: torch.Tensor | None = None,
) -> torch.Tensor:
    """[N, K, D] k-means centroids of each action's latents (see :func:`action_groups`),
    over the dataset ``rows`` (default: all; the training rows when some are held out).

    At most ``max_states`` states per action are clustered (a seeded subsample). An action
    with fewer states than ``num_slots`` (a discrete action the teacher seldom takes) is topped
    up with seeded training states, with a warning.

    Raises:
        ValueError: the rows hold fewer states than ``num_slots``.
    """
    rows = torch.arange(len(dataset)) if rows is None else rows
    if len(rows) < num_slots:
        raise ValueError(
            f"the dataset's training rows hold {len(rows)} state(s), fewer than num_slots={num_slots}: k-means "
            "cannot place one centroid per slot. Collect more episodes, use fewer slots, or init='random'."
        )
    groups = action_groups(dataset.labels()[rows], dataset.discrete, dataset.meta["num_actions"])
    groups = [rows[idx] for idx in groups]
    gen = torch.Generator().manual_seed(seed)
    centroids = []
    for action, idx in enumerate(groups):
        if len(idx) < num_slots:
            idx = _topped_up(idx, rows, num_slots, gen, action)
        if len(idx) > max_states:
            idx = idx[torch.randperm(len(idx), generator=gen)[:max_states]]
        latents = dataset.latents(idx.sort().values).numpy()
        km = KMeans(n_clusters=num_slots, n_init=10, random_state=seed).fit(latents.astype(np.float64))
        centroids.append(torch.as_tensor(km.cluster_centers_, dtype=torch.float32))
    return torch.stack(centroids)


def _topped_up(
    idx: torch.Tensor, rows: torch.Tensor, num_slots: int, gen: torch.Generator, action: int
) -> torch.Tensor:
    """``idx`` with seeded other ``rows`` added up to ``num_slots`` states."""
    others = rows[~torch.isin(rows, idx)]
    extra = others[torch.randperm(len(others), generator=gen)[: num_slots - len(idx)]]
    warnings.warn(
        f"action {action} has {len(idx)} state(s) in the dataset for num_slots={num_slots}: its other slots start on "
        "random training states. Collect more episodes (or use fewer slots) for prototypes of that action.",
        stacklevel=4,
    )
    return torch.cat([idx, extra])


@torch.no_grad()
def init_prototypes(
    head: PrototypeHead,
    dataset: TeacherDataset | None,
    method: str = "kmeans",
    seed: int = 0,
    rows: torch.Tensor | None = None,
) -> None:
    """Initialise ``head.prototypes`` in place (from the dataset ``rows``, default all).

    ``"random"``: standard normal (seeded). ``"kmeans"``: the K·N centroids of
    :func:`kmeans_centroids`, interleaved across actions (slot 0 of every action, then slot
    1, …) so that the first M cover the actions evenly; when M > K·N, the remaining
    prototypes are latents of distinct training states drawn with the seed.
    """
    gen = torch.Generator().manual_seed(seed)
    if method == "random":
        head.prototypes.copy_(torch.randn(head.prototypes.shape, generator=gen))
        return
    if method != "kmeans":
        raise ValueError(f"init must be 'kmeans' or 'random', got {method!r}.")
    if dataset is None:
        raise ValueError("k-means initialisation needs the teacher dataset.")
    rows = torch.arange(len(dataset)) if rows is None else rows
    centroids = kmeans_centroids(dataset, head.num_slots, seed, rows=rows).transpose(0, 1).reshape(-1, head.latent_dim)
    m = head.num_prototypes
    if m > len(centroids) + len(rows):
        raise ValueError(
            f"{m} prototypes cannot be {m} distinct training states: the dataset has {len(rows)} to train on. "
            "Use fewer prototypes, or collect more episodes."
        )
    if m > len(centroids):
        extra = rows[torch.randperm(len(rows), generator=gen)[: m - len(centroids)]].sort().values
        centroids = torch.cat([centroids, dataset.latents(extra)])
    head.prototypes.copy_(centroids[:m])


@torch.no_grad()
def align_assignment(head: PrototypeHead, strength: float = 1.0) -> None:
    """Bias each learned slot towards the k-means prototype made for it: slot k of action n
    towards prototype k·N + n (the centroid of that action's k-th cluster, see
    :func:`init_prototypes`), by ``strength`` added to its logit. Slots without such a
    prototype (M < K·N) and fixed assignments are left as they are."""
    if head.assignment_logits is None:
        return
    n_actions = head.num_actions
    for m in range(min(head.num_prototypes, n_actions * head.num_slots)):
        head.assignment_logits[m % n_actions, m, m // n_actions] += strength


def initialise_heads(
    heads: Sequence[PrototypeHead], seeds: Sequence[int], dataset: TeacherDataset, config: Any, rows: torch.Tensor,
    movable: bool,
) -> None:  # fmt: skip
    """Re-initialise each head from its seed (torch's global generator: call it inside
    :func:`~torchrl_protopool.seeding.isolated_rng`); with ``movable`` prototypes, place them
    on the dataset ``rows`` as ``config.init`` says, and with k-means and
    ``config.align_assignment`` start each slot on the prototype made for it."""
    for head, seed in zip(heads, seeds, strict=True):
        torch.manual_seed(derive(seed, "init"))
        head.reset_parameters()
        if movable:
            init_prototypes(head, dataset, config.init, derive(seed, "prototypes"), rows=rows)
            if config.init == "kmeans" and config.align_assignment:
                align_assignment(head)
