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
import math
import warnings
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
from torchrl_protopool.checkpoint import write_text_atomic
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import agreement, fidelity_summary, run_episodes
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training.distiller import DistillConfig, Distiller, greedy_actions

__all__ = ["MixturePolicy", "OnlineConfig", "OnlineDistiller"]

#: the choices of ``OnlineConfig.keep``
KEEP = ("faithful", "retrain", "best", "last")


@dataclass
class OnlineConfig:
    """DAgger rounds after the offline epochs.

    Round r executes the teacher's action with probability ``beta · beta_decay**r``
    (``beta=1``: the teacher drives, i.e. more offline data), collects ``frames_per_round``
    states, then trains ``epochs_per_round`` epochs with everything free, projects the
    prototypes, and trains one more epoch with them frozen (assignment and W only); then
    ``eval_episodes`` episodes (0: none) measure the student's return and its agreement with
    the teacher on its own states.

    ``keep``: the student :meth:`OnlineDistiller.fit` leaves in the policy. ``"faithful"``
    (the default): ``val_fraction`` of each round's episodes (whole episodes, seeded; none of
    a round of one episode) are held out, never trained on nor pushed onto; after the rounds
    a fresh student is retrained as with ``"retrain"`` (on the rest), and of the rounds'
    students and the retrained one, the one that agrees most with the teacher on all the
    held-out visited states is kept (each round's report gets its student's ``held_out`` fidelity,
    :attr:`OnlineDistiller.selection` and ``online_kept.json`` say which was kept and why): the
    retrained student is not always the most faithful.
    ``"retrain"``: after the rounds, a fresh student (re-initialised from the seed, k-means on
    the aggregate) trains with the whole offline schedule on the aggregated dataset, as DAgger
    trains its final policy on all the data; the rounds' students only choose which states
    get labelled. It closed the gap to the teacher in the benchmark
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
    keep: Literal["faithful", "retrain", "best", "last"] = "faithful"
    val_fraction: float = 0.1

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
            :func:`~torchrl_protopool.explain.plot_online_rounds`); with ``keep="faithful"``,
            ``online_kept.json`` gives every candidate's held-out fidelity and the one kept.
            Under ``torch.distributed`` only rank 0 writes.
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
        if online.keep not in KEEP:
            raise ValueError(f"OnlineConfig.keep must be one of {', '.join(map(repr, KEEP))}, got {online.keep!r}.")
        if online.keep == "faithful" and not 0.0 < online.val_fraction < 1.0:
            raise ValueError(
                f"OnlineConfig.keep='faithful' compares students on held-out visited states: set val_fraction in "
                f"(0, 1), got {online.val_fraction}; or keep='retrain'."
            )
        if online.keep == "best" and online.eval_episodes < 1:
            raise ValueError(
                "OnlineConfig.keep='best' picks a round by its evaluation: set eval_episodes ≥ 1, or keep='last'."
            )
        #: dataset rows of the rounds' held-out episodes (``keep="faithful"``): never trained on
        self.visited_val_rows = torch.empty(0, dtype=torch.long)
        super().__init__(student, dataset, config, **kwargs)
        self.teacher, self.env_factory = teacher, env_factory
        self.online = online
        self.rounds: list[dict] = []
        self.offline_size = len(dataset)
        # (agreement on own states, round, head state) of the best round so far
        self.best_round: tuple[float, int, dict] | None = None
        #: the epochs of the final student's training (``keep="retrain"`` or ``"faithful"``)
        self.retrain_history: list[dict] = []
        #: each round's student (``keep="faithful"``), a candidate against the retrained one
        self.round_heads: list[dict] = []
        #: after :meth:`fit` with ``keep="faithful"``: each candidate's held-out fidelity and the kept one
        self.selection: dict | None = None

    @property
    def capacity(self) -> int:
        return self.offline_size + self.online.rounds * self.online.frames_per_round

    def _config(self) -> dict:
        return {**super()._config(), "online": asdict(self.online)}

    def _state(self) -> dict:
        return {
            **super()._state(),
            "rounds": self.rounds,
            "best_round": self.best_round,
            "visited_val_rows": self.visited_val_rows,
            "round_heads": self.round_heads,
        }

    def _use_dataset(self, dataset: TeacherDataset) -> None:
        """As :meth:`Distiller._use_dataset`, less the rounds' held-out visited rows."""
        super()._use_dataset(dataset)
        if len(self.visited_val_rows):
            self.train_rows = self.train_rows[~torch.isin(self.train_rows, self.visited_val_rows)]
            self._allowed[self.visited_val_rows] = False

    def _restore(self, path: Path) -> dict:
        ckpt = super()._restore(path)
        self.rounds = ckpt.get("rounds", [])
        self.best_round = ckpt.get("best_round")
        self.visited_val_rows = ckpt.get("visited_val_rows", self.visited_val_rows)
        self.round_heads = ckpt.get("round_heads", [])
        if self.rounds:  # the dataset as it was after the last finished round
            snapshot = TeacherDataset.load(self.out_dir / "online")
            # the snapshot is saved before the checkpoint: a kill between the two leaves the rows
            # of a round this checkpoint does not count, which the round collects again
            self._use_dataset(snapshot.grown(self.capacity, size=self.rounds[-1]["dataset_size"]))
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
        if self.online.keep in ("retrain", "faithful"):
            self._retrain(resume)
        if self.online.keep == "faithful":
            self._keep_most_faithful()
        elif self.online.keep == "best" and self.best_round is not None:
            self.student.head.load_state_dict(self.best_round[2])
            self.student.eval()
            if self.out_dir is not None and self.writer:
                self.student.save(self.out_dir / "student.pt")

    def _retrain(self, resume: bool) -> None:
        """Train the student afresh on the aggregated dataset (its own checkpoint in
        ``out_dir/retrain``, so an interruption there resumes there); with
        ``keep="faithful"`` on this run's training rows only, validated on its held-out
        teacher episodes, so that the held-out visited states stay unseen."""
        final = Distiller(
            self.student,
            self.dataset,
            self.config,
            out_dir=self.out_dir / "retrain" if self.out_dir is not None else None,
            logger=None,
            progress=self.progress,
            device=self.device,
            in_memory=self.in_memory,
            split=(self.train_rows, self.val_rows, self.val_episodes) if self.online.keep == "faithful" else None,
            compile=self.compile,
        )
        self.retrain_history = final.fit(resume=resume)
        if self.out_dir is not None and self.writer:
            self.student.save(self.out_dir / "student.pt")

    @torch.no_grad()
    def held_out_fidelity(self, head_state: dict | None = None) -> dict[str, float]:
        """The student's (or, given, that head state's) agreement with the teacher on the
        rounds' held-out visited states, acting as a policy does: ``{"accuracy" | "mse": …,
        "states": n}`` (``n = 0`` before any). The student's own head is left as it was."""
        if not len(self.visited_val_rows):
            return fidelity_summary(self.teacher, 0.0, 0)
        own = {k: v.clone() for k, v in self.student.head.state_dict().items()}
        if head_state is not None:
            self.student.head.load_state_dict(head_state)
        rows = self.dataset.rows(self.visited_val_rows, [self.dataset.latent_key, self.dataset.label_key])
        states = rows.select(self.dataset.latent_key).to(next(self.student.head.parameters()).device)
        action = greedy_actions(self.student, states)
        self.student.head.load_state_dict(own)
        total, count = agreement(self.teacher.discrete, rows.get(self.dataset.label_key), action)
        return fidelity_summary(self.teacher, total, count)

    def _keep_most_faithful(self) -> None:
        """Of the retrained student (now in the policy) and the rounds', keep the one most
        faithful on the held-out visited states (ties go to the retrained one); record every
        candidate's fidelity in :attr:`selection` and the rounds' reports."""
        if not len(self.visited_val_rows):
            warnings.warn(
                "keep='faithful' found no held-out visited states (every round collected a single episode): the "
                "retrained student is kept. Collect more frames per round (OnlineConfig.frames_per_round).",
                stacklevel=3,
            )
            return
        metric = "accuracy" if self.teacher.discrete else "mse"
        sign = 1.0 if self.teacher.discrete else -1.0  # higher is better
        scores = {"retrain": self.held_out_fidelity()}
        for r, state in enumerate(self.round_heads):
            scores[f"round {r}"] = self.rounds[r]["held_out"] = self.held_out_fidelity(state)
        kept = max(scores, key=lambda name: sign * scores[name][metric])  # the first of equals: the retrained one
        kept_round = None if kept == "retrain" else int(kept.removeprefix("round "))
        if kept_round is not None:
            self.student.head.load_state_dict(self.round_heads[kept_round])
        self.student.eval()
        fidelity = {name: score[metric] for name, score in scores.items()}
        self.selection = {"metric": metric, "states": len(self.visited_val_rows), "fidelity": fidelity}
        self.selection.update(kept=kept, round=kept_round)
        if self.out_dir is not None and self.writer:
            self.student.save(self.out_dir / "student.pt")
            write_text_atomic(self.out_dir / "online.json", json.dumps(self.rounds, indent=2))
            write_text_atomic(self.out_dir / "online_kept.json", json.dumps(self.selection, indent=2))

    @property
    def kept_round(self) -> int | None:
        """The round whose student :meth:`fit` left in the policy (``None`` before any, and
        when it is the retrained one: that student is none of the rounds')."""
        if self.online.keep == "faithful":
            return (self.selection or {}).get("round")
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
        batch, first_row = self.collect_round(r), len(self.dataset)
        self.dataset.append(batch)
        if on.keep == "faithful":
            self._hold_out_episodes(r, batch.get(keys.EPISODE).reshape(-1), first_row)
        self._use_dataset(self.dataset)
        head = self.student.head.to(self.device)  # the offline phase left it on its encoder's device
        self.student.train()
        base = cfg.epochs + r * (on.epochs_per_round + 1)  # epoch numbers continue: distinct seeds
        losses, reseeded = [], 0
        for i in range(on.epochs_per_round + 1):
            frozen = i == on.epochs_per_round
            if self.has_prototypes:
                head.freeze_representation(frozen)
            losses.append(self._train_epoch(base + i)[0]["loss"])
            if self.movable_prototypes and i == on.epochs_per_round - 1:
                reseeded = self.push(head)  # onto training rows only, never held-out ones
        head.to(self.home)
        self.student.eval()
        report = {"round": r, "beta": on.beta_at(r), "dataset_size": len(self.dataset), "loss": losses[-1]}
        report["reseeded"] = reseeded
        if on.keep == "faithful":
            self.round_heads.append({k: v.clone() for k, v in head.state_dict().items()})
        if on.eval_episodes > 0:
            seed = cfg.seed + 30_000 + 1_000 * r
            res = run_episodes(self.env_factory, self.student, on.eval_episodes, seed=seed, teacher=self.teacher)
            report.update(return_mean=res["return_mean"], return_se=res["return_se"], fidelity=res["fidelity"])
            score = res["fidelity"]["accuracy" if self.teacher.discrete else "mse"]
            score = score if self.teacher.discrete else -score  # higher is better
            if self.best_round is None or score > self.best_round[0]:
                state = {k: v.clone() for k, v in head.state_dict().items()}
                self.best_round = (score, r, state)
        self.rounds.append(report)
        # the kept model is now the latest: the offline best epoch must not come back on resume
        self.best = [None] * len(self.seeds)
        if self.out_dir is not None and self.writer:
            self._save_round()

    def _hold_out_episodes(self, r: int, episode: torch.Tensor, first_row: int) -> None:
        """Hold out ``ceil(val_fraction · episodes)`` whole episodes of round ``r`` (the
        rows from ``first_row``), drawn with the seed and the round; none of a one-episode round."""
        ids = torch.unique(episode)
        held = min(math.ceil(self.online.val_fraction * len(ids)), len(ids) - 1)
        generator = torch.Generator().manual_seed(self.config.seed * 1_000_003 + 600_000 + r)
        chosen = ids[torch.randperm(len(ids), generator=generator)[:held]]
        rows = first_row + torch.isin(episode, chosen).nonzero().reshape(-1)
        self.visited_val_rows = torch.cat([self.visited_val_rows, rows])

    def _save_round(self) -> None:
        """The round's files, each written whole, the checkpoint last: killed before it, a rerun
        does the round again (to the same results) and rewrites them; killed after, it goes on."""
        self.dataset.save(self.out_dir / "online")
        self.student.save(self.out_dir / "student.pt")
        write_text_atomic(self.out_dir / "online.json", json.dumps(self.rounds, indent=2))
        self._save()
