"""The held-out episodes of a run: a student's fidelity on them, acting as a policy does, and
the fidelity gate's reference on them."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import agreement
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training.gate import FidelityGate, reference_fidelity

__all__ = ["HeldOut", "greedy_actions"]

#: the reference trains on at most this many training states: it must cost seconds, not an epoch
REFERENCE_STATES = 50_000


def greedy_actions(student: StudentPolicy, states: TensorDictBase) -> torch.Tensor:
    """The student's actions on ``states`` (holding its latents) as it acts as a policy: eval
    mode (hard assignment, no Gumbel noise), deterministic; on the CPU. Its mode is restored."""
    was_training = student.training
    student.eval()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = student.act_from_latent(states).get(keys.ACTION).cpu()
    student.train(was_training)
    return action


class HeldOut:
    """The latents and labels of a dataset's held-out ``rows`` (read once; the latents moved
    to ``device``, where validation runs every epoch); empty when there are no rows."""

    def __init__(self, dataset: TeacherDataset, rows: torch.Tensor, device: torch.device) -> None:
        self.dataset = dataset
        self.rows = dataset.rows(rows, [dataset.latent_key, dataset.label_key]) if len(rows) else None
        self.states = self.rows.select(dataset.latent_key).to(device) if self.rows is not None else None

    def __bool__(self) -> bool:
        return self.rows is not None

    @torch.no_grad()
    def fidelity(self, student: StudentPolicy) -> dict[str, float]:
        """``val_accuracy`` (discrete) or ``val_mse`` (continuous, per step and action
        dimension), and ``val_fidelity`` (higher is better); empty without rows."""
        if self.rows is None:
            return {}
        action = greedy_actions(student, self.states.clone())
        total, count = agreement(student.discrete, self.rows.get(self.dataset.label_key), action)
        if student.discrete:
            return {"val_accuracy": total / count, "val_fidelity": total / count}
        return {"val_mse": total / count, "val_fidelity": -total / count}

    def reference_error(self, student: StudentPolicy, train_rows: torch.Tensor, seed: int, epochs: int) -> float:
        """The held-out error of an MLP head (:func:`~torchrl_protopool.training.gate.reference_fidelity`)
        trained for ``epochs`` on at most :data:`REFERENCE_STATES` of ``train_rows``, seeded
        by ``seed`` on a random stream of its own."""
        key = (self.dataset.latent_key, self.dataset.label_key)
        with isolated_rng(seed):
            rows = train_rows[torch.randperm(len(train_rows))[:REFERENCE_STATES]].sort().values
            train = self.dataset.rows(rows, list(key))
            return reference_fidelity(
                student,
                (train.get(key[0]), train.get(key[1])),
                (self.rows.get(key[0]), self.rows.get(key[1])),
                epochs=epochs,
            )

    def judge(self, gate: FidelityGate, student: StudentPolicy, reference: float) -> dict:
        """The fidelity gate's report on ``student`` against the ``reference`` error, with its
        :class:`~torchrl_protopool.training.LowFidelityWarning` when far below it."""
        fidelity = self.fidelity(student)["val_fidelity"]
        report = gate.judge(student.discrete, 1 - fidelity if student.discrete else -fidelity, reference)
        gate.warn(report)
        return report
