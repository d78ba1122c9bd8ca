"""The end-to-end steps behind the CLI: collect → distill → evaluate → report."""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_protopool.checkpoint import write_text_atomic
from torchrl_protopool.data import TeacherDataset, collect_teacher_dataset
from torchrl_protopool.data.collect import FRAMED_ENVS
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.evaluation import evaluate
from torchrl_protopool.explain.report import ACTION_NAMES, write_report
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.runs import write_run
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training.distiller import DistillConfig, Distiller

__all__ = ["DemoConfig", "format_table", "run_demo", "write_metrics"]


def write_metrics(out_dir: Path, metrics: dict) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "metrics.json"
    write_text_atomic(path, json.dumps(metrics, indent=2))
    return path


def format_table(results: dict[str, dict]) -> str:
    """A plain-text table of return ± SE and fidelity per policy."""
    rows = ["policy    return (mean ± SE)    ratio    fidelity (own states / teacher dataset)"]
    for name, res in results.items():
        se = res["return_se"]
        ret = f"{res['return_mean']:8.2f} ± {se:6.2f}" if se is not None else f"{res['return_mean']:8.2f}"
        ratio = f"{res['return_ratio']:.3f}" if res.get("return_ratio") is not None else "  -  "
        fid = res.get("fidelity")
        if fid:
            kind = "accuracy" if "accuracy" in fid else "mse"
            fid_txt = f"{kind} {fid[kind]:.4f} / {fid.get('dataset_' + kind, float('nan')):.4f}"
        else:
            fid_txt = "-"
        rows.append(f"{name:<9} {ret:<21} {ratio:<8} {fid_txt}")
    return "\n".join(rows)


@dataclass
class DemoConfig:
    """The demo's settings: bundled teacher, 30 episodes, Shared-PW-Net M=8 K=2 k-means,
    and the paper's training schedule (:class:`DistillConfig` defaults: 100 epochs, batch 32)."""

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


def run_demo(
    out_dir: str | Path, cfg: DemoConfig | None = None, progress: bool = True, device: str | None = None
) -> dict:
    """Run the whole job and write ``out_dir/{data,student,metrics.json,run.json}`` and the
    HTML report ``out_dir/report/index.html`` (``metrics["report"]``); returns metrics, with
    the seconds of each stage under ``"stages"``. ``device``: where the teacher and the
    student run (default: cuda when available, else cpu); the envs step on the CPU."""
    cfg = cfg or DemoConfig()
    out_dir = Path(out_dir)
    t0 = time.time()
    stages: dict[str, float] = {}
    device = resolve_device(device)
    teacher, env_factory = load_named_teacher(cfg.teacher)
    teacher.to(device)
    data_dir = out_dir / "data"
    dataset = _demo_dataset(cfg, teacher, env_factory, data_dir, progress)
    stages["collect_s"] = time.time() - t0
    student = SharedPWNet(teacher, cfg.num_prototypes, cfg.num_slots)
    distiller = Distiller(student, dataset, cfg.distill, out_dir=out_dir / "student", progress=progress, device=device)
    history = distiller.fit()
    stages["distill_s"] = time.time() - t0 - sum(stages.values())
    results = evaluate(
        env_factory,
        {"teacher": teacher.actor, "student": student},
        cfg.eval_episodes,
        seed=cfg.seed + 10_000,  # evaluation episodes differ from the collected ones
        teacher=teacher,
        dataset=dataset,
        progress=progress,
    )
    stages["evaluate_s"] = time.time() - t0 - sum(stages.values())
    metrics: dict = dict(results)
    metrics["dataset"] = {"states": len(dataset), "episodes": dataset.meta["episodes"]}
    metrics["distill"] = {"epochs": len(history), "final_loss": history[-1]["loss"]}
    if distiller.fidelity:
        metrics["fidelity_gate"] = distiller.fidelity[0]
    # the run folder explain and evaluate --run read (the layout the demo always had)
    write_run(out_dir, teacher=cfg.teacher, weights=None, data=data_dir, student=out_dir / "student" / "student.pt")
    if cfg.report:
        page = write_report(
            out_dir / "report",
            student,
            dataset,
            env_factory,
            run_metrics=results,
            action_names=ACTION_NAMES.get(cfg.teacher),
        )
        metrics["report"] = str(page)
        stages["report_s"] = time.time() - t0 - sum(stages.values())
    metrics["wall_s"] = time.time() - t0
    metrics["stages"] = stages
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
