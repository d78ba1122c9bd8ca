"""Automatic pool sizing: the smallest Shared-PW-Net pool about as faithful as an MLP head.

:class:`PoolSizeSearch` tries pool sizes smallest first (by default ``P`` doubling from the
number of actions, each with ``S`` = 2 then 3 slots per action), each candidate trained by the
ordinary :class:`~torchrl_protopool.training.Distiller` on the distillation schedule
compressed to a few epochs, and stops at the first candidate whose held-out fidelity is within
a tolerance of the fidelity gate's reference (an MLP head on the same latents, scored on the
same held-out episodes; measured once). That size is then trained with the full schedule, as an
ordinary distillation run (its checkpoint, resume, fidelity gate and ``student.pt`` where they
always are: :func:`~torchrl_protopool.workflows.distill_run` with ``size=SizeSearchConfig(...)``);
when that run comes out less faithful on the held-out episodes than the candidate that chose
its size (it happens: a different length of schedule, another draw of the Gumbel noise), the
candidate's head is kept instead (:meth:`PoolSizeSearch.keep_more_faithful`).

Candidates of different sizes have parameters of different shapes, so they cannot share the
vmapped forward that trains several seeds of one student together: they train one after the
other. After each one, ``size_search.json`` is rewritten atomically (the reference, then per
candidate ``prototypes``, ``slots``, ``val_accuracy`` or ``val_mse``, ``reference``,
``within_tolerance``, ``seconds``, ``epochs`` and why it stopped), so a search killed half-way
resumes at the candidate it was in (from that candidate's own checkpoint), and ends as an
uninterrupted search does.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_protopool.checkpoint import CheckpointError, write_text_atomic
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import run_episodes
from torchrl_protopool.distributed import world
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training.config import DistillConfig, dataset_fingerprint
from torchrl_protopool.training.distiller import Distiller
from torchrl_protopool.training.gate import ClosedLoopGate, FidelityGate, LowFidelityWarning

__all__ = ["SEARCH_FILE", "PoolSizeSearch", "SizeSearchConfig"]

#: the search's record in its run folder (the curve, rewritten after every candidate)
SEARCH_FILE = "size_search.json"


def _search_tolerance() -> FidelityGate:
    return FidelityGate(ratio=2.0, accuracy_gap=0.02, mse_gap=0.0005)


@dataclass(frozen=True)
class SizeSearchConfig:
    """Which pool sizes :class:`PoolSizeSearch` tries, and how it judges them.

    The candidates, smallest first, are every ``P`` of ``prototypes`` (default: doubling from
    the number of actions, at least 2, up to ``max_prototypes``; by default ``max(64, 8·N)``
    for N actions or action dimensions, so that a many-dimension teacher gets pools of several
    prototypes per dimension), each with every ``S`` of ``slots``. A candidate trains the
    distillation schedule compressed to ``epochs`` (see :meth:`PoolSizeSearch.candidate_config`)
    and stops early once it is within tolerance at an
    epoch the run may keep (after the last push), or when its held-out fidelity over those
    epochs, still short of it, has not improved for ``patience`` of them.

    A candidate is within tolerance when ``tolerance``, a
    :class:`~torchrl_protopool.training.FidelityGate`, passes it against the reference: its
    held-out error (1 − accuracy, or MSE) is at most ``max(ratio × the reference's,
    the reference's + gap)``. The default (ratio 2, gaps 0.02 of accuracy and 0.0005 of MSE)
    is tighter than the warning gate's, so a size that passes the search passes the warning
    too; the benchmarks page shows what the tolerance and ``epochs`` were chosen on.

    Examples:
        >>> SizeSearchConfig(max_prototypes=16).candidates(num_actions=4)
        [(4, 2), (4, 3), (8, 2), (8, 3), (16, 2), (16, 3)]
    """

    slots: tuple[int, ...] = (2, 3)
    prototypes: tuple[int, ...] | None = None
    max_prototypes: int | None = None
    epochs: int = 50
    patience: int = 5
    tolerance: FidelityGate = field(default_factory=_search_tolerance)
    # with an env (PoolSizeSearch(env_factory=)), a candidate within tolerance must also pass
    # this in that many episodes of it and of the teacher (0: judged offline only)
    closed_loop: ClosedLoopGate = field(default_factory=ClosedLoopGate)
    closed_loop_episodes: int = 5

    def __post_init__(self) -> None:
        sizes = [*self.slots, *(self.prototypes or ()), self.max_prototypes or 1, self.epochs, self.patience]
        if not self.slots or self.prototypes == () or min(sizes) < 1:
            raise ValueError(f"the size search needs sizes, epochs and patience of at least 1, got {self}.")

    def largest_pool(self, num_actions: int) -> int:
        """``max_prototypes``, or its default for ``num_actions``: ``max(64, 8·N)``."""
        return self.max_prototypes if self.max_prototypes is not None else max(64, 8 * num_actions)

    def candidates(self, num_actions: int) -> list[tuple[int, int]]:
        """The ``(P, S)`` tried for a teacher with ``num_actions`` actions, smallest first."""
        if self.prototypes is not None:
            sizes = sorted(set(self.prototypes))
        else:
            start, cap = max(2, num_actions), self.largest_pool(num_actions)
            if start > cap:
                raise ValueError(f"max_prototypes={cap} is below the start of the search ({start}).")
            sizes = [start * 2**i for i in range(64) if start * 2**i <= cap]
        return [(p, s) for p in sizes for s in sorted(set(self.slots))]


class PoolSizeSearch:
    """Find the smallest Shared-PW-Net pool within tolerance of an MLP head.

    :meth:`search` trains the candidates of ``sizing`` in order (see
    :class:`SizeSearchConfig`) and returns the first within tolerance, or, when none is,
    the most faithful one with a :class:`~torchrl_protopool.training.LowFidelityWarning`,
    without touching the caller's ``torch`` random state. The chosen size's full run is an
    ordinary :class:`Distiller` run in ``out_dir``, after which :meth:`keep_more_faithful`
    compares it with the candidate; :func:`~torchrl_protopool.workflows.distill_run` does both.

    Args:
        teacher: the wrapped teacher the students are built on.
        dataset: its dataset; ``config.val_fraction`` of its episodes are held out to judge
            the candidates (it must be above 0).
        config: the full run's settings; the candidates train them compressed
            (:meth:`candidate_config`).
        sizing: the candidates and the tolerance (default: :class:`SizeSearchConfig`).

    Keyword Args:
        out_dir: the run folder: ``size_search.json``, each candidate's run under
            ``size_search/P<P>-S<S>/`` and the final run's files (``student.pt``, ...).
        logger: accepted for the workflow's sake; the candidates log nothing.
        progress: a tqdm bar over the candidates.
        device: where the heads train (as :class:`Distiller`'s).
        in_memory: as :class:`Distiller`'s.
        compile: as :class:`Distiller`'s (each candidate compiles its own step).
        env_factory: an env of the teacher: a candidate within tolerance offline is then also
            played against the teacher (``sizing.closed_loop``, ``closed_loop_episodes``), and
            counts as within tolerance only if it does not fall short there.
        warn: a :class:`LowFidelityWarning` when no candidate came within tolerance (``False``:
            the record says so, no warning; :func:`~torchrl_protopool.workflows.distill_run`
            passes it where the student it trains is then judged in the env).

    Attributes:
        reference: the reference's held-out metric (``"accuracy"`` or ``"mse"``), ``value``
            and ``error``, once measured.
        candidates: one record per finished candidate (the rows of ``size_search.json``).
        chosen: the chosen ``(P, S)``, once the search is over.
        kept: after :meth:`keep_more_faithful`, whether the student is the chosen
            candidate's head or its full run's, with both held-out fidelities.

    Examples:
        >>> config = DistillConfig(epochs=4, freeze_last=1, val_fraction=0.5)
        >>> sizing = SizeSearchConfig(prototypes=(4,), slots=(2,), epochs=2)
        >>> search = PoolSizeSearch(teacher, dataset, config, sizing, out_dir="runs/auto", progress=False)
        >>> search.search()
        (4, 2)
        >>> [c["prototypes"] for c in search.candidates], search.reference["metric"]
        ([4], 'accuracy')
    """

    def __init__(
        self,
        teacher: Teacher,
        dataset: TeacherDataset,
        config: DistillConfig | None = None,
        sizing: SizeSearchConfig | None = None,
        *,
        out_dir: str | Path | None = None,
        logger: str | Logger | None = "csv",
        progress: bool = True,
        device: torch.device | str | None = None,
        in_memory: bool | None = None,
        compile: bool = False,
        env_factory: Callable[[], EnvBase] | None = None,
        warn: bool = True,
    ) -> None:
        self.teacher, self.dataset, self.warn = teacher, dataset, warn
        self.config = config or DistillConfig()
        self.sizing = sizing or SizeSearchConfig()
        if self.config.val_fraction <= 0:
            raise ValueError("the size search judges candidates on held-out episodes: set val_fraction above 0.")
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.logger, self.progress, self.device, self.in_memory = logger, progress, device, in_memory
        self.compile = compile
        self.writer = world()[0] == 0  # under torch.distributed rank 0 alone writes
        self.reference: dict | None = None
        self.candidates: list[dict] = []
        self.chosen: tuple[int, int] | None = None
        self.kept: dict | None = None
        self._heads: dict[tuple[int, int], tuple[float, dict] | None] = {}  # each candidate's kept head
        self.env_factory = env_factory
        self._teacher_episodes: dict[int, dict] = {}  # the closed-loop gate's batches of the teacher

    @property
    def path(self) -> Path | None:
        """``out_dir/size_search.json``."""
        return self.out_dir / SEARCH_FILE if self.out_dir is not None else None

    def candidate_config(self) -> DistillConfig:
        """The candidates' settings: ``config`` with its schedule compressed to
        ``sizing.epochs`` (when shorter): ``freeze_last``, the push schedule, the Gumbel
        warm-up and temperature steps scaled by ``sizing.epochs / config.epochs``, the LR
        decay raised to its inverse (the same decay over the run); the gate off (the search
        measures the reference once, and judges the candidates itself)."""
        cfg = dataclasses.replace(self.config, gate=dataclasses.replace(self.config.gate, enabled=False))
        if self.sizing.epochs >= cfg.epochs:
            return cfg
        f = self.sizing.epochs / cfg.epochs
        push, gumbel = cfg.push, cfg.gumbel
        return dataclasses.replace(
            cfg,
            epochs=self.sizing.epochs,
            freeze_last=min(round(cfg.freeze_last * f), self.sizing.epochs - 1),
            lr_gamma=cfg.lr_gamma ** (1 / f),
            push=dataclasses.replace(
                push,
                start=round(push.start * f),
                every=max(1, round(push.every * f)),
                stop=None if push.stop is None else round(push.stop * f),
            ),
            gumbel=dataclasses.replace(
                gumbel, warmup=round(gumbel.warmup * f), tau_every=max(1, round(gumbel.tau_every * f))
            ),
        )

    def _settings(self) -> dict:
        """What a resumed search must share with the one that wrote ``size_search.json``."""
        settings = {
            "search": asdict(self.sizing),
            "candidate": self.candidate_config().to_dict(),
            "dataset": dataset_fingerprint(self.dataset),
        }
        return json.loads(json.dumps(settings))  # tuples as lists, as read back from the file

    @property
    def record(self) -> dict:
        """What ``size_search.json`` holds: ``settings``, ``reference``, ``candidates`` and
        ``chosen`` (``{"prototypes": P, "slots": S}``, or ``None`` before the search ends)."""
        chosen = None if self.chosen is None else dict(zip(("prototypes", "slots"), self.chosen, strict=True))
        return {
            "settings": self._settings(),
            "reference": self.reference,
            "candidates": self.candidates,
            "chosen": chosen,
            "kept": self.kept,
        }

    def _save(self) -> None:
        if self.path is not None and self.writer:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.path, json.dumps(self.record, indent=2))

    def _restore(self) -> None:
        """Take up the search ``size_search.json`` records, refusing one of other settings."""
        try:
            saved = json.loads(self.path.read_text())
        except json.JSONDecodeError as err:
            raise CheckpointError(
                f"{self.path} is not valid JSON ({err}): start over (resume=False, `--restart`)."
            ) from err
        ours = self._settings()
        changed = sorted(k for k in ours if saved.get("settings", {}).get(k) != ours[k])
        if changed:
            raise CheckpointError(
                f"{self.path} records a size search with other {', '.join(changed)} settings: search with the same "
                "ones, start over (resume=False, `--restart`), or use another out_dir."
            )
        self.reference, self.candidates = saved["reference"], saved["candidates"]
        chosen = saved.get("chosen")
        self.chosen = None if chosen is None else (chosen["prototypes"], chosen["slots"])

    def search(self, resume: bool = True, until_candidate: int | None = None) -> tuple[int, int] | None:
        """Train the candidates not finished yet, smallest first, until one is within tolerance.

        Args:
            resume: take up the search ``size_search.json`` records, and the candidate it was
                in from that candidate's checkpoint; ``False`` starts afresh.
            until_candidate: stop after this many candidates in total (as an interruption
                would); call :meth:`search` again to continue.

        Returns:
            The chosen ``(P, S)``, or ``None`` when ``until_candidate`` stopped it first.
        """
        with run_lock(self.out_dir if self.writer else None):
            if resume and self.path is not None and self.path.is_file():
                self._restore()
            else:
                self.reference, self.candidates, self.chosen = None, [], None
            queue = self.sizing.candidates(self.teacher.num_actions)
            bar = tqdm(total=len(queue), initial=len(self.candidates), desc="size search", disable=not self.progress)
            while self.chosen is None and (until_candidate is None or len(self.candidates) < until_candidate):
                record = self._train_candidate(*queue[len(self.candidates)], resume)
                self.candidates.append(record)
                if record["within_tolerance"] or len(self.candidates) == len(queue):
                    self.chosen = self._choice()
                self._save()
                bar.update(1)
                bar.set_postfix(size=f"P{record['prototypes']}-S{record['slots']}", within=record["within_tolerance"])
            bar.close()
        self._warn_if_none_within()
        return self.chosen

    def keep_more_faithful(self, distiller: Distiller) -> dict:
        """After the chosen size's full run (``distiller``, finished in ``out_dir``), keep the
        chosen candidate's head instead when it was the more faithful of the two on the
        held-out episodes; the choice is recorded as :attr:`kept` (``from``: ``"candidate"``
        or ``"final run"``, and both held-out fidelities). Call it after the chosen size's run
        (:func:`~torchrl_protopool.workflows.distill_run` does)."""
        if self.chosen is None:
            raise ValueError("keep_more_faithful() compares the chosen size's candidate: call search() first.")
        own = distiller.kept[0]
        candidate = self._candidate_head(*self.chosen)
        adopt = candidate is not None and own is not None and candidate[0] > own[0]
        if adopt:
            distiller.adopt(candidate[1], candidate[0])
        self.kept = {
            "from": "candidate" if adopt else "final run",
            "candidate_val_fidelity": None if candidate is None else candidate[0],
            "final_val_fidelity": None if own is None else own[0],
        }
        self._save()
        return self.kept

    def _candidate_head(self, prototypes: int, slots: int) -> tuple[float, dict] | None:
        """``(val_fidelity, head state)`` of a candidate's kept epoch: from this search, else
        from the candidate's checkpoint (a resumed search); ``None`` when neither has it."""
        if (prototypes, slots) not in self._heads and self.out_dir is not None:
            distiller = self._candidate_distiller(prototypes, slots)
            if distiller.restore():
                self._heads[prototypes, slots] = distiller.kept[0]
        return self._heads.get((prototypes, slots))

    def _student(self, prototypes: int, slots: int) -> SharedPWNet:
        with isolated_rng():  # its initial weights draw from torch's generator (the Distiller re-draws them)
            return SharedPWNet(self.teacher, prototypes, slots)

    def _candidate_distiller(self, prototypes: int, slots: int) -> Distiller:
        folder = self.out_dir / "size_search" / f"P{prototypes}-S{slots}" if self.out_dir is not None else None
        return Distiller(
            self._student(prototypes, slots),
            self.dataset,
            self.candidate_config(),
            out_dir=folder,
            logger=None,
            progress=False,
            device=self.device,
            in_memory=self.in_memory,
            compile=self.compile,
        )

    def _train_candidate(self, prototypes: int, slots: int, resume: bool) -> dict:
        """Train one candidate epoch by epoch until :meth:`_stop` says why it stops."""
        distiller = self._candidate_distiller(prototypes, slots)
        if self.reference is None:
            self._measure_reference(distiller)
        start = time.perf_counter()
        with run_lock(distiller.out_dir if self.writer else None):
            distiller.restore(resume)  # the candidate's checkpoint, or its initialisation
            while (stopped := self._stop(distiller)) is None:
                distiller.run_epoch()
            if distiller.epoch >= distiller.config.epochs:
                distiller.finish()  # its files, as a whole run leaves them
        self._heads[prototypes, slots] = distiller.kept[0]
        kept = self._kept_values(distiller)
        fidelity = max(kept or [h["val_fidelity"] for h in distiller.history])
        metric = "val_accuracy" if self.teacher.discrete else "val_mse"
        record = {
            "prototypes": prototypes,
            "slots": slots,
            metric: fidelity if self.teacher.discrete else -fidelity,
            "reference": self.reference["value"],
            "within_tolerance": bool(kept) and self._within(max(kept)),
        }
        if record["within_tolerance"] and self.env_factory is not None and self.sizing.closed_loop_episodes:
            offline_error = 1 - fidelity if self.teacher.discrete else -fidelity
            record["closed_loop"] = self._closed_loop(distiller, offline_error)  # offline was the fast filter
            record["within_tolerance"] = record["closed_loop"]["passed"]
        return record | {"seconds": time.perf_counter() - start, "epochs": distiller.epoch, "stopped": stopped}

    def _closed_loop(self, distiller: Distiller, offline_error: float) -> dict:
        """The candidate (its kept head) and the teacher in the env, judged by ``sizing.closed_loop``
        (its drift against ``offline_error``, its held-out error)."""
        if distiller.epoch < distiller.config.epochs:
            distiller.finish()  # its kept head into its student, at home

        def play(n: int, batch: int) -> tuple[dict, dict]:
            seed = ClosedLoopGate.batch_seed(self.config.seed, batch)
            if batch not in self._teacher_episodes:  # the same for every candidate: played once
                self._teacher_episodes[batch] = run_episodes(self.env_factory, self.teacher.actor, n, seed=seed)
            return self._teacher_episodes[batch], run_episodes(
                self.env_factory, distiller.student, n, seed=seed, teacher=self.teacher
            )

        return self.sizing.closed_loop.judge_in_env(play, self.sizing.closed_loop_episodes, offline_error)[2]

    def _measure_reference(self, distiller: Distiller) -> None:
        """The reference's held-out error, measured once for the whole search (and saved)."""
        error = distiller.reference_error()
        discrete = self.teacher.discrete
        worst = self.sizing.tolerance.bound(discrete, error)
        self.reference = {
            "metric": "accuracy" if discrete else "mse",
            "value": 1 - error if discrete else error,
            "error": error,
            "bound": 1 - worst if discrete else worst,  # the least accuracy / most MSE within tolerance
            "model": "MLP head (50, 50) on the same latents",
        }
        self._save()

    def _within(self, fidelity: float) -> bool:
        """Whether a held-out ``val_fidelity`` is within tolerance of the reference."""
        error = 1 - fidelity if self.teacher.discrete else -fidelity
        return error <= self.sizing.tolerance.bound(self.teacher.discrete, self.reference["error"])

    @staticmethod
    def _kept_values(distiller: Distiller) -> list[float]:
        """The held-out fidelities of the epochs whose model the run may keep (after the last
        push, as :class:`Distiller` keeps them: their prototypes are real states), and of the
        last epoch once the schedule is done."""
        history = distiller.history
        kept = [h["val_fidelity"] for h in history if distiller.keepable(h["epoch"])]
        done = distiller.epoch >= distiller.config.epochs
        return kept or ([history[-1]["val_fidelity"]] if done else [])

    def _stop(self, distiller: Distiller) -> str | None:
        """Why a candidate stops after the epochs it has trained, or ``None`` to train on:
        within tolerance at a keepable epoch, its schedule done, or no improvement of its best
        held-out fidelity among the keepable epochs for ``patience`` of them.

        Only the epochs the run may keep count: before them the prototypes are still pushed
        every epoch or two and the held-out fidelity swings, and sizes would be compared on
        half-trained models."""
        kept = self._kept_values(distiller)
        if kept and self._within(max(kept)):
            return "within tolerance"
        if distiller.epoch >= distiller.config.epochs:
            return "schedule done"
        if kept and len(kept) - 1 - kept.index(max(kept)) >= self.sizing.patience:
            return "no improvement"
        return None

    def _choice(self) -> tuple[int, int]:
        """The first candidate within tolerance, else the most faithful one."""
        within = [c for c in self.candidates if c["within_tolerance"]]
        if within:
            return within[0]["prototypes"], within[0]["slots"]
        best = max(self.candidates, key=lambda c: c["val_accuracy"] if "val_accuracy" in c else -c["val_mse"])
        return best["prototypes"], best["slots"]

    def _warn_if_none_within(self) -> None:
        """Warn when the search chose its most faithful candidate, none being within tolerance:
        each time it is taken up too (a resumed search says what the first run said)."""
        if not self.warn or self.chosen is None or any(c["within_tolerance"] for c in self.candidates):
            return
        (best,) = [c for c in self.candidates if (c["prototypes"], c["slots"]) == self.chosen]
        metric, last = self.reference["metric"], self.candidates[-1]
        held = " and held in the env" if any("closed_loop" in c for c in self.candidates) else ""
        warnings.warn(
            LowFidelityWarning(
                f"no pool up to P{last['prototypes']}-S{last['slots']} came within tolerance of the MLP head's "
                f"held-out {metric} ({self.reference['value']:.4g}){held}: chose the most faithful, "
                f"P{best['prototypes']}-S{best['slots']} ({best['val_' + metric]:.4g}). Allow larger pools "
                "(max_prototypes, --max-prototypes), train candidates longer, or follow with online rounds (--online)."
            ),
            stacklevel=4,
        )
