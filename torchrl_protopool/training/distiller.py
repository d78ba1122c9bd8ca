"""The distillation loop over a teacher dataset on disk."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger
from tqdm.auto import tqdm

from torchrl_protopool.checkpoint import load_checkpoint, save_checkpoint
from torchrl_protopool.data.teacher_dataset import TeacherDataset
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.objectives.distillation import PrototypeDistillationLoss
from torchrl_protopool.training.init import init_prototypes
from torchrl_protopool.training.projection import project_prototypes
from torchrl_protopool.training.schedules import GumbelSchedule, ProjectionSchedule

__all__ = ["DistillConfig", "Distiller", "NonFiniteLossError"]


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or infinite during distillation."""


@dataclass
class DistillConfig:
    """Training hyperparameters; defaults are the reference's (Pong: lr_gamma 0.97).

    ``freeze_last`` epochs at the end train only the slot assignment and W (prototypes and
    φ frozen); the kept model is the lowest-train-loss epoch among the epochs after the last
    projection and in that frozen phase (so its prototypes are real training states).
    """

    epochs: int = 100
    batch_size: int = 32
    lr: float = 0.01
    weight_decay: float = 1e-8
    lr_gamma: float = 0.97
    freeze_last: int = 20
    init: str = "kmeans"
    distill: str | None = None  # "ce" / "kl" (discrete), "mse" (continuous); None: ce / mse
    seed: int = 0
    gumbel: GumbelSchedule = field(default_factory=GumbelSchedule)
    projection: ProjectionSchedule = field(default_factory=ProjectionSchedule)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DistillConfig:
        d = dict(d)
        d["gumbel"] = GumbelSchedule(**d.get("gumbel", {}))
        d["projection"] = ProjectionSchedule(**d.get("projection", {}))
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


class Distiller:
    """Distil a teacher dataset into a prototype student.

    Epochs over the replay buffer (``SamplerWithoutReplacement``) with Adam and an
    exponential LR decay; the Gumbel schedule sharpens the slot assignment; prototypes are
    projected onto real states on the projection schedule; the last ``freeze_last`` epochs
    train only the assignment and W. After each epoch a checkpoint is written atomically
    to ``out_dir/checkpoint.pt``, so :meth:`fit` resumes where an interrupted run stopped
    and ends with the same weights as an uninterrupted one (each epoch is seeded from
    ``seed`` and its number).

    Args:
        student: the student to train (its head is re-initialised from ``config.seed``).
        dataset: the teacher dataset.
        config: hyperparameters, see :class:`DistillConfig`.

    Keyword Args:
        loss_module: defaults to ``PrototypeDistillationLoss(student)``.
        out_dir: where checkpoints, logs, ``history.json`` and ``student.pt`` go.
        logger: ``"csv"`` (default), ``"tensorboard"``, a torchrl ``Logger``, or ``None``.
        progress: show a tqdm bar.

    Examples:
        >>> distiller = Distiller(student, dataset, DistillConfig(epochs=30), out_dir="runs/s0")
        >>> history = distiller.fit()
        >>> history[-1]["loss"] < history[0]["loss"]
        True
    """

    def __init__(
        self,
        student: StudentPolicy,
        dataset: TeacherDataset,
        config: DistillConfig | None = None,
        *,
        loss_module: PrototypeDistillationLoss | None = None,
        out_dir: str | Path | None = None,
        logger: str | Logger | None = "csv",
        progress: bool = True,
    ) -> None:
        self.student, self.dataset = student, dataset
        self.config = config or DistillConfig()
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
        self.loss_module = loss_module or PrototypeDistillationLoss(student, distill=self.config.distill)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.logger = _make_logger(logger, self.out_dir)
        self.progress = progress
        cfg = self.config
        head = student.head
        # prototype machinery only where there are prototypes that move (not PW-Net, not BC-MLP)
        self.prototype_head = head if isinstance(head, PrototypeHead) else None
        self.movable_prototypes = self.prototype_head is not None and head.train_prototypes
        schedule = cfg.projection.epochs(cfg.epochs, cfg.freeze_last)
        self.projection_epochs = set(schedule) if self.movable_prototypes else set()
        last_projection = max(self.projection_epochs, default=-1)
        self.best_from = max(last_projection + 1, cfg.epochs - cfg.freeze_last)
        self._reset_state()

    def _reset_state(self) -> None:
        cfg = self.config
        self.optimizer = torch.optim.Adam(self.student.head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=cfg.lr_gamma)
        self.history: list[dict] = []
        self.best: tuple[float, dict] | None = None
        self.epoch = 0
        self._started = False

    def _start(self, resume: bool) -> None:
        """Restore the checkpoint, or initialise the student from the seed."""
        ckpt = self.checkpoint_path
        if resume and ckpt is not None and ckpt.exists():
            self._restore(ckpt)
        else:
            self._reset_state()
            torch.manual_seed(self.config.seed)
            self.student.head.reset_parameters()
            if self.movable_prototypes:
                init_prototypes(self.student.head, self.dataset, self.config.init, self.config.seed)
        self._started = True

    @property
    def checkpoint_path(self) -> Path | None:
        return self.out_dir / "checkpoint.pt" if self.out_dir is not None else None

    def _state(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "student": self.student.student_config(),
            "head": self.student.head.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "history": self.history,
            "best_loss": self.best[0] if self.best else None,
            "best_head": self.best[1] if self.best else None,
        }

    def _restore(self, path: Path) -> None:
        ckpt = load_checkpoint(
            path, required=("head", "optimizer", "scheduler", "epoch"), what="distillation checkpoint"
        )
        if ckpt.get("student") != self.student.student_config():
            raise ValueError(
                f"checkpoint {path} is of a student {ckpt.get('student')}, not {self.student.student_config()}: "
                "use another out_dir or the same student settings."
            )
        self.student.head.load_state_dict(ckpt["head"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epoch, self.history = ckpt["epoch"], ckpt["history"]
        self.best = (ckpt["best_loss"], ckpt["best_head"]) if ckpt.get("best_head") is not None else None

    def _train_epoch(self) -> dict:
        sums: dict[str, float] = {}
        n = 0
        # a fresh sampler per epoch: its permutation then comes from this epoch's seed only
        for batch in self.dataset.batches(self.config.batch_size):
            losses = self.loss_module(batch)
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            if not torch.isfinite(total):
                bad = [k for k, v in losses.items() if not torch.isfinite(v)]
                raise NonFiniteLossError(
                    f"epoch {self.epoch}: {bad} became non-finite; lower the learning rate "
                    f"(lr={self.config.lr}) or check the dataset with TeacherDataset.check_finite()."
                )
            self.optimizer.zero_grad()
            total.backward()
            self.optimizer.step()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + v.item() * len(batch)
            sums["loss"] = sums.get("loss", 0.0) + total.item() * len(batch)
            n += len(batch)
        return {k: v / n for k, v in sums.items()}

    def fit(self, resume: bool = True, until_epoch: int | None = None) -> list[dict]:
        """Train, resuming from ``out_dir/checkpoint.pt`` if it exists and ``resume``.

        Args:
            resume: continue from the checkpoint (default) or, on a second call, from where
                this object stopped; ``False`` starts afresh.
            until_epoch: stop after this many epochs in total (as an interruption would);
                call ``fit`` again to continue.

        Returns:
            One dict of mean loss terms (plus ``epoch``, ``lr``, ``gumbel_scale``,
            ``gumbel_tau``, ``projected``) per epoch trained so far.
        """
        cfg = self.config
        ckpt = self.checkpoint_path
        if not (self._started and resume):  # a second fit() on this object just continues
            self._start(resume)
        end = cfg.epochs if until_epoch is None else min(until_epoch, cfg.epochs)
        bar = tqdm(total=cfg.epochs, initial=self.epoch, desc="distill", unit="ep", disable=not self.progress)
        self.student.train()
        while self.epoch < end:
            e = self.epoch
            torch.manual_seed(cfg.seed * 1_000_003 + e)
            scale, tau = cfg.gumbel(e)
            if self.prototype_head is not None:
                self.prototype_head.set_gumbel(scale, tau)
                self.prototype_head.freeze_representation(e >= cfg.epochs - cfg.freeze_last)
            lr = self.optimizer.param_groups[0]["lr"]
            stats = self._train_epoch()
            self.scheduler.step()
            projected = e in self.projection_epochs
            if projected:
                project_prototypes(self.prototype_head, self.dataset)
            stats.update(epoch=e, lr=lr, gumbel_scale=scale, gumbel_tau=tau, projected=projected)
            self.history.append(stats)
            if e >= self.best_from and not projected and (self.best is None or stats["loss"] < self.best[0]):
                self.best = (stats["loss"], {k: v.clone() for k, v in self.student.head.state_dict().items()})
            self.epoch += 1
            if self.logger is not None:
                for k, v in stats.items():
                    if k.startswith("loss") or k in ("lr", "gumbel_scale", "gumbel_tau"):
                        self.logger.log_scalar(f"distill/{k}", float(v), step=e)
            if ckpt is not None:
                save_checkpoint(self._state(), ckpt)
            bar.update(1)
            bar.set_postfix(loss=f"{stats['loss']:.4f}")
        bar.close()
        if self.epoch >= cfg.epochs:
            self._finish()
        return self.history

    def _finish(self) -> None:
        if self.best is not None:
            self.student.head.load_state_dict(self.best[1])
        self.student.eval()
        if self.out_dir is not None:
            self.student.save(self.out_dir / "student.pt")
            (self.out_dir / "history.json").write_text(json.dumps(self.history, indent=2))
