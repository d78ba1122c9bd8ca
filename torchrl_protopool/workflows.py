"""The distillation workflow, written once: the pool's size (fixed, or searched), the training
(offline, or with online rounds), the more faithful of the size search's candidate and its full
run, the fidelity gate, the evaluation, the run folder.

``protopool distill`` and ``protopool demo`` both call :func:`distill_run`; so can a script.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger

from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.distributed import world
from torchrl_protopool.evaluation import evaluate, return_ratio
from torchrl_protopool.explain import plot_online_rounds, plot_size_search
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.runs import write_run
from torchrl_protopool.seeding import isolated_rng
from torchrl_protopool.training import (
    ClosedLoopGate,
    DistillConfig,
    Distiller,
    OnlineConfig,
    OnlineDistiller,
    PoolSizeSearch,
    SizeSearchConfig,
)
from torchrl_protopool.training.sizing import SEARCH_FILE

__all__ = ["DistillRun", "distill_run"]


@dataclass
class DistillRun:
    """What :func:`distill_run` leaves: the trained ``student``, the loop that trained it
    (:class:`~torchrl_protopool.training.Distiller` or
    :class:`~torchrl_protopool.training.OnlineDistiller`), the size ``search`` (or ``None``)
    and the run's ``metrics`` (what ``metrics.json`` holds)."""

    student: StudentPolicy
    distiller: Distiller | OnlineDistiller
    search: PoolSizeSearch | None
    metrics: dict


def distill_run(
    out_dir: str | Path,
    teacher: Teacher,
    dataset: TeacherDataset,
    config: DistillConfig | None = None,
    *,
    size: tuple[int | None, int | None] | SizeSearchConfig | None = None,
    online: OnlineConfig | None = None,
    env_factory: Callable[[], EnvBase] | None = None,
    eval_episodes: int = 0,
    run_fields: dict[str, Any] | None = None,
    logger: str | Logger | None = "csv",
    progress: bool = True,
    device: torch.device | str | None = None,
    compile: bool = False,
    resume: bool = True,
    closed_loop: ClosedLoopGate | None = None,
) -> DistillRun | None:
    """Distil ``dataset`` into a Shared-PW-Net in ``out_dir``, end to end.

    Args:
        out_dir: the run folder: the loop's checkpoint, ``student.pt``, ``history.json``,
            ``fidelity.json``; with a size search ``size_search.json`` / ``.png``; with online
            rounds ``online.json`` / ``online_returns.png``; ``run.json`` with ``run_fields``.
        teacher: the wrapped teacher of the dataset.
        dataset: its dataset.
        config: the training settings (default :class:`DistillConfig`).

    Keyword Args:
        size: ``(P, S)`` (``None`` for either: :func:`~torchrl_protopool.modules.default_size`'s,
            which follows the number of actions), or a :class:`SizeSearchConfig` to search the smallest pool within
            tolerance of an MLP head (offline, the search's candidate is kept instead of its
            full run when it was the more faithful on the held-out episodes).
        online: DAgger rounds after the offline epochs (needs ``env_factory``).
        env_factory: builds one env of the teacher: the student's specs are checked on it,
            and the rounds and the evaluation run in it.
        eval_episodes: evaluate teacher and student over that many episodes (seeded by
            ``seeding.derive(config.seed, "evaluation")``) into the metrics (needs ``env_factory``).
        run_fields: what ``run.json`` records beside the student (``teacher``, ``weights``,
            ``data``); ``None`` writes no ``run.json``.
        logger: as :class:`~torchrl_protopool.training.Distiller`'s.
        progress: progress bars.
        device: where the heads train (as :class:`~torchrl_protopool.training.Distiller`'s).
        compile: as :class:`~torchrl_protopool.training.Distiller`'s.
        resume: take the run up from its checkpoints (``False``: start over).
        closed_loop: with ``eval_episodes``, when the student counts as falling short of
            the teacher in the env (default :class:`~torchrl_protopool.training.ClosedLoopGate`):
            a :class:`~torchrl_protopool.training.LowFidelityWarning` then, and
            ``metrics["closed_loop_gate"]`` always; the offline gate's held-out comparison is
            still reported (``metrics["fidelity_gate"]``) but warns only without evaluation.

    Returns:
        The :class:`DistillRun`; ``None`` on the ranks other than 0 under ``torch.distributed``
        (rank 0 evaluates and writes).

    Examples:
        >>> run = distill_run("runs/wf", teacher, dataset, DistillConfig(epochs=4, freeze_last=1), progress=False)
        >>> sorted(run.metrics), (run.student.head.num_prototypes, run.student.head.num_slots)
        (['distill', 'fidelity_gate', 'stages'], (8, 2))
    """
    config = config or DistillConfig()
    closed_loop = closed_loop or ClosedLoopGate()
    if eval_episodes > 0:  # the student is judged in the env: the held-out error is reported, not warned on
        config = dataclasses.replace(config, gate=dataclasses.replace(config.gate, warn_offline=False))
    out_dir = Path(out_dir)
    if (online is not None or eval_episodes > 0) and env_factory is None:
        raise ValueError("online rounds and the evaluation run in the env: pass env_factory.")
    t0 = time.perf_counter()
    common = {"out_dir": out_dir, "logger": logger, "progress": progress, "device": device, "compile": compile}
    search = None
    if isinstance(size, SizeSearchConfig):
        # judged in the env, the student's warning is the closed-loop gate's, not the search's offline one
        judged = {"env_factory": env_factory, "warn": eval_episodes == 0}
        search = _search(teacher, dataset, config, size, common | judged, resume)
        size = search.chosen
    with isolated_rng():  # its initial weights draw from torch's generator (the Distiller re-draws them)
        student = SharedPWNet(teacher, *(size or (None, None)))
    if env_factory is not None:
        student.check_env(env_factory())
    if online is None:
        distiller = Distiller(student, dataset, config, **common)
    else:
        distiller = OnlineDistiller(
            student, dataset, config, teacher=teacher, env_factory=env_factory, online=online, **common
        )
    history = distiller.fit(resume=resume)
    if world()[0] != 0:
        return None
    if search is not None and online is None:
        search.keep_more_faithful(distiller)
    metrics = _metrics(history, distiller, search, out_dir)
    metrics["stages"] = {"distill_s": time.perf_counter() - t0}
    if eval_episodes > 0:
        play = _paired_episodes(env_factory, teacher, student, dataset, config.seed, progress)
        metrics["teacher"], metrics["student"], closed = closed_loop.judge_in_env(play, eval_episodes)
        metrics["student"]["return_ratio"] = return_ratio(metrics["student"], metrics["teacher"])
        metrics["stages"]["evaluate_s"] = time.perf_counter() - t0 - metrics["stages"]["distill_s"]
        metrics["closed_loop_gate"] = closed
        closed_loop.warn(closed)
    if run_fields is not None:
        size_fields = {}
        if search is not None:  # the size the search chose, and where its curve is
            size_fields["size"] = {k: metrics["size_search"][k] for k in ("prototypes", "slots", "search", "plot")}
        write_run(out_dir, **run_fields, student=out_dir / "student.pt", **size_fields)
    return DistillRun(student, distiller, search, metrics)


def _paired_episodes(
    env_factory: Callable[[], EnvBase], teacher: Teacher, student: SharedPWNet, dataset: TeacherDataset, seed: int,
    progress: bool,
) -> Callable[[int, int], tuple[dict, dict]]:  # fmt: skip
    """``play(n, batch)`` for :meth:`ClosedLoopGate.judge_in_env`: teacher and student on ``n``
    episodes seeded by :meth:`ClosedLoopGate.batch_seed` (batch 0 with the fidelity on the
    teacher's dataset too)."""

    def play(n: int, batch: int) -> tuple[dict, dict]:
        policies = {"teacher": teacher.actor, "student": student}
        res = evaluate(env_factory, policies, n, seed=ClosedLoopGate.batch_seed(seed, batch), teacher=teacher,
                       dataset=None if batch else dataset, progress=progress)  # fmt: skip
        return res["teacher"], res["student"]

    return play


def _search(
    teacher: Teacher, dataset: TeacherDataset, config: DistillConfig, sizing: SizeSearchConfig, common: dict,
    resume: bool,
) -> PoolSizeSearch:  # fmt: skip
    """The size search, run (or taken up) to its choice; its curve plotted beside it."""
    search = PoolSizeSearch(teacher, dataset, config, sizing, **common)
    search.search(resume=resume)
    if world()[0] == 0:
        plot_size_search(search.record, common["out_dir"] / "size_search")
    return search


def _metrics(history: list[dict], distiller, search: PoolSizeSearch | None, out_dir: Path) -> dict:
    """The run's figures: the training's end, the size search, the fidelity gate, the rounds."""
    metrics: dict = {"distill": {"epochs": len(history), "final_loss": history[-1]["loss"]}}
    if search is not None:
        record = search.record
        chosen = {**record["chosen"], "search": SEARCH_FILE, "plot": "size_search.png"}
        metrics["size_search"] = {**chosen, "reference": record["reference"], "candidates": record["candidates"]}
        metrics["size_search"]["kept"] = record.get("kept")
    if distiller.fidelity:  # the held-out fidelity against an MLP head's (see DistillConfig.gate)
        metrics["fidelity_gate"] = distiller.fidelity[0]
    if isinstance(distiller, OnlineDistiller):
        metrics["online"] = distiller.rounds
        # which student the metrics are of: a round's, or the one retrained on the aggregate
        kept = {"keep": distiller.online.keep, "round": distiller.kept_round}
        kept["retrain_epochs"] = len(distiller.retrain_history)
        if distiller.selection is not None:  # keep="faithful": each candidate's held-out fidelity
            kept["selection"] = distiller.selection
        metrics["online_kept"] = kept
        if any("return_mean" in r for r in distiller.rounds):  # the rounds ran evaluation episodes
            plot_online_rounds(distiller.rounds, out_dir / "online_returns.png")
    return metrics
