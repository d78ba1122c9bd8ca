"""The demo: the bundled teacher → its dataset with frames → Shared-PW-Net → evaluation →
the HTML report, in one call (``protopool demo``)."""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_protopool.data import TeacherDataset, collect_teacher_dataset
from torchrl_protopool.data.collect import FRAMED_ENVS
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.explain.report import ACTION_NAMES, write_report
from torchrl_protopool.runs import write_metrics
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import ClosedLoopGate, DistillConfig
from torchrl_protopool.workflows import distill_run

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """The demo's settings: bundled teacher, 30 episodes, Shared-PW-Net P=8 S=2 k-means,
    and the paper's training schedule (:class:`DistillConfig` defaults: 100 epochs, batch 32;
    its seed is the demo's ``seed``)."""

    teacher: str = "demo"
    episodes: int = 30
    eval_episodes: int = 30
    num_prototypes: int = 8
    num_slots: int = 2
    seed: int = 0
    frame_size: tuple[int, int] = (80, 120)  # rendered frames kept for the prototype gallery
    num_envs: int = FRAMED_ENVS  # stepping together while the teacher plays its episodes
    report: bool = True
    distill: DistillConfig = field(default_factory=DistillConfig)
    #: how the evaluation judges the student (and how many more episodes it may play to tell)
    closed_loop: ClosedLoopGate = field(default_factory=ClosedLoopGate)


def run_demo(
    out_dir: str | Path, cfg: DemoConfig | None = None, progress: bool = True, device: str | None = None
) -> dict:
    """Run the whole job in ``out_dir``: ``data/``, the distillation run's files
    (``student.pt``, ``checkpoint.pt``, ...; :func:`~torchrl_protopool.workflows.distill_run`),
    ``metrics.json``, ``run.json`` and the HTML report ``report/index.html``
    (``metrics["report"]``); returns the metrics, with the seconds of each stage under
    ``"stages"``. ``device``: where the teacher and the student run (default: cuda when
    available, else cpu); the envs step on the CPU. A rerun takes up the dataset and the
    distillation where they are."""
    cfg = cfg or DemoConfig()
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    device = resolve_device(device)
    teacher, env_factory = load_named_teacher(cfg.teacher)
    teacher.to(device)
    data_dir = out_dir / "data"
    dataset = _demo_dataset(cfg, teacher, env_factory, data_dir, progress)
    collect_s = time.perf_counter() - t0
    run = distill_run(
        out_dir,
        teacher,
        dataset,
        dataclasses.replace(cfg.distill, seed=cfg.seed),
        size=(cfg.num_prototypes, cfg.num_slots),
        env_factory=env_factory,
        eval_episodes=cfg.eval_episodes,
        closed_loop=cfg.closed_loop,
        run_fields={"teacher": cfg.teacher, "weights": None, "data": data_dir},
        progress=progress,
        device=device,
    )
    metrics = run.metrics
    metrics["stages"] = {"collect_s": collect_s, **metrics["stages"]}
    metrics["dataset"] = {"states": len(dataset), "episodes": dataset.meta["episodes"]}
    if cfg.report:
        start = time.perf_counter()
        results = {k: metrics[k] for k in ("teacher", "student") if k in metrics}
        page = write_report(out_dir / "report", run.student, dataset, env_factory, run_metrics=results,
                            action_names=ACTION_NAMES.get(cfg.teacher))  # fmt: skip
        metrics["report"] = str(page)
        metrics["stages"]["report_s"] = time.perf_counter() - start
    metrics["wall_s"] = time.perf_counter() - t0
    write_metrics(out_dir, metrics)
    return metrics


def _demo_dataset(cfg: DemoConfig, teacher, env_factory, data_dir: Path, progress: bool) -> TeacherDataset:
    """The demo's dataset: loaded when a previous run left it, else collected with frames."""
    if (data_dir / "meta.json").exists():
        return TeacherDataset.load(data_dir)
    return collect_teacher_dataset(
        functools.partial(env_factory, from_pixels=True),
        teacher,
        cfg.episodes,
        data_dir,
        seed=cfg.seed,
        frame_size=cfg.frame_size,
        num_envs=cfg.num_envs,
        progress=progress,
    )
