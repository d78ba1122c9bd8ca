"""What each ``protopool`` command does: one function per command, taking the parsed flags
and returning the metrics its ``metrics.json`` holds (``None``: it writes its own)."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_protopool.checkpoint import write_text_atomic
from torchrl_protopool.cli.flags import EXPLORATION_TYPES
from torchrl_protopool.data import DatasetError, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.data.collect import BATCHED_ENVS, FRAMED_ENVS
from torchrl_protopool.demo import DemoConfig, run_demo
from torchrl_protopool.distributed import init_from_env
from torchrl_protopool.evaluation import compare_edit, evaluate, format_table, mean_se, run_episodes
from torchrl_protopool.explain.report import ACTION_NAMES, write_report
from torchrl_protopool.locking import run_lock
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher, wrap_teacher
from torchrl_protopool.runs import RUN_FILE, RunError, find_data, read_run, require, teacher_of, write_run
from torchrl_protopool.seeding import derive
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.teachers.ppo import ENV_PRESETS, PPOConfig, ppo_teacher_encoder, train_ppo_teacher
from torchrl_protopool.training import (
    ClosedLoopGate,
    DistillConfig,
    LowFidelityWarning,
    OnlineConfig,
    PushSchedule,
    SizeSearchConfig,
)
from torchrl_protopool.training.config import dataset_fingerprint
from torchrl_protopool.training.editing import EditResult, edit_student
from torchrl_protopool.training.sizing import SEARCH_FILE
from torchrl_protopool.workflows import distill_run

__all__ = [
    "collect_command",
    "demo_command",
    "distill_command",
    "edit_command",
    "evaluate_command",
    "explain_command",
    "exploration_kwargs",
    "train_teacher_command",
    "verify_command",
]


def _teacher_spec(spec: str) -> str:
    """``--teacher`` for :func:`load_named_teacher`: a folder of train-teacher stands for its teacher."""
    folder = Path(spec)
    if folder.is_dir() and (folder / RUN_FILE).is_file():
        return teacher_of(read_run(folder, "train-teacher"), folder, "train-teacher")[0]
    return spec


def train_teacher_command(args: argparse.Namespace) -> dict:
    overrides = {"seed": args.seed}
    overrides.update({"total_frames": args.frames} if args.frames else {})
    overrides.update({"num_envs": args.num_envs} if args.num_envs else {})
    overrides.update({"frames_per_batch": args.frames_per_batch} if args.frames_per_batch else {})
    overrides.update({"checkpoint_every": args.checkpoint_every} if args.checkpoint_every else {})
    if args.env in ENV_PRESETS:
        cfg = ENV_PRESETS[args.env](**overrides)
    else:
        cfg = PPOConfig(env_name=args.env, **{"total_frames": 1_500_000, **overrides})
    actor, summary = train_ppo_teacher(cfg, args.out, device=args.device)
    write_run(args.out, teacher=Path(args.out) / "teacher.pt", weights=None)
    teacher = wrap_teacher(actor, ppo_teacher_encoder(actor, cfg), env=cfg.make_env())
    metrics = {"train": summary, "latent_dim": teacher.latent_dim, "config": asdict(cfg)}
    if args.eval_episodes:  # 0: no evaluation
        res = metrics["teacher"] = run_episodes(
            cfg.make_env, actor, args.eval_episodes, seed=derive(args.seed, "evaluation")
        )
        spread = f" ± {res['return_se']:.2f}" if res["return_se"] is not None else ""  # one episode: no error
        print(f"teacher return over {res['episodes']} episodes: {res['return_mean']:.2f}{spread}")
    return metrics


def exploration_kwargs(args: argparse.Namespace) -> dict:
    """``collect_teacher_dataset``'s exploration keywords from ``--exploration``/``--epsilon``."""
    # epsilon only when asked for: the library's default means no epsilon-greedy
    epsilon = {"epsilon": args.epsilon} if args.epsilon is not None else {}
    return {"exploration_type": EXPLORATION_TYPES[args.exploration], **epsilon}


def collect_command(args: argparse.Namespace) -> dict:
    spec = _teacher_spec(args.teacher)
    teacher, env_factory = load_named_teacher(spec, args.weights, out_of_bounds=args.out_of_bounds)
    teacher.to(args.device)
    env_kwargs = {"from_pixels": True} if args.frame_size is not None else {}
    if args.num_envs is None:  # batched envs pay TorchRL's per-step cost once for all
        alone = args.workers == 1 and args.ray_address is None
        args.num_envs = (BATCHED_ENVS if args.frame_size is None else FRAMED_ENVS) if alone else 1
    remote = args.workers > 1 or args.ray_address is not None or args.num_envs > 1  # these need a factory
    env = functools.partial(env_factory, **env_kwargs) if remote else env_factory(**env_kwargs)
    size = tuple(int(v) for v in args.frame_size.split("x")) if args.frame_size else None
    data = collect_teacher_dataset(
        env,
        teacher,
        args.episodes,
        Path(args.out) / "data",
        **exploration_kwargs(args),
        frame_size=size,
        seed=args.seed,
        workers=args.workers,
        num_envs=args.num_envs,
        ray_address=args.ray_address,
        overwrite=args.overwrite,
        device=args.device,
    )
    write_run(args.out, teacher=spec, weights=args.weights, data=Path(args.out) / "data")
    mean, se = mean_se(data.meta["teacher_returns"])
    print(f"{len(data)} states from {data.meta['episodes']} episodes, teacher return {mean:.2f}")
    return {"teacher": {"return_mean": mean, "return_se": se, "episodes": data.meta["episodes"]}, "states": len(data)}


def _distill_inputs(args: argparse.Namespace) -> tuple[str, str | Path | None, Path]:
    """``(teacher, weights, data folder)``: ``--teacher`` or the data's run.json, else ``demo``."""
    data, run, folder = find_data(args.data)
    if args.teacher is not None:
        return _teacher_spec(args.teacher), args.weights, data
    if folder is None:
        print(f"no {RUN_FILE} beside {data}: distilling the 'demo' teacher (pass --teacher)", file=sys.stderr)
        return "demo", args.weights, data
    teacher, weights = teacher_of(run, folder, "collect")
    return teacher, args.weights if args.weights is not None else weights, data


def _distill_config(args: argparse.Namespace) -> DistillConfig:
    return DistillConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        freeze_last=args.freeze_last,
        init=args.init,
        distill=args.distill,
        seed=args.seed,
        val_fraction=args.val_fraction,
        push=PushSchedule(start=args.push_start, every=args.push_every),
        collapse_guard=args.collapse_guard,
        cluster_coeff=args.cluster_coeff,
        separation_coeff=args.separation_coeff,
    )


def _size(args: argparse.Namespace) -> tuple[int, int] | SizeSearchConfig:
    """``--prototypes``/``--slots`` (either missing: the default size for the teacher's actions), or
    with ``--size auto`` the search."""
    if args.size != "auto":
        return (args.prototypes, args.slots)
    if args.prototypes is not None or args.slots is not None:
        raise ValueError("--size auto searches the pool size that --prototypes/--slots fix: drop one or the other.")
    return SizeSearchConfig(max_prototypes=args.max_prototypes, epochs=args.search_epochs)


def _online(args: argparse.Namespace) -> OnlineConfig | None:
    if not args.online:
        return None
    return OnlineConfig(
        rounds=args.online,
        frames_per_round=args.online_frames,
        beta=args.beta,
        keep=args.keep,
        eval_episodes=args.online_eval_episodes,
    )


def distill_command(args: argparse.Namespace) -> dict | None:
    init_from_env()  # under torchrun (WORLD_SIZE > 1) every rank trains on its slice of each batch
    teacher_spec, weights, data = _distill_inputs(args)
    teacher, env_factory = load_named_teacher(teacher_spec, weights, out_of_bounds=args.out_of_bounds)
    teacher.to(args.device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LowFidelityWarning)  # _print_run says the verdict, and its message once
        run = distill_run(
            args.out,
            teacher,
            TeacherDataset.load(data),
            _distill_config(args),
            size=_size(args),
            online=_online(args),
            env_factory=env_factory,
            eval_episodes=args.eval_episodes,
            closed_loop=ClosedLoopGate(max_episodes=args.max_eval_episodes),
            run_fields={"teacher": teacher_spec, "weights": weights, "data": data},
            logger=args.logger,
            device=args.device,
            compile=args.compile,
            resume=not args.restart,
        )
    if run is None:
        return None  # rank 0 evaluates and writes
    _print_run(run.metrics, Path(args.out))
    return run.metrics


def _print_run(metrics: dict, out: Path) -> None:
    """What a distillation run says on the terminal: the size chosen, the gate, the rounds, the evaluation."""
    search = metrics.get("size_search")
    if search is not None:
        size = f"P{search['prototypes']}-S{search['slots']}"
        print(f"pool size: {size} after {len(search['candidates'])} candidate(s); curve: {out / SEARCH_FILE}")
        if not any(c["within_tolerance"] for c in search["candidates"]):
            print(f"no pool came within tolerance of the MLP head offline: {size} is the most faithful one tried")
        kept = search.get("kept") or {}
        if kept.get("from") == "candidate":
            print(
                f"kept the size search's candidate: held-out fidelity {kept['candidate_val_fidelity']:.4g} against "
                f"{kept['final_val_fidelity']:.4g} for its full run"
            )
    gate, closed = metrics.get("fidelity_gate"), metrics.get("closed_loop_gate")
    if gate is not None:
        held_out = f"{gate['metric']} {gate['student']:.4f} (MLP head {gate['reference']:.4f})"
        print(f"fidelity on held-out episodes: {held_out}: {'ok' if gate['passed'] else 'LOW'}")
    if closed is not None:  # what the student does in the env decides the warning
        verdict = "ok" if closed["passed"] else "SHORT"
        verdict += " (too noisy to be sure)" if closed["verdict"] == "inconclusive" else ""
        noise = "unknown" if closed["shortfall_se"] is None else f"{closed['shortfall_se']:.1%}"
        shortfall = f"{closed['shortfall']:.1%} short of the teacher (± {noise}, {closed['episodes']} episodes)"
        print(f"in the env: {shortfall}: {verdict}")
        if "drift" in closed:
            drift = f"error {closed['on_policy_error']:.4g} (on the teacher's states {closed['offline_error']:.4g})"
            print(f"on the student's own states: {drift}: {'DRIFTS' if closed['drift'] else 'ok'}")
    warned = closed if closed is not None else gate
    if warned is not None and not warned["passed"]:
        print(f"warning: {warned['message']}", file=sys.stderr)
    if (out / "online_returns.png").is_file() and "online" in metrics:
        print(f"online rounds: {out / 'online_returns.png'}")
    if "student" in metrics:
        print(format_table({k: metrics[k] for k in ("teacher", "student")}))


def _evaluate_pair(teacher, env_factory, student, args: argparse.Namespace, dataset: TeacherDataset | None) -> dict:
    results = evaluate(
        env_factory,
        {"teacher": teacher.actor, "student": student},
        args.eval_episodes,
        seed=derive(args.seed, "evaluation"),
        teacher=teacher,
        dataset=dataset,
    )
    print(format_table(results))
    return results


def _run_inputs(args: argparse.Namespace, folder: Path, need_data: bool) -> tuple[str, Any, Path, Path | None]:
    """``(teacher, weights, student, data)``: the flags given, the rest from ``folder``'s run.json
    (read only when a flag is missing, or to find the data when it is there)."""
    missing = args.teacher is None or args.student is None or (need_data and args.data is None)
    run = read_run(folder, "distill") if missing or (folder / RUN_FILE).is_file() else {}
    if args.teacher is not None:
        teacher, weights = _teacher_spec(args.teacher), args.weights
    else:
        teacher, weights = teacher_of(run, folder, "distill")
        weights = args.weights if args.weights is not None else weights
    student = Path(args.student) if args.student is not None else require(run, "student", folder, "distill")
    if args.data is not None:
        data: Path | None = find_data(args.data)[0]
    else:
        data = require(run, "data", folder, "collect") if need_data or run.get("data") else None
    return teacher, weights, student, data


def _loaded(spec: str, weights: str | Path | None, args: argparse.Namespace) -> tuple[Teacher, Any]:
    """The named teacher on ``args.device``, and its env factory."""
    teacher, env_factory = load_named_teacher(spec, weights, out_of_bounds=args.out_of_bounds)
    return teacher.to(args.device), env_factory


def _check_trained_on(student: StudentPolicy, dataset: TeacherDataset | None) -> None:
    """A student explained or evaluated against another dataset than its own points at rows
    that are not its prototypes' (or do not exist): say so instead."""
    if dataset is not None and student.trained_on is not None and student.trained_on != dataset_fingerprint(dataset):
        raise DatasetError(
            f"the student was distilled from another dataset than {dataset.path} (fingerprints {student.trained_on} "
            f"and {dataset_fingerprint(dataset)}): pass the dataset it was trained on (--data), or distil one on it."
        )


def evaluate_command(args: argparse.Namespace) -> dict:
    folder = args.run
    if folder is None:  # the student's own run folder, when it has one
        beside = Path(args.student).parent if args.student else None
        folder = beside if beside is not None and (beside / RUN_FILE).is_file() else "runs/distill"
    teacher_spec, weights, student_path, data = _run_inputs(args, Path(folder), need_data=False)
    teacher, env_factory = _loaded(teacher_spec, weights, args)
    student = StudentPolicy.load(student_path, teacher, map_location=args.device)
    dataset = TeacherDataset.load(data) if data is not None else None
    _check_trained_on(student, dataset)
    results = _evaluate_pair(teacher, env_factory, student, args, dataset)
    # what was evaluated: explain and evaluate --run read it like distill's
    write_run(args.out, teacher=teacher_spec, weights=weights, data=data, student=student_path)
    return results


def demo_command(args: argparse.Namespace) -> None:
    cfg = DemoConfig(seed=args.seed)
    if args.epochs is not None:
        cfg.distill.epochs = args.epochs
    metrics = run_demo(args.out, cfg, device=args.device)
    print(format_table({k: metrics[k] for k in ("teacher", "student")}))
    stages = ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in metrics["stages"].items())
    print(f"wall time {metrics['wall_s']:.0f} s ({stages}); results in {Path(args.out).resolve()}")
    print(f"explanations: {Path(metrics['report']).resolve()}")


def explain_command(args: argparse.Namespace) -> None:
    run_dir = Path(args.run_dir)
    teacher_spec, weights, student_path, data = _run_inputs(args, run_dir, need_data=True)
    teacher, env_factory = _loaded(teacher_spec, weights, args)
    student = StudentPolicy.load(student_path, teacher, map_location=args.device)
    dataset = TeacherDataset.load(data)
    _check_trained_on(student, dataset)
    metrics_file = run_dir / "metrics.json"
    run_metrics = json.loads(metrics_file.read_text()) if metrics_file.exists() else None
    search_file = run_dir / SEARCH_FILE  # written by distill --size auto
    size_search = json.loads(search_file.read_text()) if search_file.is_file() else None
    page = write_report(
        Path(args.out) if args.out else run_dir / "report",
        student,
        dataset,
        env_factory,
        teacher=teacher,
        run_metrics=run_metrics,
        size_search=size_search,
        action_names=ACTION_NAMES.get(teacher_spec),
        steps=args.steps,
        ablation_episodes=args.ablation_episodes,
    )
    print(f"report: {page.resolve()}")


def verify_command(args: argparse.Namespace) -> None:
    """``protopool verify DATA``: every check of a teacher dataset (files, sizes, hashes, meta.json's
    fields, NaN/inf, labels), one line per problem on stdout; any problem makes the exit status 1."""
    data = find_data(args.data)[0]
    check = TeacherDataset.verify(data)
    for note in check.notes:
        print(f"note: {note}")
    for problem in check.problems:
        print(problem)
    if not check.ok:
        raise DatasetError(f"{len(check.problems)} problem(s) in the teacher dataset {data}")
    print(f"ok: {check.rows} rows, {check.files} files verified")


#: what ``protopool edit`` writes in its ``--out`` besides run.json and student.pt
EDIT_FILE = "edit.json"


def _edit_out(run_dir: Path, out: Path, force: bool) -> None:
    """``--out`` is a new folder: never the run being edited, nor (without ``--force``) a
    folder that already holds something."""
    if out.resolve() == run_dir.resolve():
        raise RunError(
            f"--out {out} is the run being edited: give a new folder (protopool edit never writes into RUN)."
        )
    if out.is_dir() and any(out.iterdir()) and not force:
        raise RunError(f"--out {out} exists and is not empty: give a new folder, or --force to write into it.")


def _observation(path: str) -> torch.Tensor:
    """One observation saved with ``numpy.save`` (``--pin-nearest P=OBS.npy``)."""
    return torch.as_tensor(np.load(path, allow_pickle=False))


def _print_edit(result: EditResult, comparison: dict, out: Path) -> None:
    held = result.held_out
    if held["original"]:
        metric = next(k for k in held["original"] if k != "val_fidelity")
        steps = " → ".join(f"{held[k][metric]:.4f}" for k in ("original", "edited", "refitted"))
        print(f"held-out {metric.removeprefix('val_')} (original → edited → refitted): {steps}")
    if comparison["return"] is not None:
        ret = comparison["return"]
        shown = {k: f"{v['mean']:.2f} ± {v['se'] or 0:.2f}" for k, v in ret.items()}
        print(
            f"return over {comparison['episodes']} episodes: {shown['original']} → {shown['edited']} "
            f"(paired difference {shown['difference']})"
        )
    print(f"edited student: {out / 'student.pt'}; what changed: {out / EDIT_FILE}")


def edit_command(args: argparse.Namespace) -> None:
    """``protopool edit RUN``: the run's student edited and refitted into a new run folder."""
    run_dir, out = Path(args.run), Path(args.out)
    _edit_out(run_dir, out, args.force)
    teacher_spec, weights, student_path, data = _run_inputs(args, run_dir, need_data=True)
    teacher, env_factory = _loaded(teacher_spec, weights, args)
    student = StudentPolicy.load(student_path, teacher, map_location=args.device)
    dataset = TeacherDataset.load(data)
    config = DistillConfig(lr=args.lr, batch_size=args.batch_size, val_fraction=args.val_fraction)
    with run_lock(out):  # taken here, not by main: RUN's own lock file is never touched
        result = edit_student(
            student,
            dataset,
            drop=[p for group in args.drop for p in group],
            pin=dict(args.pin),
            pin_nearest={p: _observation(path) for p, path in args.pin_nearest},
            fix=dict(args.fix),
            refit=args.refit,
            epochs=args.epochs,
            config=config,
            seed=args.seed,
        )
        start = time.perf_counter()
        seed = derive(args.seed, "evaluation")  # distill's evaluation episodes
        comparison = compare_edit(
            student, result.student, env_factory, dataset, args.eval_episodes, seed, teacher=teacher
        )
        record = {"run": str(run_dir.resolve()), **result.to_dict(), **comparison}
        record["seconds"] = {"edit": result.seconds, "compare": time.perf_counter() - start}
        result.student.save(out / "student.pt")
        write_text_atomic(out / EDIT_FILE, json.dumps(record, indent=2))
        write_run(
            out,
            teacher=teacher_spec,
            weights=weights,
            data=data,
            student=out / "student.pt",
            edited_from=str(run_dir.resolve()),
        )
    _print_edit(result, comparison, out)
