"""The push (ProtoPNet's name for it): move each prototype onto the real training state
nearest to it in φ space, so that every prototype *is* a state the teacher visited."""

from __future__ import annotations

import torch
import torch.distributed as dist

from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.distributed import world
from torchrl_protopool.modules.prototype_head import PrototypeHead

__all__ = ["nearest_states", "push_prototypes"]


@torch.no_grad()
def nearest_states(
    head: PrototypeHead, dataset: TeacherDataset, chunk_size: int = 16384, allowed: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Dataset index and squared φ distance of the state nearest each prototype (among the
    rows where the boolean mask ``allowed`` is true, default all).

    Streams the dataset in chunks: memory is one chunk × M distances, whatever its size.
    Under ``torch.distributed``, each rank searches its contiguous shard of the rows and
    the per-rank candidates are all-gathered, so every rank gets the global nearest state
    (ties go to the lowest index, as in one process).
    """
    rank, world_size = world()
    lo, hi = len(dataset) * rank // world_size, len(dataset) * (rank + 1) // world_size
    best = torch.full((head.num_prototypes,), float("inf"))
    index = torch.full((head.num_prototypes,), -1, dtype=torch.long)
    device = head.prototypes.device
    for start, chunk in dataset.iter_chunks(chunk_size, keys=[dataset.latent_key], rows=(lo, hi)):
        d = head.sq_distance(chunk.get(dataset.latent_key).float().to(device)).cpu()
        if allowed is not None:  # e.g. the training rows: prototypes never become held-out states
            d[~allowed[start : start + len(d)]] = float("inf")
        value, arg = d.min(0)
        better = value < best
        best[better], index[better] = value[better], arg[better] + start
    if world_size > 1:
        values, indices = (
            [torch.empty_like(best) for _ in range(world_size)],
            [torch.empty_like(index) for _ in range(world_size)],
        )
        dist.all_gather(values, best)
        dist.all_gather(indices, index)
        winner = torch.stack(values).argmin(0)  # first minimum: the lowest rank, i.e. the lowest index
        best = torch.stack(values).gather(0, winner.unsqueeze(0))[0]
        index = torch.stack(indices).gather(0, winner.unsqueeze(0))[0]
    return index, best


@torch.no_grad()
def push_prototypes(
    head: PrototypeHead, dataset: TeacherDataset, chunk_size: int = 16384, allowed: torch.Tensor | None = None
) -> torch.Tensor:
    """Replace each prototype by the latent of its nearest training state (in φ space) and
    record that state's dataset index in ``head.prototype_index``; returns the indices."""
    index, _ = nearest_states(head, dataset, chunk_size, allowed)
    latents = dataset.latents(index)
    head.prototypes.copy_(latents)
    head.prototype_index.copy_(index)
    return index
