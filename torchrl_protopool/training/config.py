"""The distillation's settings, and what a resumed run may change of them."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Literal

from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.objectives.distillation import Distill
from torchrl_protopool.training.gate import FidelityGate
from torchrl_protopool.training.schedules import GumbelSchedule, PushSchedule

__all__ = [
    "ADDED_SETTINGS",
    "RESUMABLE_CHANGES",
    "DistillConfig",
    "changed_settings",
    "check_fits",
    "dataset_fingerprint",
]

#: the settings a resumed run may change: more epochs continue the same run
RESUMABLE_CHANGES = ("epochs", "gate")
#: settings that checkpoints written before they existed do not record, and the value those runs had
ADDED_SETTINGS = {"collapse_guard": False}


@dataclass
class DistillConfig:
    """Training hyperparameters; defaults are the reference's (Pong: lr_gamma 0.97).

    ``freeze_last`` epochs at the end train only the slot assignment and W (prototypes and
    φ frozen); the kept model is the epoch most faithful to the teacher on the held-out
    episodes (``val_fraction`` of them, whole episodes; accuracy, or MSE for continuous
    teachers) among the epochs after the last push and in that frozen phase (so its
    prototypes are real training states); with ``val_fraction=0``, the lowest-train-loss one.
    The total loss can fall while the distillation term rises, which is why it is not the
    criterion when there is a held-out set.
    ``push`` is when prototypes are pushed onto real states (:class:`PushSchedule`).
    ``collapse_guard``: after each push, when some slots hold the same prototype while other
    prototypes are held by none (:func:`~torchrl_protopool.training.assignment_collapse`),
    re-seed those unused prototypes on the training states the student fits worst and point
    the duplicate slots at them (:func:`~torchrl_protopool.training.reseed_collapsed`;
    the history's ``reseeded`` counts them per epoch; the benchmarks page measures what it changes).

    Examples:
        >>> DistillConfig(epochs=30).to_dict()["push"]
        {'start': 10, 'every': 2, 'stop': None, 'final_only': False}
    """

    epochs: int = 100
    batch_size: int = 32
    lr: float = 0.01
    weight_decay: float = 1e-8
    lr_gamma: float = 0.97
    freeze_last: int = 20
    init: Literal["kmeans", "random"] = "kmeans"
    # with k-means init, start each slot on the prototype made for it (see align_assignment;
    # the reference starts from random logits)
    align_assignment: bool = True
    distill: Distill | None = None  # "ce" / "kl" (discrete), "mse" (continuous); None: ce / mse
    # the loss's cluster / separation coefficients; None: DEFAULT_CLUSTER_COEFFS for the kind of student
    cluster_coeff: float | None = None
    separation_coeff: float | None = None
    seed: int = 0
    # whole episodes held out (seeded by ``seed``) to measure fidelity and choose the kept epoch
    val_fraction: float = 0.1
    gumbel: GumbelSchedule = field(default_factory=GumbelSchedule)
    push: PushSchedule = field(default_factory=PushSchedule)
    # at each push, repair an assignment collapse (slots sharing prototypes while others are unused)
    collapse_guard: bool = True
    # after fit, the held-out fidelity against an MLP head's on the same latents (a warning)
    gate: FidelityGate = field(default_factory=FidelityGate)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DistillConfig:
        d = dict(d)
        d["gumbel"] = GumbelSchedule(**d.get("gumbel", {}))
        d["push"] = PushSchedule(**d.get("push", {}))
        d["gate"] = FidelityGate(**d.get("gate", {}))
        return cls(**d)


def dataset_fingerprint(dataset: TeacherDataset) -> str:
    """A short digest of what identifies a dataset (its size, keys, teacher returns and
    collection settings, from ``meta.json``): two collections differ in it."""
    meta = {k: v for k, v in dataset.meta.items() if k not in ("capacity", "files", "format")}
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _lookup(config: dict, dotted: str):
    for part in dotted.split("."):
        config = config.get(part, {}) if isinstance(config, dict) else None
    return config


def changed_settings(saved: dict, ours: dict) -> str:
    """What differs between a checkpoint's settings and a run's (``"key: old → new; ..."``,
    empty when a resume may go on): everything but :data:`RESUMABLE_CHANGES`."""
    changed = [k for k in ("student", "seeds", "dataset", "loss") if k in saved and saved[k] != ours[k]]
    old, new = saved.get("distill", {}), ours["distill"]
    changed += [
        f"distill.{k}"
        for k in sorted(set(old) | set(new))
        if k not in RESUMABLE_CHANGES and old.get(k, ADDED_SETTINGS.get(k)) != new.get(k)
    ]
    return "; ".join(f"{k}: {_lookup(saved, k)!r} → {_lookup(ours, k)!r}" for k in changed)


def check_fits(student: StudentPolicy, dataset: TeacherDataset) -> None:
    """The dataset's latents and actions are the ones the student was built for."""
    if dataset.meta["latent_dim"] != student.head.latent_dim:
        raise ValueError(
            f"the dataset's latents have size {dataset.meta['latent_dim']} but the student expects "
            f"{student.head.latent_dim}: collect the dataset with the student's teacher."
        )
    if dataset.discrete != student.discrete or dataset.meta["num_actions"] != student.head.num_actions:
        raise ValueError(
            f"the dataset holds {dataset.meta['num_actions']} {'discrete' if dataset.discrete else 'continuous'} "
            f"actions, the student {student.head.num_actions} {'discrete' if student.discrete else 'continuous'}."
        )
