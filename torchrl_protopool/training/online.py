"""Online distillation (DAgger): the student drives a Collector, the teacher labels.

Behaviour cloning only sees the states the teacher visits; once the student drifts it meets
states it never saw. After the offline epochs, each round collects frames with a
``Collector`` whose policy executes the student's action, or the teacher's with probability
β (decaying per round), labels every visited state with the teacher, appends the states to
the same replay buffer (``source`` = round + 1; the teacher's episodes are 0) and trains a
few more epochs; prototypes are still pushed onto stored (real) states only.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import run_episodes
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training.distiller import DistillConfig, Distiller
from torchrl_protopool.training.push import push_prototypes

__all__ = ["MixturePolicy", "OnlineConfig", "OnlineDistiller"]


@dataclass
class OnlineConfig:
    """DAgger rounds after the offline epochs.

    Round r executes the teacher's action with probability ``beta · beta_decay**r``
    (``beta=1``: the teacher drives, i.e. more offline data), collects ``frames_per_round``
    states, then trains ``epochs_per_round`` epochs with everything free, projects the
    prototypes, and trains one more epoch with them frozen (assignment and W only); then
    ``eval_episodes`` episodes (0: none) measure the student's return and its agreement with
    the teacher on its own states.

    ``keep``: the student :meth:`OnlineDistiller.fit` leaves in the policy. ``"retrain"``
    (the default): after the rounds, a fresh student (re-initialised from the seed, k-means on
    the aggregate) trains with the whole offline schedule on the aggregated dataset, as DAgger
    trains its final policy on all the data; the rounds' students only choose which states
    get labelled. It is the only choice that closed the gap to the teacher in the benchmark
    (docs/benchmarks.md). ``"best"`` (needs ``eval_episodes`` > 0): the round whose
    evaluation agreed most with the teacher on the student's own states, as DAgger returns the
    best policy of its sequence (the teacher labels those evaluation states only to measure;
    they are not added to the dataset). ``"last"``: the latest round's; a round's projection
    and short training can turn a good student into one that crashes. The rounds always go on
    from the latest student.
    """

    rounds: int = 5
    frames_per_round: int = 2000
    beta: float = 0.5
    beta_decay: float = 0.5
    epochs_per_round: int = 4
    eval_episodes: int = 10
    keep: Literal["retrain", "best", "last"] = "retrain"

    def beta_at(self, r: int) -> float:
        return self.beta * self.beta_decay**r


class MixturePolicy(TensorDictModuleBase):
    """Label each state with the teacher (action, logits, latent), act with the student
    from that latent, and execute the teacher's action instead with probability ``beta``.
    The student's own choice is kept under :data:`keys.STUDENT_ACTION`."""

    def __init__(self, teacher: Teacher, student: StudentPolicy, beta: float) -> None:
        super().__init__()
        self.teacher, self.student, self.beta = teacher, student, beta
        self.in_keys = list(teacher.in_keys)
        self.out_keys = [keys.ACTION, keys.STUDENT_ACTION, teacher.teacher_action_key, teacher.latent_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.teacher.label(tensordict)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            self.student.act_from_latent(tensordict)
        student_action = tensordict.get(keys.ACTION)
        batch = tensordict.batch_size
        take = (torch.rand(batch) < self.beta).reshape(*batch, *([1] * (student_action.ndim - len(batch))))
        teacher_action = tensordict.get(self.teacher.teacher_action_key).to(student_action.dtype)
        tensordict.set(keys.STUDENT_ACTION, student_action)
        tensordict.set(keys.ACTION, torch.where(take, teacher_action, student_action))
        return tensordict


class OnlineDistiller(Distiller):
    """:class:`Distiller` followed by DAgger rounds (:class:`OnlineConfig`).

    Args:
        student, dataset, config: as :class:`Distiller` (one seed).
        teacher: the teacher that labels the student's states.
        env_factory: builds one env of the teacher.
        online: the rounds.

    Keyword Args:
        out_dir: as :class:`Distiller`; the grown dataset is snapshotted to
            ``out_dir/online`` after each round, with the checkpoint, so an interrupted run
            resumes at the last finished round; ``online.json`` reports each round (student
            return and fidelity on its own states, dataset size; plot it with
            :func:`~torchrl_protopool.explain.plot_online_rounds`). Under ``torch.distributed``
            only rank 0 writes.
        **kwargs: the other :class:`Distiller` keywords.

    Examples:
        >>> d = OnlineDistiller(student, dataset, DistillConfig(epochs=4, freeze_last=1), teacher=teacher,
        ...                     env_factory=lambda: make_env("LunarLander-v3"), progress=False,
        ...                     online=OnlineConfig(rounds=2, frames_per_round=200, eval_episodes=1))
        >>> history = d.fit()  # 4 offline epochs, 2 rounds of 200 student states, then the final retraining
        >>> [r["beta"] for r in d.rounds], len(d.dataset) > len(dataset)
        ([0.5, 0.25], True)
        >>> d.rounds[-1]["return_mean"], d.rounds[-1]["fidelity"]  # after 4 epochs: varies  # doctest: +SKIP
        (-116.3, {'accuracy': 0.82, 'states': 211})

        The benchmarks' settings: ``DistillConfig()`` (100 epochs) on 15 teacher episodes, then
        ``OnlineConfig(rounds=5)``; see the benchmarks page.
    """

    def __init__(
        self,
        student: StudentPolicy,
        dataset: TeacherDataset,
        config: DistillConfig | None = None,
        *,
        teacher: Teacher,
        env_factory: Callable[[], EnvBase],
        online: OnlineConfig | None = None,
        **kwargs,
    ) -> None:
        if kwargs.get("seeds") is not None and len(list(kwargs["seeds"])) > 1:
            raise ValueError("online distillation trains one student: give one seed (each would drive its own env).")
        online = online or OnlineConfig()
        if online.keep not in ("best", "last", "retrain"):
            raise ValueError(f"OnlineConfig.keep must be 'best', 'last' or 'retrain', got {online.keep!r}.")
        if online.keep == "best" and online.eval_episodes < 1:
            raise ValueError(
                "OnlineConfig.keep='best' picks a round by its evaluation: set eval_episodes ≥ 1, or keep='last'."
            )
        super().__init__(student, dataset, config, **kwargs)
        self.teacher, self.env_factory = teacher, env_factory
        self.online = online
        self.rounds: list[dict] = []
        self.offline_size = len(dataset)
        # (agreement on own states, round, head state) of the best round so far
        self.best_round: tuple[float, int, dict] | None = None
        #: the epochs of the final student's training (``keep="retrain"``)
        self.retrain_history: list[dict] = []

    @property
    def capacity(self) -> int:
        return self.offline_size + self.online.rounds * self.online.frames_per_round

    def _config(self) -> dict:
        return {**super()._config(), "online": asdict(self.online)}

    def _state(self) -> dict:
        return {**super()._state(), "rounds": self.rounds, "best_round": self.best_round}

    def _restore(self, path: Path) -> dict:
        ckpt = super()._restore(path)
        self.rounds = ckpt.get("rounds", [])
        self.best_round = ckpt.get("best_round")
        if self.rounds:  # the dataset as it was after the last finished round
            snapshot = TeacherDataset.load(self.out_dir / "online")
            self._use_dataset(snapshot.grown(self.capacity))
        return ckpt

    def fit(self, resume: bool = True, until_epoch: int | None = None, until_round: int | None = None) -> list[dict]:
        """Offline epochs (as :meth:`Distiller.fit`), then the rounds not done yet (up to
        ``until_round`` in total, as an interruption would). Returns the epoch history;
        the rounds are in :attr:`rounds`."""
        history = super().fit(resume, until_epoch)
        if self.epoch < self.config.epochs:
            return history
        lock = self.out_dir if self.writer else None
        with run_lock(lock), isolated_rng():  # the rounds seed themselves: the caller's stream is left alone
            self._fit_rounds(resume, until_round)
        return self.history

    def _fit_rounds(self, resume: bool, until_round: int | None) -> None:
        if not self.rounds and len(self.dataset) == self.offline_size:
            self._use_dataset(self.dataset.grown(self.capacity))
        end = self.online.rounds if until_round is None else min(until_round, self.online.rounds)
        while len(self.rounds) < end:
            self._round(len(self.rounds))
        if len(self.rounds) < self.online.rounds:
            return
        if self.online.keep == "retrain":
            self._retrain(resume)
        elif self.online.keep == "best" and self.best_round is not None:
            self.student.head.load_state_dict(self.best_round[2])
            self.student.eval()
            if self.out_dir is not None and self.writer:
                self.student.save(self.out_dir / "student.pt")

    def _retrain(self, resume: bool) -> None:
        """Train the student afresh on the aggregated dataset (its own checkpoint in
        ``out_dir/retrain``, so an interruption there resumes there)."""
        final = Distiller(
            self.student,
            self.dataset,
            self.config,
            out_dir=self.out_dir / "retrain" if self.out_dir is not None else None,
            logger=None,
            progress=self.progress,
        )
        self.retrain_history = final.fit(resume=resume)
        if self.out_dir is not None and self.writer:
            self.student.save(self.out_dir / "student.pt")

    @property
    def kept_round(self) -> int | None:
        """The round whose student :meth:`fit` left in the policy (``None`` before any, and
        with ``keep="retrain"``: that student is none of the rounds')."""
        if not self.rounds or self.online.keep == "retrain":
            return None
        if self.online.keep == "best" and self.best_round is not None:
            return self.best_round[1]
        return len(self.rounds) - 1

    def collect_round(self, r: int) -> TensorDictBase:
        """Collect round ``r``'s states with the β-mixture, labelled by the teacher."""
        with isolated_rng(self.config.seed * 1_000_003 + 500_000 + r):  # β's draws: the caller's stream stays
            return self._collect_round(r)

    def _collect_round(self, r: int) -> TensorDictBase:
        env = self.env_factory()
        env.set_seed(self.config.seed * 1_000 + 100_000 + r)
        self.student.eval()
        collector = Collector(
            env,
            MixturePolicy(self.teacher, self.student, self.online.beta_at(r)),
            frames_per_batch=self.online.frames_per_round,
            total_frames=self.online.frames_per_round,
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
        )
        batch = next(iter(collector))
        collector.shutdown()
        done = batch["next", "done"].reshape(-1)
        first = int(self.dataset.all_rows[keys.EPISODE].max()) + 1
        batch[keys.EPISODE] = first + torch.cumsum(done.long(), 0) - done.long()
        batch[keys.STEP] = batch["step_count"].reshape(-1)
        batch[keys.SOURCE] = torch.full((len(batch),), r + 1, dtype=torch.long)
        return batch

    def _round(self, r: int) -> None:
        cfg, on = self.config, self.online
        self.dataset.append(self.collect_round(r))
        self._use_dataset(self.dataset)
        head = self.student.head.to(self.device)  # the offline phase left it on its encoder's device
        self.student.train()
        base = cfg.epochs + r * (on.epochs_per_round + 1)  # epoch numbers continue: distinct seeds
        losses = []
        for i in range(on.epochs_per_round + 1):
            frozen = i == on.epochs_per_round
            if self.has_prototypes:
                head.freeze_representation(frozen)
            losses.append(self._train_epoch(base + i)[0]["loss"])
            if self.movable_prototypes and i == on.epochs_per_round - 1:
                push_prototypes(head, self.dataset)
        head.to(self.home)
        self.student.eval()
        report = {"round": r, "beta": on.beta_at(r), "dataset_size": len(self.dataset), "loss": losses[-1]}
        if on.eval_episodes > 0:
            seed = cfg.seed + 30_000 + 1_000 * r
            res = run_episodes(self.env_factory, self.student, on.eval_episodes, seed=seed, teacher=self.teacher)
            report.update(return_mean=res["return_mean"], return_se=res["return_se"], fidelity=res["fidelity"])
            agreement = res["fidelity"]["accuracy" if self.teacher.discrete else "mse"]
            agreement = agreement if self.teacher.discrete else -agreement  # higher is better
            if self.best_round is None or agreement > self.best_round[0]:
                state = {k: v.clone() for k, v in head.state_dict().items()}
                self.best_round = (agreement, r, state)
        self.rounds.append(report)
        # the kept model is now the latest: the offline best epoch must not come back on resume
        self.best = [None] * len(self.seeds)
        if self.out_dir is not None and self.writer:
            self.dataset.save(self.out_dir / "online")
            self._save()
            self.student.save(self.out_dir / "student.pt")
            (self.out_dir / "online.json").write_text(json.dumps(self.rounds, indent=2))
