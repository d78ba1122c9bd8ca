"""The distillation loop over a teacher dataset on disk."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import InitVar, asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, write_text_atomic
from torchrl_protopool.data import TeacherDataset, episode_split
from torchrl_protopool.data.episodes import agreement
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.distributed import average_gradients, world
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.objectives.distillation import Distill, PrototypeDistillationLoss
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training.collapse import reseed_collapsed
from torchrl_protopool.training.gate import FidelityGate, reference_fidelity
from torchrl_protopool.training.init import align_assignment, init_prototypes
from torchrl_protopool.training.push import push_prototypes
from torchrl_protopool.training.schedules import GumbelSchedule, PushSchedule

__all__ = ["DistillConfig", "Distiller", "NonFiniteLossError"]


#: the settings a resumed run may change: more epochs continue the same run
RESUMABLE_CHANGES = ("epochs", "gate")
#: settings that checkpoints written before they existed do not record, and the value those runs had
ADDED_SETTINGS = {"collapse_guard": False}


def cpp_compiler() -> str | None:
    """The C++ compiler ``torch.compile`` would build CPU kernels with (``$CXX``, ``g++``,
    ``clang++`` or ``c++`` on the PATH), or ``None``."""
    names = [os.environ.get("CXX"), "g++", "clang++", "c++"]
    return next((path for name in names if name and (path := shutil.which(name))), None)


def compiled_step(fn: Callable) -> Callable:
    """``fn`` through ``torch.compile`` as ``Distiller(compile=True)`` runs its step: static
    shapes, and random numbers from torch's own generator (``fallback_random``), so the Gumbel
    noise is the eager run's."""
    return torch.compile(fn, dynamic=False, options={"fallback_random": True})


def dataset_fingerprint(dataset: TeacherDataset) -> str:
    """A short digest of what identifies a dataset (its size, keys, teacher returns and
    collection settings, from ``meta.json``): two collections differ in it."""
    meta = {k: v for k, v in dataset.meta.items() if k not in ("capacity", "files", "format")}
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _check_fits(student: StudentPolicy, dataset: TeacherDataset) -> None:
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


def _lookup(config: dict, dotted: str):
    for part in dotted.split("."):
        config = config.get(part, {}) if isinstance(config, dict) else None
    return config


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or infinite during distillation."""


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
    ``push`` is when prototypes are pushed onto real states (:class:`PushSchedule`; the
    name ``projection`` is still read from older configs).
    ``collapse_guard``: after each push, when some slots hold the same prototype while other
    prototypes are held by none (:func:`~torchrl_protopool.training.assignment_collapse`),
    re-seed those unused prototypes on the training states the student fits worst and point
    the duplicate slots at them (:func:`~torchrl_protopool.training.reseed_collapsed`;
    the history's ``reseeded`` counts them per epoch). Measured on the TD3 teacher (P8-S2 and
    P4-S2, 20 seeds each, aligned assignment): collapsed kept students went from 4 and 10 of 20
    to none, the held-out MSE of the seeds it changed fell 10% and 7%; with random initial
    logits, the 6 of 40 seeds with both action dimensions on the same prototypes went from
    returns between −322 and −227 to 149–273 (the design notes have the table).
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
    #: deprecated name of ``push`` (kept for one release)
    projection: InitVar[PushSchedule | None] = None

    def __post_init__(self, projection: PushSchedule | None) -> None:
        if projection is not None:
            warnings.warn("DistillConfig(projection=) is now DistillConfig(push=)", DeprecationWarning, stacklevel=3)
            self.push = projection

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DistillConfig:
        d = dict(d)
        d["gumbel"] = GumbelSchedule(**d.get("gumbel", {}))
        d["push"] = PushSchedule(**d.pop("projection", d.get("push", {})))
        d["gate"] = FidelityGate(**d.get("gate", {}))
        return cls(**d)


def _make_logger(logger: str | Logger | None, out_dir: Path | None) -> Logger | None:
    if logger is None or isinstance(logger, Logger):
        return logger
    log_dir = str(out_dir / "logs") if out_dir is not None else "logs"
    if logger == "csv":
        return CSVLogger(exp_name="distill", log_dir=log_dir)
    if logger == "tensorboard":
        return TensorboardLogger(exp_name="distill", log_dir=log_dir)
    raise ValueError(f"logger must be 'csv', 'tensorboard', a torchrl Logger or None, got {logger!r}.")


def greedy_actions(student: StudentPolicy, states: TensorDictBase) -> torch.Tensor:
    """The student's actions on ``states`` (holding its latents) as it acts as a policy: eval
    mode (hard assignment, no Gumbel noise), deterministic; on the CPU. Its mode is restored."""
    was_training = student.training
    student.eval()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = student.act_from_latent(states).get(keys.ACTION).cpu()
    student.train(was_training)
    return action


class Distiller:
    """Distil a teacher dataset into a prototype student, or into several at once.

    Epochs of shuffled batches (``SamplerWithoutReplacement`` over the dataset's replay
    buffer storage) with Adam and an exponential LR decay; the Gumbel schedule sharpens
    the slot assignment; prototypes are pushed onto real states on the push schedule; the
    last ``freeze_last`` epochs train only the assignment and W. After each epoch a
    checkpoint is written atomically to ``out_dir/checkpoint.pt``, so :meth:`fit`
    resumes where an interrupted run stopped and ends with the same weights as an
    uninterrupted one (each epoch is seeded from the seed and its number, on a random
    stream of its own: :meth:`fit` leaves the caller's ``torch`` random state as it was).

    With ``seeds``, one student per seed trains in the same process: independent
    initialisation, batches and Gumbel noise, but one vmapped forward/backward for all
    (TorchRL's ensemble idiom, ``convert_to_functional(..., expand_dim=n)``), which on a
    CPU costs little more than one student: the per-step overhead is shared.

    Args:
        student: the student to train (its head is re-initialised from the seed); with
            several seeds, the first member (the others are copies of it).
        dataset: the teacher dataset.
        config: hyperparameters, see :class:`DistillConfig`.

    Keyword Args:
        seeds: train one student per seed (default: ``[config.seed]``); see :attr:`students`.
        loss_module: defaults to ``PrototypeDistillationLoss`` of the student(s), with the
            config's ``distill``, ``cluster_coeff`` and ``separation_coeff``.
        out_dir: where checkpoints, logs, ``history.json`` and ``student.pt`` (several
            seeds: ``student_seed<s>.pt``) go.
        logger: ``"csv"`` (default), ``"tensorboard"``, a torchrl ``Logger``, or ``None``.
        progress: show a tqdm bar.
        device: where the heads train (default: cuda when available, else cpu); at the end
            they go back to the device of the student's (frozen) encoder, so the policy acts
            where its teacher does.
        in_memory: load the entries the loss reads into tensors on ``device`` once (default:
            when they take at most half the memory free there,
            :func:`~torchrl_protopool.data.teacher_dataset.in_memory_limit`), or stream every
            batch from the dataset's memory maps (``False``). The batches are the same either way.
        split: ``(training rows, held-out rows, held-out episodes)`` instead of
            :func:`~torchrl_protopool.data.episode_split`'s by ``config.val_fraction``: rows in
            neither are never trained on (e.g. states kept aside to compare this student with others).
        compile: run the one-student step's loss and its backward through ``torch.compile``
            (Inductor; on a CPU it needs a C++ compiler). Measured on one CPU thread at batch
            32 (``benchmarks/step_floor.py [--compile]``): the bare step 1.58 → 0.83 ms at a 64-d
            latent, 2.31 → 1.36 ms at 1536-d; a 1,000,000 × 1536-d epoch 77.6 → 59.2 s; after
            5-15 s of compiling (again for the last, shorter batch and when the representation
            freezes). Runs stay deterministic and resume bit-identically, and the Gumbel noise
            is drawn as without it, but the fused arithmetic rounds differently: not the same
            weights as an eager run, so a run should not change it midway. Several ``seeds``
            (the vmapped step) are refused, as is the CPU without a C++ compiler.

    Examples:
        >>> distiller = Distiller(student, dataset, DistillConfig(epochs=30), out_dir="runs/s0")
        >>> history = distiller.fit()
        >>> history[-1]["loss"] < history[0]["loss"]
        True
        >>> five = Distiller(SharedPWNet(teacher, 8, 2), dataset, seeds=range(5)).fit()
    """

    def __init__(
        self,
        student: StudentPolicy,
        dataset: TeacherDataset,
        config: DistillConfig | None = None,
        *,
        seeds: Sequence[int] | None = None,
        loss_module: PrototypeDistillationLoss | None = None,
        out_dir: str | Path | None = None,
        logger: str | Logger | None = "csv",
        progress: bool = True,
        device: torch.device | str | None = None,
        in_memory: bool | None = None,
        split: tuple[torch.Tensor, torch.Tensor, list[int]] | None = None,
        compile: bool = False,
    ) -> None:
        self.dataset = dataset
        self.config = config or DistillConfig()
        self.seeds = [self.config.seed] if seeds is None else [int(s) for s in seeds]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}.")
        _check_fits(student, dataset)
        self.fingerprint = dataset_fingerprint(dataset)  # of the dataset given: online rounds grow it
        self.offline_size = len(dataset)
        self.train_rows, self.val_rows, self.val_episodes = split or episode_split(
            dataset, self.config.val_fraction, self.config.seed
        )
        self.students = [student] + [copy.deepcopy(student) for _ in self.seeds[1:]]
        self.stacked = len(self.seeds) > 1
        self.loss_module = self._checked_loss(loss_module)
        self.device = resolve_device(device)
        self._check_compile(compile)
        self.compile = compile
        self.home = next(iter(student.encoder.parameters()), torch.empty(0)).device
        for s in self.students:
            s.head.to(self.device)
        self.loss_module.to(self.device)
        losses = self.loss_module.losses
        self._losses = compiled_step(losses) if compile else losses
        self.in_memory = in_memory
        #: after :meth:`fit`, per student the fidelity gate's report (see ``DistillConfig.gate``)
        self.fidelity: list[dict] = []
        self._use_dataset(dataset)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        # under torch.distributed every rank trains the same model; rank 0 alone writes
        self.writer = world()[0] == 0
        self.logger = _make_logger(logger, self.out_dir) if self.writer else None
        self.progress = progress and self.writer
        self._plan_pushes(student)
        self._reset_state()

    def _checked_loss(self, loss_module: PrototypeDistillationLoss | None) -> PrototypeDistillationLoss:
        """``loss_module`` (built from the students and the config when ``None``), checked to
        train as many students as there are seeds."""
        loss = loss_module or PrototypeDistillationLoss(
            self.students if self.stacked else self.students[0],
            distill=self.config.distill,
            cluster_coeff=self.config.cluster_coeff,
            separation_coeff=self.config.separation_coeff,
        )
        if loss.num_members != (len(self.seeds) if self.stacked else None):
            raise ValueError(
                f"the loss module trains {loss.num_members or 1} students, the distiller "
                f"{len(self.seeds)} seeds: build it from the list of students."
            )
        return loss

    def _plan_pushes(self, student: StudentPolicy) -> None:
        """The epochs that project the prototypes, and the first epoch the kept one may be."""
        cfg, head = self.config, student.head
        # prototype machinery only where there are prototypes that move (not PW-Net, not BC-MLP)
        self.has_prototypes = isinstance(head, PrototypeHead)
        self.movable_prototypes = self.has_prototypes and head.train_prototypes
        push = cfg.push
        if getattr(student, "push_at_end_only", False):  # PW-Net*: defined by its one push, at the end
            push = dataclasses.replace(push, final_only=True)
        schedule = push.epochs(cfg.epochs, cfg.freeze_last)
        self.push_epochs = set(schedule) if self.movable_prototypes else set()
        last_push = max(self.push_epochs, default=-1)
        self.best_from = max(last_push + 1, cfg.epochs - cfg.freeze_last)

    def _check_compile(self, compile: bool) -> None:
        if compile and self.device.type == "cpu" and cpp_compiler() is None:
            raise ValueError(
                "compile=True on the CPU needs a C++ compiler for torch.compile (g++, clang++ or $CXX on the PATH): "
                "install one (e.g. apt install g++), or drop compile."
            )
        if compile and self.stacked:
            raise ValueError(
                f"compile=True compiles the one-student step; these {len(self.seeds)} seeds train vmapped: "
                "drop compile, or train them one Distiller per seed."
            )

    def _use_dataset(self, dataset: TeacherDataset) -> None:
        """Train on ``dataset``; only the stored keys the loss reads are gathered (not
        frames, not observations), into memory once when they fit (see ``in_memory``)."""
        self.dataset = dataset
        # held-out rows are the offline dataset's; rows appended later (online rounds) all train
        self.train_rows = torch.cat(
            [self.train_rows[self.train_rows < self.offline_size], torch.arange(self.offline_size, len(dataset))]
        )
        self._allowed = torch.zeros(len(dataset), dtype=torch.bool)
        self._allowed[self.train_rows] = True
        self._val = dataset.rows(self.val_rows, [dataset.latent_key, dataset.label_key]) if len(self.val_rows) else None
        # the held-out states, moved to the training device once (validation runs every epoch)
        self._val_states = self._val.select(dataset.latent_key).to(self.device) if self._val is not None else None
        keys = self.loss_module.in_keys
        if self.stacked:  # the vmapped loss takes a [members, batch] tensordict
            self._data = dataset.reader(keys)
        else:
            self._data = dataset.batch_rows(keys, self.device, self.in_memory)

    @property
    def student(self) -> StudentPolicy:
        """The (first) student."""
        return self.students[0]

    def _reset_state(self) -> None:
        cfg = self.config
        # fused: one kernel per step for all the head's parameters (they are small and many);
        # the bare CPU step of batch 32 (benchmarks/step_floor.py): 1.74 ms fused vs 2.11 ms foreach at 64-d
        self.optimizer = torch.optim.Adam(
            self.loss_module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=cfg.lr_gamma)
        self.history: list[dict] = []
        self.best: list[tuple[float, dict] | None] = [None] * len(self.seeds)
        self.epoch = 0
        self._started = False

    @torch.no_grad()
    def _to_stacked(self) -> None:
        """Copy the students' parameters, buffers and trainable flags into the stacked
        parameters the loss trains (after per-student work: init, push, schedules)."""
        if not self.stacked:  # the loss holds the student's own parameters
            return
        stacked = self.loss_module.student_network_params
        for i, student in enumerate(self.students):
            for key, value in TensorDict.from_module(student.prototype_module).items(True, True):
                stacked.get(key)[i].copy_(value)
        for key, value in TensorDict.from_module(self.student.prototype_module).items(True, True):
            if isinstance(value, torch.nn.Parameter):
                stacked.get(key).requires_grad_(value.requires_grad)

    @torch.no_grad()
    def _from_stacked(self) -> None:
        """Copy the trained stacked parameters back into each student."""
        if not self.stacked:
            return
        stacked = self.loss_module.student_network_params
        for i, student in enumerate(self.students):
            for key, value in TensorDict.from_module(student.prototype_module).items(True, True):
                value.copy_(stacked.get(key)[i])

    def _start(self, resume: bool) -> None:
        """Restore the checkpoint, or initialise every student from its seed."""
        ckpt = self.checkpoint_path
        if resume and ckpt is not None and ckpt.exists():
            self._restore(ckpt)
        else:
            self._reset_state()
            for student, seed in zip(self.students, self.seeds, strict=True):
                torch.manual_seed(seed)  # inside fit()'s isolated_rng: the caller's stream is left alone
                student.head.reset_parameters()
                if self.movable_prototypes:
                    init_prototypes(student.head, self.dataset, self.config.init, seed, rows=self.train_rows)
                    if self.config.init == "kmeans" and self.config.align_assignment:
                        align_assignment(student.head)
        self._to_stacked()
        self._started = True

    @property
    def checkpoint_path(self) -> Path | None:
        return self.out_dir / "checkpoint.pt" if self.out_dir is not None else None

    def _config(self) -> dict:
        """What the run's checkpoint records as its settings: a resume must match them."""
        return {
            "distill": self.config.to_dict(),
            "seeds": self.seeds,
            "student": self.student.student_config(),
            "dataset": self.fingerprint,
            # the coefficients the loss applies: a default that changes between releases, or a
            # loss module passed in, would otherwise resume a run under other ones unnoticed
            "loss": dict(self.loss_module.coeffs),
        }

    def _check_resumable(self, saved: dict, path: Path) -> None:
        """Refuse to continue a run with other settings or on another dataset (it would mix
        two runs in one checkpoint); only :data:`RESUMABLE_CHANGES` may differ."""
        ours = self._config()
        changed = [k for k in ("student", "seeds", "dataset", "loss") if k in saved and saved[k] != ours[k]]
        old, new = saved.get("distill", {}), ours["distill"]
        changed += [
            f"distill.{k}"
            for k in sorted(set(old) | set(new))
            if k not in RESUMABLE_CHANGES and old.get(k, ADDED_SETTINGS.get(k)) != new.get(k)
        ]
        if changed:
            details = "; ".join(f"{k}: {_lookup(saved, k)!r} → {_lookup(ours, k)!r}" for k in changed)
            raise CheckpointError(
                f"{path} was trained with other settings ({details}): resume with the same ones (only "
                f"{', '.join(RESUMABLE_CHANGES)} may change), start over (fit(resume=False), `--restart`), or use "
                "another out_dir."
            )

    def _state(self) -> dict:
        return {
            "validation_episodes": self.val_episodes,
            "heads": [s.head.state_dict() for s in self.students],
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "history": self.history,
            "best": self.best,
        }

    def _save(self) -> None:
        save_checkpoint(self.checkpoint_path, "distiller", self._config(), self._state())

    def _restore(self, path: Path) -> dict:
        ckpt = load_checkpoint(path, "distiller", required=("heads", "optimizer", "scheduler", "epoch"))
        self._check_resumable(ckpt.config, path)
        state = ckpt.state
        for student, head in zip(self.students, state["heads"], strict=True):
            student.head.load_state_dict(head)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch, self.history, self.best = state["epoch"], state["history"], state["best"]
        return state

    def _epoch_indices(self, epoch: int) -> list[torch.Tensor]:
        """Per step, the [members, batch] dataset indices: each member's own shuffle of the
        whole dataset, seeded from its seed and the epoch, in batches (the last one shorter):
        the permutation and batches a fresh ``SamplerWithoutReplacement(drop_last=False)``
        draws, without a sampler call per step."""
        per_member = []
        for seed in self.seeds:
            torch.manual_seed(seed * 1_000_003 + epoch)
            order = self.train_rows[torch.randperm(len(self.train_rows))]
            per_member.append(order.split(self.config.batch_size))
        return [torch.stack(step) for step in zip(*per_member, strict=True)]

    def _train_epoch(self, epoch: int) -> list[dict]:
        """One epoch; per member, its mean loss terms and ``loss`` (their sum).

        Under ``torch.distributed`` every rank draws the same global batches (same seed)
        and computes its own slice of each; each rank's loss is weighted by its share of
        the batch and the gradients are averaged across ranks after ``backward`` (what DDP
        does; by hand, since the frozen phase toggles ``requires_grad``, which a built DDP
        wrapper does not allow), so the update is the one-process update of the whole batch.
        """
        if not any(p.requires_grad for p in self.loss_module.parameters()):
            raise ValueError(
                f"epoch {epoch}: this student has nothing left to train (its representation is frozen in the last "
                f"freeze_last={self.config.freeze_last} epochs, and its assignment and W are fixed): set freeze_last=0."
            )
        sums: torch.Tensor | float = 0.0  # [terms + total, members], weighted by the batch size
        names: list[str] = []
        n = 0
        batches = self._epoch_indices(epoch)
        torch.manual_seed(self.seeds[0] * 1_000_003 + epoch + 1)  # the Gumbel noise
        rank, size_world = world()
        for index in batches:
            global_size = index.shape[-1]
            index = torch.tensor_split(index, size_world, dim=-1)[rank]  # this rank's slice
            terms = self._batch_losses(index)
            member_total = sum(terms.values())
            self._check_finite(terms, member_total)
            self.optimizer.zero_grad()
            size = index.shape[-1]
            # members share no parameter: each gets its own gradient
            (size * size_world / global_size * member_total.sum()).backward()
            if size_world > 1:
                average_gradients(self.loss_module.parameters())
            self.optimizer.step()
            names = [*terms, "loss"]
            sums = sums + torch.stack([*terms.values(), member_total]).detach().reshape(len(names), -1) * size
            n += size
        return self._epoch_means(dict(zip(names, sums, strict=True)), n)

    def _batch_losses(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """The loss terms of one step: the stacked members through the vmapped forward; one
        student from plain tensors (no tensordict per step)."""
        if self.stacked:
            return {k: v for k, v in self.loss_module(self._data[index]).items() if k.startswith("loss_")}
        values = self._data.tensors(index[0])
        n_inputs = len(self.loss_module.student_network.in_keys)
        return self._losses(values[:n_inputs], *values[n_inputs:])

    def _check_finite(self, terms: dict[str, torch.Tensor], total: torch.Tensor) -> None:
        if not torch.isfinite(total).all():
            bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
            raise NonFiniteLossError(
                f"epoch {self.epoch}: {bad} became non-finite; lower the learning rate "
                f"(lr={self.config.lr}) or check the dataset with TeacherDataset.check_finite()."
            )

    def _epoch_means(self, sums: dict[str, torch.Tensor], n: int) -> list[dict]:
        """Per member, the epoch's mean of each term (over the whole dataset under
        torch.distributed, identical on every rank)."""
        if world()[1] > 1:
            keys = sorted(sums)
            flat = torch.stack([sums[k].reshape(-1) for k in keys] + [torch.full_like(sums[keys[0]].reshape(-1), n)])
            dist.all_reduce(flat)
            sums, n = {k: flat[i] for i, k in enumerate(keys)}, flat[-1]
        means = {k: (v / n).reshape(-1).tolist() for k, v in sums.items()}
        return [{k: v[i] for k, v in means.items()} for i in range(len(self.seeds))]

    def fit(self, resume: bool = True, until_epoch: int | None = None) -> list[dict]:
        """Train, resuming from ``out_dir/checkpoint.pt`` if it exists and ``resume``.

        Args:
            resume: continue from the checkpoint (default) or, on a second call, from where
                this object stopped; ``False`` starts afresh.
            until_epoch: stop after this many epochs in total (as an interruption would);
                call ``fit`` again to continue.

        Returns:
            One dict per epoch trained so far: the loss terms and ``loss`` (averaged over
            the members when several seeds train), ``member_loss`` (each member's total),
            ``epoch``, ``lr``, ``gumbel_scale``, ``gumbel_tau``, ``pushed``, ``reseeded``
            (per member, the prototypes the collapse guard re-seeded after that epoch's push).
        """
        lock = self.out_dir if self.writer else None  # one writer per run folder
        with run_lock(lock), isolated_rng():  # every epoch seeds itself: the caller's stream is left alone
            if not (self._started and resume):  # a second fit() on this object just continues
                self._start(resume)
            cfg = self.config
            end = cfg.epochs if until_epoch is None else min(until_epoch, cfg.epochs)
            bar = tqdm(total=cfg.epochs, initial=self.epoch, desc="distill", unit="ep", disable=not self.progress)
            for student in self.students:
                student.train()
            while self.epoch < end:
                stats = self._run_epoch(self.epoch)
                bar.update(1)
                bar.set_postfix(loss=f"{stats['loss']:.4f}")
            bar.close()
            if self.epoch >= cfg.epochs:
                self._finish()
        return self.history

    def _set_epoch_schedules(self, e: int) -> tuple[float, float]:
        """The Gumbel scale and temperature of epoch ``e``, and the frozen phase."""
        cfg = self.config
        scale, tau = cfg.gumbel(e)
        if self.has_prototypes:
            for student in self.students:
                student.head.set_gumbel(scale, tau)
                student.head.freeze_representation(e >= cfg.epochs - cfg.freeze_last)
            self._to_stacked()
        return scale, tau

    def _run_epoch(self, e: int) -> dict:
        """Train epoch ``e``, push if scheduled, keep the best, log and checkpoint."""
        scale, tau = self._set_epoch_schedules(e)
        lr = self.optimizer.param_groups[0]["lr"]
        start = time.perf_counter()
        members = self._train_epoch(e)
        train_s = time.perf_counter() - start
        self.scheduler.step()
        self._from_stacked()
        pushed = e in self.push_epochs
        reseeded = [self.push(student.head) if pushed else 0 for student in self.students]
        if pushed:
            self._to_stacked()
        for i, (student, stats) in enumerate(zip(self.students, members, strict=True)):
            stats.update(self.validation_fidelity(student))
            self._keep_if_best(i, e, pushed, stats)
        stats = {k: sum(m[k] for m in members) / len(members) for k in members[0]}
        stats.update(
            member_loss=[m["loss"] for m in members],
            epoch=e,
            lr=lr,
            gumbel_scale=scale,
            gumbel_tau=tau,
            pushed=pushed,
            reseeded=reseeded,
            train_s=train_s,
        )
        self.history.append(stats)
        self.epoch += 1
        if self.logger is not None:
            for k, v in stats.items():
                if k.startswith(("loss", "val_")) or k in ("lr", "gumbel_scale", "gumbel_tau"):
                    self.logger.log_scalar(f"distill/{k}", float(v), step=e)
        if self.checkpoint_path is not None and self.writer:
            self._save()
        return stats

    def push(self, head: PrototypeHead) -> int:
        """Push ``head``'s prototypes onto their nearest training states, then (with
        ``config.collapse_guard``) repair an assignment collapse
        (:func:`~torchrl_protopool.training.reseed_collapsed`); returns how many
        prototypes the guard re-seeded."""
        push_prototypes(head, self.dataset, allowed=self._allowed)
        if not self.config.collapse_guard:
            return 0
        return reseed_collapsed(head, self.dataset, allowed=self._allowed)

    def _keep_if_best(self, i: int, e: int, pushed: bool, stats: dict) -> None:
        """Keep member ``i``'s head if epoch ``e`` is its best so far in the allowed window:
        the most faithful on the held-out episodes, else (none held out) the lowest loss."""
        if e < self.best_from or pushed:
            return
        score = -stats["loss"] if "val_fidelity" not in stats else stats["val_fidelity"]
        if self.best[i] is None or score > self.best[i][0]:
            self.best[i] = (score, {k: v.clone() for k, v in self.students[i].head.state_dict().items()})

    @torch.no_grad()
    def validation_fidelity(self, student: StudentPolicy) -> dict[str, float]:
        """The student's agreement with the teacher on the held-out episodes, acting as a
        policy does (eval mode, hard assignment): ``val_accuracy`` (discrete) or ``val_mse``
        (continuous, per step and action dimension), and ``val_fidelity`` (higher is better:
        the accuracy, or minus the MSE); empty without held-out episodes."""
        if self._val is None:
            return {}
        action = greedy_actions(student, self._val_states.clone())
        total, count = agreement(student.discrete, self._val.get(self.dataset.label_key), action)
        if student.discrete:
            return {"val_accuracy": total / count, "val_fidelity": total / count}
        return {"val_mse": total / count, "val_fidelity": -total / count}

    def adopt(self, head_state: dict, val_fidelity: float) -> None:
        """Keep ``head_state`` as the run's student instead of its own best epoch, then write
        and judge it as :meth:`fit` does at its end (``student.pt``, the fidelity gate).

        For a head of the same student trained elsewhere on the same held-out split (the
        size search's candidate, when it came out more faithful than its full retrain). The
        checkpoint keeps the run's own best: a resumed ``fit()`` ends with it again."""
        if self.stacked:
            raise ValueError("adopt() replaces the one student of a run; this run trains several seeds.")
        self.best[0] = (val_fidelity, head_state)
        self._finish()

    def _finish(self) -> None:
        for student, seed, best in zip(self.students, self.seeds, self.best, strict=True):
            if best is not None:
                student.head.load_state_dict(best[1])
            student.head.to(self.home)
            student.eval()
            if self.out_dir is not None and self.writer:
                student.trained_on = self.fingerprint
                student.save(self.out_dir / ("student.pt" if not self.stacked else f"student_seed{seed}.pt"))
        self._to_stacked()
        self.fidelity = self._gate()
        if self.out_dir is not None and self.writer:
            write_text_atomic(self.out_dir / "history.json", json.dumps(self.history, indent=2))
            if self.fidelity:
                write_text_atomic(self.out_dir / "fidelity.json", json.dumps(self.fidelity, indent=2))

    def reference_error(self) -> float | None:
        """The held-out error of the fidelity gate's reference
        (:func:`~torchrl_protopool.training.gate.reference_fidelity`: 1 − accuracy, or MSE, of
        an MLP head trained for ``config.gate.epochs`` on the latents of at most 50,000 training
        states), scored on the held-out episodes; ``None`` without them. Seeded from
        ``config.seed`` on a random stream of its own: the same value on every call."""
        if self._val is None:
            return None
        with isolated_rng(self.config.seed + 7):
            # at most 50,000 training states: the reference must cost seconds, not an epoch of the run
            rows = self.train_rows[torch.randperm(len(self.train_rows))[:50_000]].sort().values
            train = self.dataset.rows(rows, [self.dataset.latent_key, self.dataset.label_key])
            key = (self.dataset.latent_key, self.dataset.label_key)
            return reference_fidelity(
                self.student,
                (train.get(key[0]), train.get(key[1])),
                (self._val.get(key[0]), self._val.get(key[1])),
                epochs=self.config.gate.epochs,
            )

    def _gate(self) -> list[dict]:
        """Per student, the fidelity gate's report (:mod:`~torchrl_protopool.training.gate`),
        warning for those far below the reference; empty without held-out episodes."""
        gate = self.config.gate
        if self._val is None or not gate.enabled:
            return []
        reference = self.reference_error()
        reports = []
        for student in self.students:
            fidelity = self.validation_fidelity(student)["val_fidelity"]
            reports.append(gate.judge(student.discrete, 1 - fidelity if student.discrete else -fidelity, reference))
            gate.warn(reports[-1])
        return reports
