"""The fidelity gate: is a distilled student far less faithful than it could be?

A prototype student is judged against a reference that costs seconds: an MLP head (two
hidden layers of 50, the BC-MLP baseline's) trained on the same frozen latents and the same
training episodes, scored on the same held-out episodes. A student far below it gets a
:class:`LowFidelityWarning` that says how far and what to change.

The gate warns when the student's error is more than 5× the reference's *and* the gap is
material: more than 0.05 of accuracy (discrete), or more than 0.01 of MSE per action
dimension (continuous); the design notes say which failure set these thresholds. It is the
fast first filter: where an env is at hand, :class:`ClosedLoopGate` judges what the student
does there (its return, and its fidelity on the states it visits).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from torchrl_protopool.data.episodes import agreement, mean_se, merge_episodes
from torchrl_protopool.modules.baselines import MLPHead
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import action_index
from torchrl_protopool.seeding import derive

__all__ = ["ClosedLoopGate", "FidelityGate", "LowFidelityWarning", "reference_fidelity"]


class LowFidelityWarning(UserWarning):
    """A student is far less faithful to its teacher than an MLP head on the same latents."""


def _error(discrete: bool, output: torch.Tensor, label: torch.Tensor) -> float:
    """1 − accuracy (discrete: ``output`` holds logits) or MSE per step and dimension."""
    total, count = agreement(discrete, label, output)
    return 1 - total / count if discrete else total / count


def reference_fidelity(
    student: StudentPolicy,
    train: tuple[torch.Tensor, torch.Tensor],
    val: tuple[torch.Tensor, torch.Tensor],
    epochs: int = 30,
    batch_size: int = 64,
    lr: float = 3e-3,
) -> float:
    """Held-out error (see :func:`_error`) of an MLP head trained on ``train`` = (latents,
    labels) for ``epochs``, scored on ``val``; continuous outputs are clamped to the
    student's action bounds, as the student's are. Seed torch before calling it."""
    head = student.head
    activations = getattr(head, "activations", ["identity"] * head.num_actions)
    mlp = MLPHead(head.latent_dim, head.num_actions, [50, 50], activations)
    opt = torch.optim.Adam(mlp.parameters(), lr=lr)
    latents, labels = train
    target = action_index(labels) if student.discrete else labels.float()
    steps = epochs * -(-len(latents) // batch_size)
    # the rate decays linearly to 0: at a constant rate the last step's noise decided the
    # reference (lunarlander-ac, held-out error 0.040 after 10 and 60 epochs, 0.014 after 30)
    decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0 - step / steps)
    for _ in range(epochs):
        for idx in torch.randperm(len(latents)).split(batch_size):
            out = mlp(latents[idx].float())
            loss = F.cross_entropy(out, target[idx]) if student.discrete else F.mse_loss(out, target[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            decay.step()
    with torch.no_grad():
        out = mlp(val[0].float())
        if not student.discrete:
            spec = student.action_spec.space
            out = torch.maximum(torch.minimum(out, spec.high), spec.low)
    return _error(student.discrete, out, val[1])


@dataclass(frozen=True)
class FidelityGate:
    """When a student's held-out error counts as far worse than the reference's: more than
    ``ratio`` times it and more than ``accuracy_gap`` (discrete) / ``mse_gap`` (continuous)
    above it. ``enabled=False`` skips the reference."""

    ratio: float = 5.0
    accuracy_gap: float = 0.05
    mse_gap: float = 0.01
    # the reference's epochs: with its rate decayed to 0, lunarlander-ac's held-out error was
    # 0.031 after 10 epochs (below the students'), 0.016 after 30 (8.5 s for 13,800 states), 0.009 after 60
    epochs: int = 30
    enabled: bool = True
    # False: report only (the workflow does so where it judges the student in the env instead)
    warn_offline: bool = True

    def bound(self, discrete: bool, reference_error: float) -> float:
        """The largest held-out error (1 − accuracy, or MSE) that passes against ``reference_error``:
        ``max(ratio × it, it + gap)``."""
        gap = self.accuracy_gap if discrete else self.mse_gap
        return max(self.ratio * reference_error, reference_error + gap)

    def judge(self, discrete: bool, student_error: float, reference_error: float) -> dict:
        """A report: both errors, ``passed``, and the message a failing student gets."""
        failed = student_error > self.bound(discrete, reference_error)
        what = "accuracy" if discrete else "MSE"
        shown = (1 - student_error, 1 - reference_error) if discrete else (student_error, reference_error)
        report = {
            "metric": what,
            "student": shown[0],
            "reference": shown[1],
            "reference_model": "MLP head (50, 50) on the same latents",
            "passed": not failed,
        }
        if failed:
            report["message"] = (
                f"the student's held-out {what} is {shown[0]:.4g} against {shown[1]:.4g} for an MLP head on the "
                "same latents: it is far less faithful than it could be. Give it more prototypes or slots "
                "(SharedPWNet(teacher, num_prototypes, num_slots)), let the size search pick them (--size auto, "
                "PoolSizeSearch), or follow it with online rounds (--online)."
            )
        return report

    def warn(self, report: dict) -> None:
        if not report["passed"] and self.warn_offline:
            warnings.warn(LowFidelityWarning(report["message"]), stacklevel=3)


@dataclass(frozen=True)
class ClosedLoopGate:
    """When a student falls short of its teacher *in the env*, on either of two counts:

    - **return**: its shortfall ``(teacher − student) / |teacher|`` above the ``1 − ratio``
      allowed. The ``verdict`` is ``"short"`` when it is above even after ``z`` standard errors
      are taken off, ``"within"`` when it is below even after they are added, else
      ``"inconclusive"``: the episodes cannot tell, and the point estimate decides.
      :meth:`judge_in_env` then plays more episodes (doubling, up to ``max_episodes``) before
      it decides: a student passed because ten episodes were too noisy to tell returned 0.43
      of its teacher on the next ten (docs/benchmarks.md). Where both played the same seeded
      episodes (the ``returns`` lists of :func:`~torchrl_protopool.evaluate`), the error is
      the paired one, of the per-episode differences: the start states' luck cancels.
    - **drift** (continuous actions): on its own states (the teacher labelling them, what
      DAgger bounds) its MSE is far above its MSE on the teacher's, by ``drift``'s bound (a
      :class:`FidelityGate`: more than 5× and by more than 0.01 per dimension). A student can
      return as much as its teacher on a few lucky episodes while it wanders off the states it
      was trained on; compounding errors then lose the return on the next ones. Discrete
      students are not judged so: their disagreements on their own states gather where the
      teacher's choice hardly matters (a landed lander idling, where the teacher's argmax is a
      near tie), and did not predict the return in the teacher matrix (docs/benchmarks.md).

    Held-out error does not predict the return well: this judges what the student does. The
    workflow applies it to the evaluation episodes (teacher and student on the same seeds).

    Examples:
        >>> gate = ClosedLoopGate()
        >>> gate.judge({"return_mean": 200.0, "return_se": 5.0, "episodes": 10},
        ...            {"return_mean": 150.0, "return_se": 5.0, "episodes": 10})["passed"]
        False
        >>> noisy = gate.judge({"return_mean": 200.0, "return_se": 5.0, "episodes": 10},
        ...                    {"return_mean": 190.0, "return_se": 40.0, "episodes": 10})  # 5% ± 20% short
        >>> noisy["verdict"], noisy["passed"]  # judge_in_env would play more episodes first
        ('inconclusive', True)
        >>> drifting = {"return_mean": 200.0, "return_se": 5.0, "episodes": 10, "fidelity": {"mse": 0.14}}
        >>> gate.judge({"return_mean": 200.0, "return_se": 5.0, "episodes": 10}, drifting, offline_error=0.003)["drift"]
        True
    """

    ratio: float = 0.9
    z: float = 2.0
    drift: FidelityGate | None = FidelityGate()
    #: the most episodes :meth:`judge_in_env` plays to resolve an inconclusive verdict
    max_episodes: int = 40

    @staticmethod
    def batch_seed(seed: int, batch: int) -> int:
        """The env seed of a run seeded ``seed`` for :meth:`judge_in_env`'s ``batch``: the run's
        evaluation episodes first, then a stream of their own."""
        return derive(seed, "evaluation_more", batch) if batch else derive(seed, "evaluation")

    def judge_in_env(
        self, play: Callable[[int, int], tuple[dict, dict]], episodes: int, offline_error: float | None = None
    ) -> tuple[dict, dict, dict]:
        """Judge a student on ``episodes`` episodes, and on more while they cannot tell: while
        the ``verdict`` is ``"inconclusive"``, the episodes double, up to ``max_episodes``.

        Args:
            play: ``play(n, batch)`` plays ``n`` episodes of the teacher and of the student
                on the same seeds, fresh for each ``batch`` (0, 1, …; :meth:`batch_seed`), and returns both
                :func:`~torchrl_protopool.evaluation.run_episodes` results.
            episodes: the episodes of batch 0.
            offline_error: as :meth:`judge`'s.

        Returns:
            The teacher's and the student's results over every episode played, and the report.
        """
        teacher, student = play(episodes, 0)
        report, batch = self.judge(teacher, student, offline_error), 0
        while report["verdict"] == "inconclusive" and student["episodes"] < self.max_episodes:
            batch += 1
            more = play(min(student["episodes"], self.max_episodes - student["episodes"]), batch)
            teacher, student = merge_episodes(teacher, more[0]), merge_episodes(student, more[1])
            report = self.judge(teacher, student, offline_error)
        return teacher, student, report

    def judge(self, teacher: dict, student: dict, offline_error: float | None = None) -> dict:
        """A report from two :func:`~torchrl_protopool.evaluate` results: both returns, the
        shortfall and its standard error, the drift (with ``offline_error``, the student's error
        on the teacher's states, or its ``fidelity["dataset_*"]``), ``passed``, and the message
        a failing student gets."""
        t, s = teacher["return_mean"], student["return_mean"]
        scale = max(abs(t), 1e-8)
        shortfall, se = (t - s) / scale, _shortfall_se(teacher, student, scale)
        report = {"teacher_return": t, "student_return": s, "shortfall": shortfall, "shortfall_se": se}
        report["episodes"] = student["episodes"]
        allowed = 1 - self.ratio
        noise = math.inf if se is None else self.z * se  # one episode: no error known
        low, high = shortfall - noise, shortfall + noise
        report["verdict"] = "short" if low > allowed else "within" if high <= allowed else "inconclusive"
        reasons = [self._short_message(report)] if shortfall > allowed else []
        if "fidelity" in student:  # agreement on the student's own states
            report["on_policy_fidelity"] = student["fidelity"]
            drift = self._drift(student["fidelity"], offline_error)
            if drift is not None:
                report.update(drift)
                reasons += [drift["drift_message"]] if drift["drift"] else []
        report["passed"] = not reasons
        if reasons:
            report["message"] = " ".join(reasons) + (
                " Let the size search pick its pool (--size auto, PoolSizeSearch), give it more prototypes or "
                "slots, or follow it with online rounds (--online), which train on the states it visits."
            )
        return report

    def _short_message(self, report: dict) -> str:
        return (
            f"in the env the student returned {report['student_return']:.4g} against the teacher's "
            f"{report['teacher_return']:.4g} over {report['episodes']} episodes: {report['shortfall']:.0%} short "
            f"({_plus_minus(report['shortfall_se'])}), beyond the {1 - self.ratio:.0%} allowed"
            + (", though too noisy to be sure." if report["verdict"] == "inconclusive" else ".")
        )

    def _drift(self, fidelity: dict, offline_error: float | None) -> dict | None:
        """The drift verdict from a continuous student's MSE on its own states; ``None`` for a
        discrete student, when the drift test is off, or when either error is unknown."""
        offline_error = fidelity.get("dataset_mse") if offline_error is None else offline_error
        if self.drift is None or "mse" not in fidelity or offline_error is None:
            return None
        own = fidelity["mse"]
        message = (
            f"on the states it visits the student's MSE to the teacher's labels is {own:.3g}, against "
            f"{offline_error:.3g} on the teacher's own states: it drifts off the states it was trained on."
        )
        drifted = own > self.drift.bound(False, offline_error)
        return {"drift": drifted, "on_policy_error": own, "offline_error": offline_error, "drift_message": message}

    def warn(self, report: dict) -> None:
        if not report["passed"]:
            warnings.warn(LowFidelityWarning(report["message"]), stacklevel=3)


def _shortfall_se(teacher: dict, student: dict, scale: float) -> float | None:
    """The shortfall's standard error: paired over the same seeded episodes where both have
    their ``returns`` in the same order, else from the two standard errors; ``None`` where
    one episode leaves it unknown."""
    ours, theirs = teacher.get("returns") or [], student.get("returns") or []
    if len(ours) >= 2 and len(ours) == len(theirs):
        return mean_se([(t - s) / scale for t, s in zip(ours, theirs, strict=True)])[1]
    if teacher["return_se"] is None or student["return_se"] is None:
        return None
    return math.hypot(teacher["return_se"], student["return_se"]) / scale


def _plus_minus(se: float | None) -> str:
    return "standard error unknown: one episode" if se is None else f"± {se:.0%}"
