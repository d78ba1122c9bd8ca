"""Interpretability metrics of a prototype student, measured on its teacher's dataset."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from torchrl_protopool.data import TeacherDataset, action_groups
from torchrl_protopool.explain.explanation import explain_decisions, prototype_head
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead

__all__ = ["interpretability_metrics"]


def _scan_dataset(
    student: StudentPolicy, head: PrototypeHead, dataset: TeacherDataset, purity_k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass over the dataset, in chunks (it may not fit in memory): per prototype, how
    many decisions it drives most ([M]) and its ``purity_k`` nearest states' indices ([k, M])."""
    m = head.num_prototypes
    counts = torch.zeros(m)
    best_d = torch.full((purity_k, m), float("inf"))
    best_i = torch.zeros((purity_k, m), dtype=torch.long)
    for start, chunk in dataset.iter_chunks(4096, keys=[dataset.latent_key]):
        states = explain_decisions(student, chunk, top=1)["states"]
        counts += torch.bincount(states["decision_prototypes"][:, 0], minlength=m).float()
        dist = head.sq_distance(chunk.get(dataset.latent_key).float())  # [B, M]
        # a running top-k: merge this chunk's distances with the best so far
        merged_d = torch.cat([best_d, dist])
        merged_i = torch.cat([best_i, torch.arange(start, start + len(dist)).unsqueeze(1).expand(-1, m)])
        keep = merged_d.topk(min(purity_k, len(merged_d)), dim=0, largest=False).indices
        best_d, best_i = merged_d.gather(0, keep), merged_i.gather(0, keep)
    return counts, best_i


def _slot_distributions(head: PrototypeHead) -> tuple[list[float], float]:
    """Per action, the largest cosine between two slots' distributions over prototypes, and
    the assignment's sharpness (1 − mean slot entropy / log M)."""
    m = head.num_prototypes
    if head.assignment_logits is not None:
        # what training ended on: the logits at the last scale and temperature, without noise
        dist_over_protos = (head.assignment_logits * head.gumbel_scale / head.gumbel_tau).softmax(1)  # [N, M, K]
    else:
        dist_over_protos = head.fixed_assignment
    unit = F.normalize(dist_over_protos, dim=1)
    cos = torch.einsum("nmk,nml->nkl", unit, unit)
    off = ~torch.eye(head.num_slots, dtype=torch.bool)
    ortho = [float(c[off].max()) if head.num_slots > 1 else 0.0 for c in cos]
    p = dist_over_protos.clamp_min(1e-12)
    entropy = -(p * p.log()).sum(1)  # [N, K]
    sharpness = 1.0 - float(entropy.mean()) / math.log(m) if m > 1 else 1.0
    return ortho, sharpness


def _purity(
    head: PrototypeHead, dataset: TeacherDataset, serves: torch.Tensor, nearest: torch.Tensor
) -> list[float | None]:
    """Per prototype, the fraction of its nearest states (``nearest`` [k, M]) whose teacher
    action is one the prototype serves (``serves`` [M, N]); ``None`` where it serves none."""
    groups = action_groups(dataset.labels(), dataset.discrete, dataset.meta["num_actions"])
    member = torch.zeros(len(dataset), head.num_actions, dtype=torch.bool)
    for action, idx in enumerate(groups):
        member[idx, action] = True
    purity: list[float | None] = []
    for proto in range(head.num_prototypes):
        if not serves[proto].any():
            purity.append(None)
            continue
        near = member[nearest[:, proto]]  # [k, N]
        purity.append(float((near & serves[proto]).any(-1).float().mean()))
    return purity


@torch.no_grad()
def interpretability_metrics(student: StudentPolicy, dataset: TeacherDataset, purity_k: int = 50) -> dict:
    """Usage, sharing, slot orthogonality, assignment sharpness and purity.

    - ``usage``: per prototype, the fraction of dataset states whose decision it drives
      most (the top of :func:`explain_decisions`'s ``decision_prototypes``); ``dead``: those never on
      top.
    - ``sharing``: per prototype, how many actions hold it in a slot; ``shared``: those
      held by more than one action.
    - ``slot_orthogonality``: per action, the largest cosine between two of its slots'
      distributions over prototypes (softmax of the assignment logits at the last training
      scale and temperature, without Gumbel noise; 0 = distinct prototypes, 1 = the same
      one); a fixed assignment uses its 0/1 matrix.
    - ``sharpness``: 1 − (mean entropy of the slots' distributions) / log M (1 = every slot
      certain of its prototype, 0 = uniform).
    - ``purity``: per prototype, among its ``purity_k`` nearest dataset states in φ space,
      the fraction whose action (the teacher's, discrete; a dimension above its mean |a|,
      continuous) is one the prototype is assigned to; ``None`` for a prototype held by no slot.

    Examples:
        >>> m = interpretability_metrics(student, dataset, purity_k=10)
        >>> len(m["usage"]), len(m["purity"])  # one entry per prototype
        (8, 8)
        >>> m["dead"], m["sharpness"]  # depend on the training  # doctest: +SKIP
        ([3, 6], 0.97)
    """
    head = prototype_head(student)
    m = head.num_prototypes
    counts, nearest = _scan_dataset(student, head, dataset, purity_k)
    slots = head.assigned_prototypes()
    serves = torch.stack([(slots == p).any(-1) for p in range(m)])  # [M, N]
    ortho, sharpness = _slot_distributions(head)
    return {
        "usage": (counts / counts.sum()).tolist(),
        "dead": [i for i in range(m) if counts[i] == 0],
        "sharing": serves.sum(-1).tolist(),
        "shared": [i for i in range(m) if serves[i].sum() > 1],
        "slot_orthogonality": ortho,
        "sharpness": sharpness,
        "purity": _purity(head, dataset, serves, nearest),
        "purity_k": purity_k,
    }
