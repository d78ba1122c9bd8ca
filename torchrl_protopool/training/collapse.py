"""Assignment collapse: several slots on the same prototype while other prototypes sit unused.

The Gumbel-softmax is nearly hard from the first epochs (see :class:`GumbelSchedule`), so
once two slots pick the same prototype their gradients vanish and they stay there: the pool
then has prototypes that no slot uses, and the actions share the few others. The guard
here re-seeds each unused prototype on the training state the student fits worst for the
action of a duplicated slot, and points that slot at it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import action_index

__all__ = ["assignment_collapse", "reseed_collapsed", "worst_fit_states"]


def assignment_collapse(head: PrototypeHead) -> dict[str, list]:
    """Which prototypes no slot holds, and which slots duplicate another's prototype.

    Slots are read in order (action 0's slots, then action 1's, …); a slot is a duplicate
    when an earlier slot already holds its prototype (in the same action or another). The
    head is ``collapsed`` when both lists are non-empty: some slots could hold distinct
    prototypes and do not. A fixed assignment (PW-Net's family) is never collapsed.

    Examples:
        >>> head = PrototypeHead(4, num_actions=2, num_prototypes=4, num_slots=2)
        >>> with torch.no_grad():
        ...     _ = head.assignment_logits.zero_()
        ...     head.assignment_logits[:, 0, 0] = head.assignment_logits[:, 1, 1] = 1.0
        >>> head.assigned_prototypes().tolist()  # both actions on prototypes 0 and 1
        [[0, 1], [0, 1]]
        >>> assignment_collapse(head)
        {'unused': [2, 3], 'duplicates': [(1, 0), (1, 1)], 'collapsed': True}
    """
    if head.assignment_logits is None:
        return {"unused": [], "duplicates": [], "collapsed": False}
    slots = head.assigned_prototypes()
    seen: set[int] = set()
    duplicates = []
    for n, row in enumerate(slots.tolist()):
        for k, proto in enumerate(row):
            if proto in seen:
                duplicates.append((n, k))
            seen.add(proto)
    unused = [p for p in range(head.num_prototypes) if p not in seen]
    return {"unused": unused, "duplicates": duplicates, "collapsed": bool(unused and duplicates)}


def _per_action_error(head: PrototypeHead, latent: torch.Tensor, label: torch.Tensor, discrete: bool) -> torch.Tensor:
    """[B, N] each state's distillation error, put on the action it concerns: the squared
    error of each dimension (continuous); the cross-entropy on the teacher's action, and
    −inf for the other actions (discrete: a state is a candidate for its own action only)."""
    output = head(latent)[0]
    if not discrete:
        return (output - label.to(output.dtype)).pow(2)
    target = action_index(label)
    error = torch.full_like(output, -float("inf"))
    return error.scatter_(1, target.unsqueeze(1), F.cross_entropy(output, target, reduction="none").unsqueeze(1))


@torch.no_grad()
def worst_fit_states(
    head: PrototypeHead,
    dataset: TeacherDataset,
    count: int,
    allowed: torch.Tensor | None = None,
    chunk_size: int = 16384,
) -> torch.Tensor:
    """[count, N] dataset rows, per action, of the ``count`` states the head fits worst
    for it (largest error first, see :func:`_per_action_error`), among the rows where
    ``allowed`` is true (default all) that are not already a prototype; -1 where there are
    fewer such states.

    The head acts as a policy does (eval mode: hard assignment, no Gumbel noise), so the
    result is deterministic and draws nothing from a random stream. It streams the dataset
    in chunks (memory: one chunk × N, plus the running top ``count``).
    """
    was_training = head.training
    head.eval()
    device = head.prototypes.device
    taken = head.prototype_index[head.prototype_index >= 0].cpu()
    best = torch.full((count, head.num_actions), -float("inf"))
    index = torch.zeros((count, head.num_actions), dtype=torch.long)
    for start, chunk in dataset.iter_chunks(chunk_size, keys=[dataset.latent_key, dataset.label_key]):
        latent = chunk.get(dataset.latent_key).float().to(device)
        error = _per_action_error(head, latent, chunk.get(dataset.label_key).to(device), dataset.discrete).cpu()
        rows = torch.arange(start, start + len(error))
        excluded = torch.isin(rows, taken) if allowed is None else ~allowed[rows] | torch.isin(rows, taken)
        error[excluded] = -float("inf")
        merged = torch.cat([best, error])
        keep = merged.topk(min(count, len(merged)), dim=0).indices
        best = merged.gather(0, keep)
        index = torch.cat([index, rows.unsqueeze(1).expand(-1, head.num_actions)]).gather(0, keep)
    head.train(was_training)
    return torch.where(torch.isfinite(best), index, -1)


@torch.no_grad()
def reseed_collapsed(
    head: PrototypeHead,
    dataset: TeacherDataset,
    allowed: torch.Tensor | None = None,
    margin: float = 1.0,
    chunk_size: int = 16384,
) -> int:
    """Repair an assignment collapse (:func:`assignment_collapse`); returns how many
    prototypes were re-seeded (0 for a healthy head, which is left untouched).

    Each duplicate slot, in order, takes the next unused prototype: that prototype becomes
    the latent of the training state (a row where ``allowed`` is true) the student fits
    worst for the slot's action, its ``prototype_index`` records the row, and the slot's
    assignment logit for it is set ``margin`` above the slot's largest, so that the hard
    assignment picks it. The re-seeded prototypes are real states, as after a push.

    Examples:
        >>> head = student.head  # 8 prototypes, 4 actions × 2 slots
        >>> with torch.no_grad():  # every action's slots on prototypes 0 and 1
        ...     _ = head.assignment_logits.zero_()
        ...     head.assignment_logits[:, 0, 0] = head.assignment_logits[:, 1, 1] = 1.0
        >>> reseed_collapsed(head, dataset)
        6
        >>> head.assigned_prototypes().unique().numel(), assignment_collapse(head)["collapsed"]
        (8, False)
    """
    found = assignment_collapse(head)
    if not found["collapsed"]:
        return 0
    repairs = list(zip(found["duplicates"], found["unused"], strict=False))
    worst = worst_fit_states(head, dataset, len(repairs), allowed, chunk_size)
    chosen: list[int] = []
    logits = head.assignment_logits
    for (n, k), proto in repairs:
        row = next((r for r in worst[:, n].tolist() if r >= 0 and r not in chosen), None)
        if row is None:  # fewer candidate states than repairs (a tiny dataset): leave the rest
            continue
        chosen.append(row)
        head.prototypes[proto] = dataset.latents([row])[0].to(head.prototypes.device)
        head.prototype_index[proto] = row
        logits[n, proto, k] = logits[n, :, k].max() + margin
    return len(chosen)
