"""The distillation loop over a teacher dataset on disk."""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_protopool.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, write_text_atomic
from torchrl_protopool.data import TeacherDataset, episode_split
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.distributed import average_gradients, world
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.objectives.distillation import PrototypeDistillationLoss
from torchrl_protopool.seeding import derive, isolated_rng
from torchrl_protopool.training.collapse import reseed_collapsed
from torchrl_protopool.training.compile import check_compile, compiled_step
from torchrl_protopool.training.config import (
    RESUMABLE_CHANGES,
    DistillConfig,
    changed_settings,
    check_fits,
    dataset_fingerprint,
)
from torchrl_protopool.training.ensemble import from_stacked, to_stacked
from torchrl_protopool.training.hooks import HOOKS, Hooks, make_logger
from torchrl_protopool.training.init import initialise_heads
from torchrl_protopool.training.push import push_prototypes
from torchrl_protopool.training.schedules import push_plan
from torchrl_protopool.training.steps import NonFiniteLossError, check_finite, checked_loss, epoch_batches, member_means
from torchrl_protopool.training.validation import HeldOut

__all__ = ["HOOKS", "DistillConfig", "Distiller", "NonFiniteLossError"]

#: the entries of a run's checkpoint state that are the distiller's own
OWN_STATE = ("validation_episodes", "heads", "optimizer", "scheduler", "epoch", "history", "best")


class Distiller:
    """Distil a teacher dataset into a prototype student, or into several at once.

    Epochs of seeded shuffled batches with Adam and an exponential LR decay, the Gumbel
    schedule sharpening the slot assignment, pushes onto real states on the push schedule,
    and a last ``freeze_last`` epochs training only the assignment and W. A checkpoint after
    each epoch (``out_dir/checkpoint.pt``) lets :meth:`fit` resume to the weights of an
    uninterrupted run; the caller's ``torch`` random state is left as it was.

    :meth:`fit` is :meth:`restore`, :meth:`run_epoch` until the schedule is done, then
    :meth:`finish`: drivers and users compose those, attach ops with :meth:`register_op`
    and their state with :meth:`register_state` (the design notes show the API). With
    ``seeds``, one student per seed trains in one vmapped forward/backward (TorchRL's
    ensemble idiom), each with its own initialisation, batches and Gumbel noise.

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
            :func:`~torchrl_protopool.data.readers.in_memory_limit`), or stream every
            batch from the dataset's memory maps (``False``). The batches are the same either way.
        split: ``(training rows, held-out rows, held-out episodes)`` instead of
            :func:`~torchrl_protopool.data.episode_split`'s by ``config.val_fraction``: rows in
            neither are never trained on (e.g. states kept aside to compare this student with others).
        compile: run the one-student step through ``torch.compile`` (on a CPU it needs a C++
            compiler; one seed only): deterministic and resumable, but rounding differently
            from an eager run (the design notes say more).
        warm_start: start from the student's weights as they are (a trained or edited student,
            refitted) instead of initialising them from the seed; a resumed run still starts
            from its checkpoint.

    Examples:
        >>> distiller = Distiller(student, dataset, DistillConfig(epochs=30), out_dir="runs/s0")
        >>> history = distiller.fit()
        >>> history[-1]["loss"] < history[0]["loss"]
        True
        >>> five = Distiller(SharedPWNet(teacher, 8, 2), dataset, seeds=range(5)).fit()

        A hook that logs a metric of its own every epoch, and the loop driven by hand:

        >>> d = Distiller(SharedPWNet(teacher, 8, 2), dataset, DistillConfig(epochs=4, freeze_last=1),
        ...               logger=None, progress=False)
        >>> seen = []
        >>> d.register_op("post_epoch", lambda stats: seen.append(round(stats["val_fidelity"], 3)))
        >>> resumed = d.restore()
        >>> while d.epoch < d.config.epochs:
        ...     stats = d.run_epoch()
        >>> d.finish()
        >>> len(seen), [e for e in range(4) if d.keepable(e)]
        (4, [3])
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
        warm_start: bool = False,
    ) -> None:
        self.config = config or DistillConfig()
        self.warm_start = warm_start
        self.seeds = [self.config.seed] if seeds is None else [int(s) for s in seeds]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}.")
        check_fits(student, dataset)
        self.fingerprint = dataset_fingerprint(dataset)  # of the dataset given: online rounds grow it
        self.offline_size = len(dataset)
        self.train_rows, self.val_rows, self.val_episodes = split or episode_split(
            dataset, self.config.val_fraction, derive(self.config.seed, "split")
        )
        self.students = [student] + [copy.deepcopy(student) for _ in self.seeds[1:]]
        self.stacked = len(self.seeds) > 1
        self.loss_module = checked_loss(loss_module, self.students, self.config)
        self.device = resolve_device(device)
        if compile:
            check_compile(self.device, len(self.seeds))
        self.compile = compile
        self.home = next(iter(student.encoder.parameters()), torch.empty(0)).device
        for s in self.students:
            s.head.to(self.device)
        self.loss_module.to(self.device)
        losses = self.loss_module.losses
        self._losses = compiled_step(losses) if compile else losses
        self.in_memory = in_memory
        #: after :meth:`finish`, per student the fidelity gate's report (see ``DistillConfig.gate``)
        self.fidelity: list[dict] = []
        self.use_dataset(dataset)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        # under torch.distributed every rank trains the same model; rank 0 alone writes
        self.writer = world()[0] == 0
        self.logger = make_logger(logger, self.out_dir) if self.writer else None
        self.progress = progress and self.writer
        self._hooks = Hooks()
        self._registered: dict[str, tuple[Any, dict | None]] = {}
        self._plan_pushes(student)
        self._reset_state()

    def register_op(self, dest: str, op: Callable, **kwargs) -> None:
        """Call ``op(..., **kwargs)`` at ``dest``, one of :data:`~torchrl_protopool.training.hooks.HOOKS`."""
        self._hooks.register(dest, op, **kwargs)

    def register_state(self, name: str, obj: Any, config: dict | None = None) -> None:
        """Save ``obj.state_dict()`` in every checkpoint under ``name``, and hand it back to
        ``obj.load_state_dict`` when :meth:`restore` resumes (as TorchRL's
        ``Trainer.register_module``); ``config``, recorded beside the run's settings."""
        if name in OWN_STATE:
            raise ValueError(f"{name!r} is a key of the distiller's own state: register under another name.")
        self._registered[name] = (obj, config)

    def restore(self, resume: bool = True) -> bool:
        """Take the run up from ``out_dir/checkpoint.pt`` (with ``resume``, when it exists),
        else initialise every student from its seed (with ``warm_start``: keep its weights);
        returns whether it resumed."""
        ckpt = self.checkpoint_path
        resumed = resume and ckpt is not None and ckpt.exists()
        with isolated_rng():  # each student seeds its initialisation: the caller's stream is left alone
            if resumed:
                self._restore(ckpt)
            else:
                self._reset_state()
                if not self.warm_start:
                    heads, movable = [s.head for s in self.students], self.movable_prototypes
                    initialise_heads(heads, self.seeds, self.dataset, self.config, self.train_rows, movable)
        to_stacked(self.loss_module, self.students)
        self._started = True
        return resumed

    def fit(self, resume: bool = True, until_epoch: int | None = None) -> list[dict]:
        """Train: :meth:`restore`, :meth:`run_epoch` until the schedule is done, :meth:`finish`.

        Args:
            resume: continue from the checkpoint (default) or, on a second call, from where
                this object stopped; ``False`` starts afresh.
            until_epoch: stop after this many epochs in total (as an interruption would);
                call ``fit`` again to continue.

        Returns:
            The history: per epoch, the loss terms and ``loss`` (the members' mean),
            ``member_loss``, ``epoch``, ``lr``, ``gumbel_scale``, ``gumbel_tau``, ``pushed``,
            ``reseeded`` (per member, the prototypes the collapse guard re-seeded).
        """
        with run_lock(self.out_dir if self.writer else None):  # one writer per run folder
            if not (self._started and resume):  # a second fit() on this object just continues
                self.restore(resume)
            cfg = self.config
            end = cfg.epochs if until_epoch is None else min(until_epoch, cfg.epochs)
            bar = tqdm(total=cfg.epochs, initial=self.epoch, desc="distill", unit="ep", disable=not self.progress)
            with bar:  # closed on an interruption too, before anyone prints after it
                while self.epoch < end:
                    stats = self.run_epoch()
                    bar.update(1)
                    bar.set_postfix(loss=f"{stats['loss']:.4f}")
            if self.epoch >= cfg.epochs:
                self.finish()
        return self.history

    def run_epoch(self) -> dict:
        """Train the next epoch of the schedule (:attr:`epoch`): its optimiser steps, the push
        if scheduled, validation, the kept model, the log and the checkpoint; returns its
        history row. Call :meth:`restore` first."""
        if not self._started:
            raise RuntimeError("run_epoch() continues a restored run: call restore() first.")
        e = self.epoch
        with isolated_rng():  # the epoch seeds its batches and noise: the caller's stream is left alone
            for student in self.students:
                student.train()
            scale, tau = self._set_epoch_schedules(e)
            lr = self.optimizer.param_groups[0]["lr"]
            self._hooks("pre_epoch", e)
            start = time.perf_counter()
            members = self.train_epoch(e)
            train_s = time.perf_counter() - start
            self.scheduler.step()
            self._hooks("post_steps", e)
            pushed, reseeded = self._push_scheduled(e)
            for i, (student, stats) in enumerate(zip(self.students, members, strict=True)):
                stats.update(self.validation_fidelity(student))
                self._keep_if_best(i, e, stats)
        stats = {k: sum(m[k] for m in members) / len(members) for k in members[0]}
        stats.update(member_loss=[m["loss"] for m in members], epoch=e, lr=lr, gumbel_scale=scale, gumbel_tau=tau)
        stats.update(pushed=pushed, reseeded=reseeded, train_s=train_s)
        self._record(stats)
        return stats

    def _push_scheduled(self, e: int) -> tuple[bool, list[int]]:
        """Push every student if epoch ``e`` is a push epoch; per student, the re-seeded count."""
        from_stacked(self.loss_module, self.students)
        pushed = e in self.push_epochs
        reseeded = [self.push(student.head) if pushed else 0 for student in self.students]
        if pushed:
            to_stacked(self.loss_module, self.students)
        return pushed, reseeded

    def _record(self, stats: dict) -> None:
        """Append the epoch's row to the history, log it, checkpoint, then the post_epoch ops."""
        self.history.append(stats)
        self.epoch += 1
        if self.logger is not None:
            for k, v in stats.items():
                if k.startswith(("loss", "val_")) or k in ("lr", "gumbel_scale", "gumbel_tau"):
                    self.logger.log_scalar(f"distill/{k}", float(v), step=stats["epoch"])
        self.save_checkpoint()
        self._hooks("post_epoch", stats)

    def keepable(self, epoch: int) -> bool:
        """Whether the run may keep epoch ``epoch``'s model: after the last push and in the
        frozen phase, on an epoch that pushed nothing (its prototypes are real states)."""
        return epoch >= self.first_keepable and epoch not in self.push_epochs

    @property
    def kept(self) -> list[tuple[float, dict] | None]:
        """Per member, ``(score, head state)`` of its best keepable epoch so far (the held-out
        fidelity, or minus the loss without held-out episodes), or ``None`` before one."""
        return self._kept

    def discard_kept(self) -> None:
        """Forget the kept epochs (a driver that trains on past the schedule keeps its own)."""
        self._kept = [None] * len(self.seeds)

    def finish(self) -> None:
        """Load each member's kept head (if any), move it home, write ``student.pt``,
        ``history.json`` and the fidelity gate's ``fidelity.json``."""
        for student, seed, best in zip(self.students, self.seeds, self._kept, strict=True):
            if best is not None:
                student.head.load_state_dict(best[1])
            student.head.to(self.home)
            student.eval()
            if self.out_dir is not None and self.writer:
                student.trained_on = self.fingerprint
                student.save(self.out_dir / ("student.pt" if not self.stacked else f"student_seed{seed}.pt"))
        to_stacked(self.loss_module, self.students)
        self.fidelity = self._gate()
        if self.out_dir is not None and self.writer:
            write_text_atomic(self.out_dir / "history.json", json.dumps(self.history, indent=2))
            if self.fidelity:
                write_text_atomic(self.out_dir / "fidelity.json", json.dumps(self.fidelity, indent=2))

    def adopt(self, head_state: dict, val_fidelity: float) -> None:
        """:meth:`finish` with ``head_state`` (of the same student, trained elsewhere on the
        same split: the size search's candidate) instead of the run's own best epoch, which
        the checkpoint keeps."""
        if self.stacked:
            raise ValueError("adopt() replaces the one student of a run; this run trains several seeds.")
        self._kept[0] = (val_fidelity, head_state)
        self.finish()

    def train_epoch(self, epoch: int) -> list[dict]:
        """One pass of optimiser steps over the training rows, seeded by ``epoch`` (no schedule,
        push or record: :meth:`run_epoch` adds those); per member, its mean loss terms and
        ``loss`` (their sum). Drivers that train past the schedule call it with epoch numbers
        of their own.
        Under ``torch.distributed`` each rank computes its slice of every global batch and
        the gradients are averaged by hand (the design notes say why), so the update is the
        one-process update of the whole batch."""
        if not any(p.requires_grad for p in self.loss_module.parameters()):
            raise ValueError(
                f"epoch {epoch}: this student has nothing left to train (its representation is frozen in the last "
                f"freeze_last={self.config.freeze_last} epochs, and its assignment and W are fixed): set freeze_last=0."
            )
        sums: torch.Tensor | float = 0.0  # [terms + total, members], weighted by the batch size
        names: list[str] = []
        n = 0
        batches = epoch_batches(self.train_rows, self.seeds, self.config.batch_size, epoch)
        torch.manual_seed(derive(self.seeds[0], "gumbel", epoch))
        rank, size_world = world()
        for index in batches:
            global_size = index.shape[-1]
            index = torch.tensor_split(index, size_world, dim=-1)[rank]  # this rank's slice
            terms = self._hooks("post_loss", self._batch_losses(index))
            member_total = sum(terms.values())
            check_finite(epoch, terms, member_total, self.config.lr)
            self.optimizer.zero_grad()
            size = index.shape[-1]
            # members share no parameter: each gets its own gradient
            (size * size_world / global_size * member_total.sum()).backward()
            if size_world > 1:
                average_gradients(self.loss_module.parameters())
            self.optimizer.step()
            self._hooks("post_optim")
            names = [*terms, "loss"]
            sums = sums + torch.stack([*terms.values(), member_total]).detach().reshape(len(names), -1) * size
            n += size
        return member_means(dict(zip(names, sums, strict=True)), n, len(self.seeds))

    def _batch_losses(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """The loss terms of one step: the stacked members through the vmapped forward; one
        student from plain tensors (no tensordict per step)."""
        if self.stacked:
            return {k: v for k, v in self.loss_module(self._data[index]).items() if k.startswith("loss_")}
        values = self._data.tensors(index[0])
        n_inputs = len(self.loss_module.student_network.in_keys)
        return self._losses(values[:n_inputs], *values[n_inputs:])

    def _set_epoch_schedules(self, e: int) -> tuple[float, float]:
        """The Gumbel scale and temperature of epoch ``e``, and the frozen phase."""
        cfg = self.config
        scale, tau = cfg.gumbel(e)
        if self.has_prototypes:
            for student in self.students:
                student.head.set_gumbel(scale, tau)
                student.head.freeze_representation(e >= cfg.epochs - cfg.freeze_last)
            to_stacked(self.loss_module, self.students)
        return scale, tau

    def push(self, head: PrototypeHead) -> int:
        """Push ``head``'s prototypes onto their nearest training states, then (with
        ``config.collapse_guard``) repair an assignment collapse
        (:func:`~torchrl_protopool.training.reseed_collapsed`); returns how many
        prototypes the guard re-seeded."""
        push_prototypes(head, self.dataset, allowed=self._allowed)
        if not self.config.collapse_guard:
            return 0
        return reseed_collapsed(head, self.dataset, allowed=self._allowed)

    def _keep_if_best(self, i: int, e: int, stats: dict) -> None:
        """Keep member ``i``'s head if epoch ``e`` is keepable and its best so far: the most
        faithful on the held-out episodes, else (none held out) the lowest loss."""
        if not self.keepable(e):
            return
        score = -stats["loss"] if "val_fidelity" not in stats else stats["val_fidelity"]
        if self._kept[i] is None or score > self._kept[i][0]:
            self._kept[i] = (score, {k: v.clone() for k, v in self.students[i].head.state_dict().items()})

    def validation_fidelity(self, student: StudentPolicy) -> dict[str, float]:
        """The student's agreement with the teacher on the held-out episodes, acting as a
        policy does (eval mode, hard assignment): ``val_accuracy`` (discrete) or ``val_mse``
        (continuous, per step and action dimension), and ``val_fidelity`` (higher is better:
        the accuracy, or minus the MSE); empty without held-out episodes."""
        return self._held_out.fidelity(student)

    def reference_error(self) -> float | None:
        """The held-out error of the fidelity gate's reference (an MLP head on the same
        latents, :meth:`~torchrl_protopool.training.validation.HeldOut.reference_error`),
        trained for ``config.gate.epochs``; ``None`` without held-out episodes. Seeded from
        ``config.seed``: the same value on every call."""
        if not self._held_out:
            return None
        return self._held_out.reference_error(
            self.student, self.train_rows, derive(self.config.seed, "reference"), self.config.gate.epochs
        )

    def _gate(self) -> list[dict]:
        """Per student, the fidelity gate's report (:mod:`~torchrl_protopool.training.gate`),
        warning for those far below the reference; empty without held-out episodes."""
        gate = self.config.gate
        if not self._held_out or not gate.enabled:
            return []
        reference = self.reference_error()
        return [self._held_out.judge(gate, student, reference) for student in self.students]

    def use_dataset(self, dataset: TeacherDataset, exclude: torch.Tensor | None = None) -> None:
        """Train on ``dataset`` (the one given, or it grown by appended rows: those all
        train), less the rows in ``exclude`` (never trained on nor pushed onto). Only the
        stored keys the loss reads are gathered (not frames, not observations), into memory
        once when they fit (see ``in_memory``)."""
        self.dataset = dataset
        # held-out rows are the offline dataset's; rows appended later (online rounds) all train
        rows = torch.cat(
            [self.train_rows[self.train_rows < self.offline_size], torch.arange(self.offline_size, len(dataset))]
        )
        self.train_rows = rows if exclude is None or not len(exclude) else rows[~torch.isin(rows, exclude)]
        self._allowed = torch.zeros(len(dataset), dtype=torch.bool)
        self._allowed[self.train_rows] = True
        self._held_out = HeldOut(dataset, self.val_rows, self.device)
        keys = self.loss_module.in_keys
        if self.stacked:  # the vmapped loss takes a [members, batch] tensordict
            self._data = dataset.reader(keys)
        else:
            self._data = dataset.batch_rows(keys, self.device, self.in_memory)

    @property
    def student(self) -> StudentPolicy:
        """The (first) student."""
        return self.students[0]

    def _plan_pushes(self, student: StudentPolicy) -> None:
        # prototype machinery only where there are prototypes that move (not PW-Net, not BC-MLP)
        self.has_prototypes = isinstance(student.head, PrototypeHead)
        self.movable_prototypes = self.has_prototypes and student.head.train_prototypes
        #: the epochs that push, and the first epoch :meth:`keepable` may accept
        self.push_epochs, self.first_keepable = push_plan(
            self.config, self.movable_prototypes, getattr(student, "push_at_end_only", False)
        )

    def _reset_state(self) -> None:
        cfg = self.config
        # fused: one kernel per step for all the head's parameters (they are small and many)
        self.optimizer = torch.optim.Adam(
            self.loss_module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=cfg.lr_gamma)
        self.history: list[dict] = []
        self._kept: list[tuple[float, dict] | None] = [None] * len(self.seeds)
        self.epoch = 0
        self._started = False

    @property
    def checkpoint_path(self) -> Path | None:
        return self.out_dir / "checkpoint.pt" if self.out_dir is not None else None

    def settings(self) -> dict:
        """What the run's checkpoint records as its settings: a resume must match them."""
        return {
            "distill": self.config.to_dict(),
            "seeds": self.seeds,
            "student": self.student.student_config(),
            "dataset": self.fingerprint,
            # the coefficients the loss applies: a default that changes between releases, or a
            # loss module passed in, would otherwise resume a run under other ones unnoticed
            "loss": dict(self.loss_module.coeffs),
            **{name: config for name, (_, config) in self._registered.items() if config is not None},
        }

    def state_dict(self) -> dict:
        """The run's state as its checkpoint holds it: :data:`OWN_STATE`, and the registered states."""
        own = (self.val_episodes, [s.head.state_dict() for s in self.students], self.optimizer.state_dict(),
               self.scheduler.state_dict(), self.epoch, self.history, self._kept)  # fmt: skip
        state = dict(zip(OWN_STATE, own, strict=True))
        return state | {name: obj.state_dict() for name, (obj, _) in self._registered.items()}

    def save_checkpoint(self) -> None:
        """Write ``out_dir/checkpoint.pt`` atomically (rank 0 only; nothing without ``out_dir``)."""
        if self.checkpoint_path is not None and self.writer:
            save_checkpoint(self.checkpoint_path, "distiller", self.settings(), self.state_dict())

    def _restore(self, path: Path) -> None:
        ckpt = load_checkpoint(path, "distiller", required=("heads", "optimizer", "scheduler", "epoch"))
        changed = changed_settings(ckpt.config, self.settings())
        if changed:
            raise CheckpointError(
                f"{path} was trained with other settings ({changed}): resume with the same ones (only "
                f"{', '.join(RESUMABLE_CHANGES)} may change), start over (fit(resume=False), `--restart`), or use "
                "another out_dir."
            )
        state = ckpt.state
        for student, head in zip(self.students, state["heads"], strict=True):
            student.head.load_state_dict(head)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.epoch, self.history, self._kept = state["epoch"], state["history"], state["best"]
        for name, (obj, _) in self._registered.items():
            if name in state:
                obj.load_state_dict(state[name])
