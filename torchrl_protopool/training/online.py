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
from torchrl_protopool.envs import with_counters
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import derive, isolated_rng
from torchrl_protopool.training.config import DistillConfig
from torchrl_protopool.training.distiller import Distiller
from torchrl_protopool.training.validation import greedy_actions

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


def _check_online(online: OnlineConfig) -> None:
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


class OnlineDistiller:
    """A :class:`Distiller` run followed by DAgger rounds (:class:`OnlineConfig`).

    Built on the loop's public API only: the offline epochs are :meth:`Distiller.fit`; each
    round grows the dataset (:meth:`Distiller.use_dataset`), trains with
    :meth:`Distiller.train_epoch` and pushes with :meth:`Distiller.push`; the rounds' state
    rides in the run's checkpoint (:meth:`Distiller.register_state`). :attr:`distiller` is
    that run.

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
        self.online = online or OnlineConfig()
        _check_online(self.online)
        #: the offline run the rounds continue
        self.distiller = Distiller(student, dataset, config, **kwargs)
        self.distiller.register_state("online", self, config=asdict(self.online))
        self.teacher, self.env_factory = teacher, env_factory
        self.offline_size = len(dataset)
        self._round_ops: list[Callable[[dict], None]] = []
        self._reset_rounds()

    def _reset_rounds(self) -> None:
        self.rounds: list[dict] = []
        #: dataset rows of the rounds' held-out episodes (``keep="faithful"``): never trained on
        self.visited_val_rows = torch.empty(0, dtype=torch.long)
        # (agreement on own states, round, head state) of the best round so far
        self.best_round: tuple[float, int, dict] | None = None
        #: the epochs of the final student's training (``keep="retrain"`` or ``"faithful"``)
        self.retrain_history: list[dict] = []
        #: each round's student (``keep="faithful"``), a candidate against the retrained one
        self.round_heads: list[dict] = []
        #: after :meth:`fit` with ``keep="faithful"``: each candidate's held-out fidelity and the kept one
        self.selection: dict | None = None

    # the run's attributes, read through the offline run
    student = property(lambda self: self.distiller.student, doc="The student.")
    dataset = property(lambda self: self.distiller.dataset, doc="The dataset, grown by the rounds.")
    history = property(lambda self: self.distiller.history, doc="The offline epochs' history.")
    fidelity = property(lambda self: self.distiller.fidelity, doc="The offline run's fidelity gate reports.")
    train_rows = property(lambda self: self.distiller.train_rows, doc="The rows the student trains on.")
    config = property(lambda self: self.distiller.config, doc="The distillation settings.")
    out_dir = property(lambda self: self.distiller.out_dir, doc="The run folder.")
    device = property(lambda self: self.distiller.device, doc="Where the head trains.")
    writer = property(lambda self: self.distiller.writer, doc="Whether this process writes the run's files.")

    def register_op(self, dest: str, op: Callable) -> None:
        """``dest="post_round"``: call ``op(report)`` after each round (its report, the
        student as the round left it); any other ``dest`` goes to the offline run's
        :meth:`Distiller.register_op`."""
        if dest == "post_round":
            self._round_ops.append(op)
        else:
            self.distiller.register_op(dest, op)

    @property
    def capacity(self) -> int:
        return self.offline_size + self.online.rounds * self.online.frames_per_round

    def state_dict(self) -> dict:
        """The rounds' state, saved in the run's checkpoint."""
        return {
            "rounds": self.rounds,
            "best_round": self.best_round,
            "visited_val_rows": self.visited_val_rows,
            "round_heads": self.round_heads,
        }

    def load_state_dict(self, state: dict) -> None:
        """Take the rounds up from a checkpoint, with the dataset as it was after the last one."""
        self.rounds, self.best_round = state["rounds"], state["best_round"]
        self.visited_val_rows, self.round_heads = state["visited_val_rows"], state["round_heads"]
        if self.rounds:
            snapshot = TeacherDataset.load(self.out_dir / "online")
            # the snapshot is saved before the checkpoint: a kill between the two leaves the rows
            # of a round this checkpoint does not count, which the round collects again
            self._use(snapshot.grown(self.capacity, size=self.rounds[-1]["dataset_size"]))

    def _use(self, dataset: TeacherDataset) -> None:
        self.distiller.use_dataset(dataset, exclude=self.visited_val_rows)

    def fit(self, resume: bool = True, until_epoch: int | None = None, until_round: int | None = None) -> list[dict]:
        """Offline epochs (as :meth:`Distiller.fit`), then the rounds not done yet (up to
        ``until_round`` in total, as an interruption would). Returns the epoch history;
        the rounds are in :attr:`rounds`."""
        if not resume:
            self._reset_rounds()
        history = self.distiller.fit(resume, until_epoch)
        if self.distiller.epoch < self.config.epochs:
            return history
        with run_lock(self.out_dir if self.writer else None), isolated_rng():  # the rounds seed themselves
            self._fit_rounds(resume, until_round)
        return self.history

    def _fit_rounds(self, resume: bool, until_round: int | None) -> None:
        if not self.rounds and len(self.dataset) == self.offline_size:
            self._use(self.dataset.grown(self.capacity))
        end = self.online.rounds if until_round is None else min(until_round, self.online.rounds)
        while len(self.rounds) < end:
            self.play_round(len(self.rounds))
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
        d = self.distiller
        final = Distiller(
            self.student,
            self.dataset,
            self.config,
            out_dir=self.out_dir / "retrain" if self.out_dir is not None else None,
            logger=None,
            progress=d.progress,
            device=d.device,
            in_memory=d.in_memory,
            split=(d.train_rows, d.val_rows, d.val_episodes) if self.online.keep == "faithful" else None,
            compile=d.compile,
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
        with isolated_rng(derive(self.config.seed, "round_mixture", r)):  # β's draws: the caller's stream stays
            return self._collect_round(r)

    def _collect_round(self, r: int) -> TensorDictBase:
        env = with_counters(self.env_factory())  # a user's env may lack the step counter read below
        env.set_seed(derive(self.config.seed, "round_env", r))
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
        batch[keys.STEP] = batch[keys.STEP_COUNT].reshape(-1)
        batch[keys.SOURCE] = torch.full((len(batch),), r + 1, dtype=torch.long)
        return batch

    def play_round(self, r: int) -> dict:
        """Round ``r``: collect and label its states, train on the grown dataset, evaluate,
        save; returns its report (also appended to :attr:`rounds`)."""
        batch, first_row = self.collect_round(r), len(self.dataset)
        self.dataset.append(batch)
        if self.online.keep == "faithful":
            self._hold_out_episodes(r, batch.get(keys.EPISODE).reshape(-1), first_row)
        self._use(self.dataset)
        report = self._train_round(r)
        if self.online.keep == "faithful":
            self.round_heads.append({k: v.clone() for k, v in self.student.head.state_dict().items()})
        if self.online.eval_episodes > 0:
            report.update(self._evaluate_round(r))
        self.rounds.append(report)
        # the kept model is now the latest: the offline best epoch must not come back on resume
        self.distiller.discard_kept()
        if self.out_dir is not None and self.writer:
            self._save_round()
        for op in self._round_ops:
            op(report)
        return report

    def _train_round(self, r: int) -> dict:
        """The round's epochs with everything free, the push, one epoch frozen; its report."""
        d, on = self.distiller, self.online
        head = self.student.head.to(d.device)  # the offline phase left it on its encoder's device
        self.student.train()
        base = self.config.epochs + r * (on.epochs_per_round + 1)  # epoch numbers continue: distinct seeds
        losses, reseeded = [], 0
        for i in range(on.epochs_per_round + 1):
            if d.has_prototypes:
                head.freeze_representation(i == on.epochs_per_round)
            losses.append(d.train_epoch(base + i)[0]["loss"])
            if d.movable_prototypes and i == on.epochs_per_round - 1:
                reseeded = d.push(head)  # onto training rows only, never held-out ones
        head.to(d.home)
        self.student.eval()
        return {"round": r, "beta": on.beta_at(r), "dataset_size": len(self.dataset), "loss": losses[-1]} | {
            "reseeded": reseeded
        }

    def _evaluate_round(self, r: int) -> dict:
        """The round's student in the env: return, and agreement on its own states (the
        best round so far is remembered for ``keep="best"``)."""
        seed = derive(self.config.seed, "round_eval", r)
        res = run_episodes(self.env_factory, self.student, self.online.eval_episodes, seed=seed, teacher=self.teacher)
        score = res["fidelity"]["accuracy" if self.teacher.discrete else "mse"]
        score = score if self.teacher.discrete else -score  # higher is better
        if self.best_round is None or score > self.best_round[0]:
            self.best_round = (score, r, {k: v.clone() for k, v in self.student.head.state_dict().items()})
        return {"return_mean": res["return_mean"], "return_se": res["return_se"], "fidelity": res["fidelity"]}

    def _hold_out_episodes(self, r: int, episode: torch.Tensor, first_row: int) -> None:
        """Hold out ``ceil(val_fraction · episodes)`` whole episodes of round ``r`` (the
        rows from ``first_row``), drawn with the seed and the round; none of a one-episode round."""
        ids = torch.unique(episode)
        held = min(math.ceil(self.online.val_fraction * len(ids)), len(ids) - 1)
        generator = torch.Generator().manual_seed(derive(self.config.seed, "round_holdout", r))
        chosen = ids[torch.randperm(len(ids), generator=generator)[:held]]
        rows = first_row + torch.isin(episode, chosen).nonzero().reshape(-1)
        self.visited_val_rows = torch.cat([self.visited_val_rows, rows])

    def _save_round(self) -> None:
        """The round's files, each written whole, the checkpoint last: killed before it, a rerun
        does the round again (to the same results) and rewrites them; killed after, it goes on."""
        self.dataset.save(self.out_dir / "online")
        self.student.save(self.out_dir / "student.pt")
        write_text_atomic(self.out_dir / "online.json", json.dumps(self.rounds, indent=2))
        self.distiller.save_checkpoint()
