"""Edit a trained prototype student and refit what the edit leaves free.

A person drops a prototype, pins one on a state of their choice, or fixes which prototype a
slot holds (:class:`~torchrl_protopool.modules.PrototypeHead`'s edits, which its checkpoint
keeps); :func:`edit_student` makes the edits on a copy of the student and refits W (and, if
asked, the slot assignment) on the dataset's training rows with a
:class:`~torchrl_protopool.Distiller` that moves nothing else. What that does to the policy in
the env is :func:`~torchrl_protopool.evaluation.compare_edit`'s to measure.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_protopool.data import TeacherDataset, episode_split
from torchrl_protopool.modules.policy import StudentPolicy, module_device
from torchrl_protopool.modules.prototype_head import EditError, PrototypeHead
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import Teacher, action_index
from torchrl_protopool.seeding import derive
from torchrl_protopool.training.config import DistillConfig, check_fits, dataset_fingerprint
from torchrl_protopool.training.distiller import Distiller
from torchrl_protopool.training.validation import HeldOut, greedy_actions

__all__ = [
    "DEFAULT_REFIT",
    "DEFAULT_REFIT_EPOCHS",
    "PROTOTYPE_REFIT_EPOCHS",
    "REFITS",
    "EditError",
    "EditResult",
    "edit_student",
    "from_states",
    "nearest_observation",
    "refit_config",
]

Refit = Literal["weights", "weights+assignment", "weights+prototypes", "none"]
#: what a refit may train after an edit: W; W and the slot assignment; W and the prototypes
#: the edit left free (then projected onto real training states); nothing
REFITS: tuple[str, ...] = ("weights", "weights+assignment", "weights+prototypes", "none")
DEFAULT_REFIT: Refit = "weights"
#: the refit's epochs: on LunarLander's demo-sized dataset a W refit settles within them
DEFAULT_REFIT_EPOCHS = 10
#: a ``"weights+prototypes"`` refit's: as many again, in which the prototypes move first
PROTOTYPE_REFIT_EPOCHS = 2 * DEFAULT_REFIT_EPOCHS
#: rows per pass when searching the dataset's observations (bounded memory for any size)
CHUNK = 16384


@dataclass
class EditResult:
    """What :func:`edit_student` did.

    Attributes:
        student: the edited copy (the original is left as it was).
        edits: the head's edits (``dropped``, ``pinned`` {prototype: row}, ``fixed``
            {"action:slot": prototype}) and, for ``pin_nearest``, each prototype's chosen row
            and that row's squared distance to the observation given.
        refit: what was refitted (one of :data:`REFITS`), over ``epochs`` epochs.
        held_out: the held-out fidelity (``val_accuracy`` or ``val_mse``, ``val_fidelity``)
            of the ``original``, of the ``edited`` student before its refit and of the
            ``refitted`` one (the same as ``edited`` without a refit).
        changed: ``slots`` whose prototype changed (``"action:slot": [before, after]``),
            ``decisions_changed`` (discrete: the share of the dataset's states where the
            greedy action differs from the original's; continuous: the mean |Δ action|) and
            ``weight_change`` (the largest |Δ W|).
        history: the refit's epochs (the distiller's history rows).
        seconds: wall time of the edit and refit.
    """

    student: StudentPolicy
    edits: dict
    refit: str
    epochs: int
    held_out: dict
    changed: dict
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        """Everything but the student, as JSON values (what ``edit.json`` holds)."""
        history = [{"epoch": r["epoch"], "loss": r["loss"], **_val(r)} for r in self.history]
        return {
            "edits": self.edits,
            "refit": self.refit,
            "epochs": self.epochs,
            "held_out": self.held_out,
            "changed": self.changed,
            "history": history,
            "seconds": self.seconds,
        }


def _val(row: dict) -> dict:
    return {k: v for k, v in row.items() if k.startswith("val_")}


def refit_config(config: DistillConfig | None, epochs: int, seed: int, refit: Refit = DEFAULT_REFIT) -> DistillConfig:
    """The settings of an edit's refit: ``config``'s (lr, batch size, held-out fraction;
    default :class:`DistillConfig`) for ``epochs`` epochs that are all frozen (prototypes and φ
    fixed, no push), seeded by ``seed``, the Gumbel scale at its maximum from the first epoch
    (the assignment starts where it is), no collapse guard and no fidelity gate. With
    ``refit="weights+prototypes"`` only the second half of the epochs is frozen: in the first
    the prototypes move, and they are pushed onto their nearest training states before it.

    Examples:
        >>> cfg = refit_config(None, epochs=5, seed=0)
        >>> cfg.freeze_last, cfg.gumbel(0)[0], cfg.gate.enabled
        (5, 1000.0, False)
        >>> refit_config(None, epochs=20, seed=0, refit="weights+prototypes").freeze_last
        10
    """
    cfg = config or DistillConfig()
    return dataclasses.replace(
        cfg,
        epochs=epochs,
        freeze_last=epochs // 2 if refit == "weights+prototypes" else epochs,
        seed=seed,
        collapse_guard=False,
        gumbel=dataclasses.replace(cfg.gumbel, warmup=0),
        gate=dataclasses.replace(cfg.gate, enabled=False),
    )


def _prototype_head(student: StudentPolicy) -> PrototypeHead:
    head = student.head if isinstance(student, StudentPolicy) else None
    if not isinstance(head, PrototypeHead):
        raise EditError(
            f"a {type(student).__name__} has no prototypes to edit: edit a SharedPWNet (or a PW-Net baseline), "
            "e.g. the student.pt of `protopool distill`."
        )
    return head


def _check_dataset(student: StudentPolicy, dataset: TeacherDataset) -> None:
    """The dataset is the student's: its teacher's latents and actions, and (when the student
    records it) the very dataset it was distilled from."""
    try:
        check_fits(student, dataset)
    except ValueError as err:
        raise EditError(
            f"{str(err).rstrip('.')}; it is a dataset of another teacher: pass the dataset the student was distilled "
            "from."
        ) from err
    fingerprint = dataset_fingerprint(dataset)
    if student.trained_on is not None and student.trained_on != fingerprint:
        raise EditError(
            f"the student was distilled from another dataset than {dataset.path} (fingerprints {student.trained_on} "
            f"and {fingerprint}): pass the dataset it was trained on."
        )


def _observation_key(student: StudentPolicy) -> NestedKey:
    in_keys = list(student.encoder.in_keys)
    if len(in_keys) != 1:
        raise EditError(
            f"pin_nearest compares one observation, and this teacher reads {in_keys}: pin by dataset row (pin=) "
            "instead."
        )
    return in_keys[0]


@torch.no_grad()
def nearest_observation(
    dataset: TeacherDataset, observation: torch.Tensor, key: NestedKey, chunk_size: int = CHUNK
) -> tuple[int, float]:
    """``(row, squared distance)`` of the dataset state whose observation ``key`` is nearest
    ``observation`` (L2 over its flattened values; ties: the lowest row). Streams the dataset in
    chunks of ``chunk_size`` rows (memory: one chunk of observations).

    Examples:
        >>> obs = dataset.rows([5], ["observation"])["observation"][0]
        >>> nearest_observation(dataset, obs, "observation")
        (5, 0.0)
    """
    target = torch.as_tensor(observation, dtype=torch.float32).reshape(1, -1)
    best, row = float("inf"), -1
    for start, chunk in dataset.iter_chunks(chunk_size, keys=[key]):
        states = chunk.get(key).reshape(len(chunk), -1).float()
        if states.shape[1] != target.shape[1]:
            raise EditError(
                f"the observation has {target.shape[1]} values, the dataset's {states.shape[1]} (shape "
                f"{tuple(chunk.get(key).shape[1:])}): give one observation of the student's env."
            )
        value, index = (states - target).pow(2).sum(1).min(0)
        if float(value) < best:
            best, row = float(value), start + int(index)
    return row, best


def _check_row(dataset: TeacherDataset, row: int, prototype: int) -> int:
    if isinstance(row, bool) or not 0 <= int(row) < len(dataset):
        raise EditError(
            f"pin: prototype {prototype} to row {row!r}, which is not in the dataset: give a row in "
            f"[0, {len(dataset)})."
        )
    return int(row)


def _apply_edits(
    student: StudentPolicy,
    dataset: TeacherDataset,
    drop: Sequence[int],
    pin: Mapping[int, int],
    pin_nearest: Mapping[int, torch.Tensor],
    fix: Mapping[tuple[int, int], int],
) -> dict:
    """Drop, then pin, then fix, on ``student``'s head; returns the ``pin_nearest`` rows found."""
    head = student.head
    head.drop(list(drop))
    for prototype, row in pin.items():
        row = _check_row(dataset, row, prototype)
        head.pin(prototype, dataset.latents([row])[0], row)
    nearest = {}
    if pin_nearest:
        key = _observation_key(student)
        for prototype, observation in pin_nearest.items():
            row, sq_distance = nearest_observation(dataset, observation, key)
            head.pin(prototype, dataset.latents([row])[0], row)
            nearest[int(prototype)] = {"row": row, "observation_sq_distance": sq_distance}
    for slot, prototype in fix.items():
        action, k = _slot_pair(slot)
        head.fix_slot(action, k, prototype)
    return nearest


def _slot_pair(slot: tuple[int, int]) -> tuple[int, int]:
    try:
        action, k = slot
    except (TypeError, ValueError):
        raise EditError(f"fix: {slot!r} is not a slot: give (action, slot) pairs, e.g. fix={{(1, 0): 4}}.") from None
    return action, k


def _check_refit(head: PrototypeHead, refit: str, epochs: int) -> None:
    if refit not in REFITS:
        raise EditError(f"refit={refit!r}: refit one of {', '.join(REFITS)}.")
    if refit != "none" and epochs < 1:
        raise EditError(f"a refit of {epochs} epochs trains nothing: give epochs >= 1, or refit='none'.")
    if refit == "weights+prototypes" and epochs < 2:
        raise EditError("refit='weights+prototypes' moves the prototypes for half its epochs: give epochs >= 2.")
    if refit != "none" and not isinstance(head.weight, nn.Parameter):
        raise EditError("this student's W is fixed (PW-Net's W'): there is nothing to refit, use refit='none'.")
    if refit == "weights+assignment" and head.assignment_logits is None:
        raise EditError("this student's slot assignment is fixed (the PW-Net family): use refit='weights'.")


def _refit(
    student: StudentPolicy, dataset: TeacherDataset, config: DistillConfig, refit: str, split: tuple
) -> list[dict]:
    """Train W (and with ``"weights+assignment"`` the assignment logits, with
    ``"weights+prototypes"`` the prototypes not dropped or pinned, until their push) of
    ``student`` on the split's training rows; φ stays frozen."""
    head = student.head
    logits = head.assignment_logits
    own_fixed = head.fixed_slots.clone()
    hold_slots = refit != "weights+assignment" and logits is not None
    if hold_slots:  # every slot held where it is, so training sees the acting assignment
        for (action, slot), prototype in _slots(head.assigned_prototypes()):
            head.fix_slot(action, slot, prototype)
        logits.requires_grad_(False)  # no gradient, and so no weight decay, moves them
    try:
        distiller = Distiller(student, dataset, config, logger=None, progress=False, split=split, warm_start=True)
        return distiller.fit()
    finally:
        if hold_slots:
            logits.requires_grad_(True)
            for (action, slot), prototype in _slots(own_fixed):
                head.fix_slot(action, slot, prototype)


def _slots(table: torch.Tensor) -> list[tuple[tuple[int, int], int]]:
    """``((action, slot), value)`` for every slot of an [N, K] table."""
    return [((n, k), int(v)) for n, row in enumerate(table.tolist()) for k, v in enumerate(row)]


@torch.no_grad()
def _changes(original: StudentPolicy, edited: StudentPolicy, dataset: TeacherDataset) -> dict:
    """What the edit changed: the slots' prototypes, the decisions on the dataset, W."""
    before, after = original.head.assigned_prototypes().cpu(), edited.head.assigned_prototypes().cpu()
    slots = {f"{n}:{k}": [b, a] for ((n, k), b), (_, a) in zip(_slots(before), _slots(after), strict=True) if a != b}
    differ, count = 0.0, 0
    for _, chunk in dataset.iter_chunks(4096, keys=[dataset.latent_key]):
        a, b = (_actions(s, chunk) for s in (original, edited))
        differ += float((a != b).sum()) if dataset.discrete else float((a - b).abs().mean(-1).sum())
        count += len(chunk)
    weight = (edited.head.weight.cpu() - original.head.weight.cpu()).abs().max()
    return {"slots": slots, "decisions_changed": differ / count, "weight_change": float(weight)}


def _actions(student: StudentPolicy, chunk: TensorDictBase) -> torch.Tensor:
    action = greedy_actions(student, chunk.to(module_device(student.head)))
    return action_index(action) if student.discrete else action.float()


def edit_student(
    student: StudentPolicy,
    dataset: TeacherDataset,
    *,
    drop: Sequence[int] = (),
    pin: Mapping[int, int] | None = None,
    pin_nearest: Mapping[int, torch.Tensor] | None = None,
    fix: Mapping[tuple[int, int], int] | None = None,
    refit: Refit = DEFAULT_REFIT,
    epochs: int | None = None,
    config: DistillConfig | None = None,
    seed: int = 0,
) -> EditResult:
    """Edit a copy of ``student`` and refit what the edit leaves free.

    The edits (:class:`~torchrl_protopool.modules.PrototypeHead`'s ``drop``, ``pin`` and
    ``fix_slot``) are made in that order; then, unless ``refit="none"``, a
    :class:`~torchrl_protopool.Distiller` started from the edited weights (``warm_start``)
    trains W (``"weights"``: every slot held on its prototype meanwhile) or W and the slot
    assignment (``"weights+assignment"``: fixed slots stay fixed) on the training rows of
    ``dataset``, with the prototypes and φ frozen, or W and the prototypes the edits leave
    free (``"weights+prototypes"``: the slots held; for the first half of the epochs, then
    pushed onto their nearest training states, so that they stay real states, and W alone
    after), which recovers from a drop that W alone cannot make up for; it keeps its most
    faithful epoch on the held-out episodes. The held-out split is the distiller's for ``seed`` and the config's
    ``val_fraction``: with the seed the student was distilled with, its own held-out episodes.

    Args:
        student: a trained prototype student (Shared-PW-Net or a PW-Net baseline); not changed.
        dataset: the teacher dataset it was distilled from.

    Keyword Args:
        drop: prototypes to drop.
        pin: ``{prototype: dataset row}``: the prototype is held at that state's latent.
        pin_nearest: ``{prototype: observation}``: held at the latent of the dataset state whose
            observation is nearest this one (:func:`nearest_observation`).
        fix: ``{(action, slot): prototype}``: the slot holds that prototype.
        refit: one of :data:`REFITS`.
        epochs: the refit's epochs (default :data:`DEFAULT_REFIT_EPOCHS`, or
            :data:`PROTOTYPE_REFIT_EPOCHS` with ``refit="weights+prototypes"``).
        config: the refit's lr, batch size and held-out fraction (see :func:`refit_config`).
        seed: the refit's seed (its batches, and the held-out split).

    Returns:
        An :class:`EditResult`: the edited student and what changed.

    Raises:
        EditError: an index outside the pool, the dataset or the slots, every prototype
            dropped, a student without prototypes, a dataset it was not distilled from.

    Examples:
        >>> trained = Distiller(student, dataset, DistillConfig(epochs=3, freeze_last=1), logger=None,
        ...                     progress=False)
        >>> _ = trained.fit()
        >>> result = edit_student(student, dataset, drop=[3], epochs=2)
        >>> result.edits["dropped"], 3 in result.student.head.assigned_prototypes()
        ([3], False)
        >>> sorted(result.held_out)
        ['edited', 'original', 'refitted']
    """
    start = time.perf_counter()
    if epochs is None:
        epochs = PROTOTYPE_REFIT_EPOCHS if refit == "weights+prototypes" else DEFAULT_REFIT_EPOCHS
    _check_refit(_prototype_head(student), refit, epochs)
    _check_dataset(student, dataset)
    # the copy shares the teacher's frozen encoder: only the head is edited
    edited = copy.deepcopy(student, memo={id(student.encoder): student.encoder})
    nearest = _apply_edits(edited, dataset, drop, pin or {}, pin_nearest or {}, fix or {})
    cfg = refit_config(config, epochs, seed, refit)
    split = episode_split(dataset, cfg.val_fraction, derive(cfg.seed, "split"))
    held_out = HeldOut(dataset, split[1], module_device(student.head))
    fidelity = {"original": held_out.fidelity(student), "edited": held_out.fidelity(edited)}
    history = _refit(edited, dataset, cfg, refit, split) if refit != "none" else []
    edited.eval()
    fidelity["refitted"] = held_out.fidelity(edited)
    edits = {**edited.head.edits(), "pin_nearest": nearest}
    changed = _changes(student, edited, dataset)
    return EditResult(
        edited, edits, refit, epochs if refit != "none" else 0, fidelity, changed, history, time.perf_counter() - start
    )


def from_states(
    teacher: Teacher, dataset: TeacherDataset, indices: Sequence[int], num_slots: int | None = None, **kwargs
) -> SharedPWNet:
    """A Shared-PW-Net whose prototypes are the states at dataset rows ``indices``, pinned
    there (:meth:`~torchrl_protopool.SharedPWNet.from_latents`): train it with a
    :class:`~torchrl_protopool.Distiller` as any student, and its prototypes stay on those states.

    Args:
        teacher: the dataset's teacher.
        dataset: its dataset.
        indices: one row per prototype.
        num_slots: K, slots per action (default 2).
        kwargs: as :class:`~torchrl_protopool.SharedPWNet`'s.

    Examples:
        >>> chosen = from_states(teacher, dataset, [3, 30, 60, 90, 120, 150])
        >>> chosen.head.num_prototypes, chosen.head.prototype_index.tolist()
        (6, [3, 30, 60, 90, 120, 150])
    """
    rows = [_check_row(dataset, i, m) for m, i in enumerate(indices)]
    if not rows:
        raise EditError("from_states: no rows given: give one dataset row per prototype.")
    student = SharedPWNet.from_latents(teacher, dataset.latents(rows), rows, num_slots, **kwargs)
    try:
        check_fits(student, dataset)
    except ValueError as err:
        raise EditError(f"{str(err).rstrip('.')}; pass a dataset of this teacher.") from err
    return student
