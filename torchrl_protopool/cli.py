"""``protopool``: train a teacher, collect its dataset, distil, evaluate, explain, or run the demo.

Every command writes a ``run.json`` in its ``--out`` that the next one reads, so the chain
``protopool collect``, ``protopool distill``, ``protopool evaluate``, ``protopool explain runs/distill``
needs no path flags."""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torchrl.envs import ExplorationType

from torchrl_protopool.checkpoint import CheckpointError
from torchrl_protopool.data import DatasetError, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.data.collect import BATCHED_ENVS, FRAMED_ENVS
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.distributed import init_from_env, world
from torchrl_protopool.evaluation import evaluate, mean_se, run_episodes
from torchrl_protopool.explain import plot_online_rounds, plot_size_search
from torchrl_protopool.explain.report import ACTION_NAMES, write_report
from torchrl_protopool.locking import RunLockedError, run_lock
from torchrl_protopool.modules.policy import SpecMismatchError, StudentPolicy
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import Teacher, TeacherSplitError, wrap_teacher
from torchrl_protopool.objectives import DEFAULT_CLUSTER_COEFFS
from torchrl_protopool.pipeline import DemoConfig, format_table, run_demo, write_metrics
from torchrl_protopool.runs import RUN_FILE, find_data, read_run, require, teacher_of, write_run
from torchrl_protopool.teachers import DEMO_TEACHER_ENV, load_named_teacher
from torchrl_protopool.teachers.ppo import ENV_PRESETS, PPOConfig, ppo_teacher_encoder, train_ppo_teacher
from torchrl_protopool.training.distiller import DistillConfig, Distiller, dataset_fingerprint
from torchrl_protopool.training.online import OnlineConfig, OnlineDistiller
from torchrl_protopool.training.schedules import PushSchedule
from torchrl_protopool.training.sizing import SEARCH_FILE, PoolSizeSearch, SizeSearchConfig

__all__ = ["build_parser", "main"]

TEACHER_HELP = (
    "'demo' (the bundled LunarLander teacher), 'carracing-ppo' (the project's CarRacing PPO), a "
    "third-party teacher (lunarlander-ac, lunarlander-td3, pong-dqn; see --weights), the teacher.pt "
    "written by train-teacher, or train-teacher's --out folder"
)
WEIGHTS_HELP = (
    "a third-party teacher's state dict (default: under $PROTOPOOL_TEACHERS_DIR), or a teacher.pt for carracing-ppo "
    "(default: the shipped one)"
)
#: the errors a user can fix from the command line: printed as one line (``--debug``: traceback)
USER_ERRORS = (
    CheckpointError,
    DatasetError,
    TeacherSplitError,
    SpecMismatchError,
    RunLockedError,
    OSError,  # a missing file, a folder that is a file, no permission, a full disk
    ValueError,
)
EXPLORATION_TYPES = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}


def _bounded(kind: type, low: float, *, strict: bool, high: float | None = None) -> Callable[[str], float]:
    """An argparse type: ``kind(value)`` within [low, high) (``strict``: above ``low``), so a
    bad value stops at the parser (exit 2) with a message, not deep in the library."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if (value <= low if strict else value < low) or (high is not None and value >= high):
            bound = f"> {low}" if strict else f">= {low}"
            raise argparse.ArgumentTypeError(
                f"must be {bound}{f' and < {high}' if high is not None else ''}, got {text}"
            )
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


POSITIVE_INT = _bounded(int, 0, strict=True)
COUNT = _bounded(int, 0, strict=False)
POSITIVE_FLOAT = _bounded(float, 0.0, strict=True)
FRACTION = _bounded(float, 0.0, strict=False, high=1.0)
NON_NEGATIVE_FLOAT = _bounded(float, 0.0, strict=False)


def _teacher_spec(spec: str) -> str:
    """``--teacher`` for :func:`load_named_teacher`: a folder of train-teacher stands for its teacher."""
    folder = Path(spec)
    if folder.is_dir() and (folder / RUN_FILE).is_file():
        return teacher_of(read_run(folder, "train-teacher"), folder, "train-teacher")[0]
    return spec


def _train_teacher(args: argparse.Namespace) -> dict:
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
        res = metrics["teacher"] = run_episodes(cfg.make_env, actor, args.eval_episodes, seed=args.seed + 10_000)
        spread = f" ± {res['return_se']:.2f}" if res["return_se"] is not None else ""  # one episode: no error
        print(f"teacher return over {res['episodes']} episodes: {res['return_mean']:.2f}{spread}")
    return metrics


def _exploration(value: str) -> tuple[str, float | None]:
    """``--exploration``: a mode, or (for one more release) ``sample`` or an epsilon."""
    if value in EXPLORATION_TYPES:
        return value, None
    if value == "sample":
        print("warning: --exploration sample is deprecated: use --exploration random", file=sys.stderr)
        return "random", None
    try:
        epsilon = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected deterministic or random, got {value!r}") from None
    print(f"warning: --exploration {value} is deprecated: use --epsilon {value}", file=sys.stderr)
    return "deterministic", epsilon


def _exploration_kwargs(args: argparse.Namespace) -> dict:
    """``collect_teacher_dataset``'s exploration keywords from ``--exploration``/``--epsilon``."""
    mode, old_epsilon = args.exploration
    if old_epsilon is not None and args.epsilon is not None:
        raise ValueError("--exploration EPSILON and --epsilon both given: keep only --epsilon.")
    epsilon = args.epsilon if args.epsilon is not None else old_epsilon
    # epsilon only when asked for: the library's default means no epsilon-greedy
    return {"exploration_type": EXPLORATION_TYPES[mode], **({"epsilon": epsilon} if epsilon is not None else {})}


def _collect(args: argparse.Namespace) -> dict:
    spec = _teacher_spec(args.teacher)
    teacher, env_factory = load_named_teacher(spec, args.weights)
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
        **_exploration_kwargs(args),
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


def _pool_size(
    args: argparse.Namespace, teacher: Teacher, dataset: TeacherDataset, cfg: DistillConfig
) -> tuple[tuple[int, int], PoolSizeSearch | None]:
    """``(P, S)``: ``--prototypes``/``--slots`` (default 8, 2), or with ``--size auto`` the
    smallest pool a search finds within tolerance of an MLP head (``size_search.json`` and
    ``size_search.png`` in ``--out``; the search resumes unless ``--restart``), with the search."""
    if args.size != "auto":
        return (args.prototypes or 8, args.slots or 2), None
    if args.prototypes is not None or args.slots is not None:
        raise ValueError("--size auto searches the pool size that --prototypes/--slots fix: drop one or the other.")
    sizing = SizeSearchConfig(max_prototypes=args.max_prototypes, epochs=args.search_epochs)
    search = PoolSizeSearch(teacher, dataset, cfg, sizing, out_dir=args.out, device=args.device, compile=args.compile)
    prototypes, slots = search.search(resume=not args.restart)
    if world()[0] == 0:
        plot_size_search(search.record, Path(args.out) / "size_search")
        curve = Path(args.out) / SEARCH_FILE
        print(f"pool size: P{prototypes}-S{slots} after {len(search.candidates)} candidate(s); curve: {curve}")
    return (prototypes, slots), search


def _keep_more_faithful(search: PoolSizeSearch, distiller: Distiller) -> None:
    """With ``--size auto`` (offline): the chosen candidate's head instead of its full run
    when it was the more faithful on the held-out episodes (recorded in ``size_search.json``)."""
    kept = search.keep_more_faithful(distiller)
    if kept["from"] == "candidate":
        print(
            f"kept the size search's candidate: held-out fidelity {kept['candidate_val_fidelity']:.4g} against "
            f"{kept['final_val_fidelity']:.4g} for its full run"
        )


def _distiller(
    args: argparse.Namespace, teacher: Teacher, env_factory, dataset: TeacherDataset
) -> tuple[Distiller, PoolSizeSearch | None]:
    """The run's distiller (online with ``--online``), and the size search that sized it."""
    cfg = DistillConfig(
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
    size, search = _pool_size(args, teacher, dataset, cfg)
    student = SharedPWNet(teacher, *size)
    student.check_env(env_factory())
    if not args.online:
        distiller = Distiller(
            student, dataset, cfg, out_dir=args.out, logger=args.logger, device=args.device, compile=args.compile
        )
        return distiller, search
    online = OnlineConfig(
        rounds=args.online,
        frames_per_round=args.online_frames,
        beta=args.beta,
        keep=args.keep,
        eval_episodes=args.online_eval_episodes,
    )
    online_distiller = OnlineDistiller(
        student,
        dataset,
        cfg,
        teacher=teacher,
        env_factory=env_factory,
        online=online,
        out_dir=args.out,
        logger=args.logger,
        device=args.device,
        compile=args.compile,
    )
    return online_distiller, search


def _distill(args: argparse.Namespace) -> dict | None:
    # under torchrun (WORLD_SIZE > 1) every rank trains on its slice of each batch
    distributed = init_from_env()
    teacher_spec, weights, data = _distill_inputs(args)
    teacher, env_factory = load_named_teacher(teacher_spec, weights)
    teacher.to(args.device)
    dataset = TeacherDataset.load(data)
    distiller, sizer = _distiller(args, teacher, env_factory, dataset)
    history = distiller.fit(resume=not args.restart)
    if distributed and world()[0] != 0:
        return None  # rank 0 evaluates and writes
    if sizer is not None and not args.online:
        _keep_more_faithful(sizer, distiller)
    out = Path(args.out)
    search = sizer.record if sizer is not None else None
    # the size --size auto chose, and where its curve is
    size = {"size": {**search["chosen"], "search": SEARCH_FILE, "plot": "size_search.png"}} if search else {}
    write_run(out, teacher=teacher_spec, weights=weights, data=data, student=out / "student.pt", **size)
    metrics: dict = {"distill": {"epochs": len(history), "final_loss": history[-1]["loss"]}}
    if search is not None:
        metrics["size_search"] = {
            **size["size"],
            "reference": search["reference"],
            "candidates": search["candidates"],
            "kept": search.get("kept"),
        }
    if distiller.fidelity:  # the held-out fidelity against an MLP head's (see DistillConfig.gate)
        gate = metrics["fidelity_gate"] = distiller.fidelity[0]
        verdict = "ok" if gate["passed"] else "LOW"
        held_out = f"{gate['metric']} {gate['student']:.4f} (MLP head {gate['reference']:.4f})"
        print(f"fidelity on held-out episodes: {held_out}: {verdict}")
        if not gate["passed"]:
            print(f"warning: {gate['message']}", file=sys.stderr)
    if args.online:
        metrics["online"] = distiller.rounds
        # which student the metrics are of: a round's, or the one retrained on the aggregate
        retrained = len(distiller.retrain_history)
        metrics["online_kept"] = {"keep": args.keep, "round": distiller.kept_round, "retrain_epochs": retrained}
        if distiller.selection is not None:  # keep="faithful": each candidate's held-out fidelity
            metrics["online_kept"]["selection"] = distiller.selection
        if any("return_mean" in r for r in distiller.rounds):  # the rounds ran evaluation episodes
            plot_online_rounds(distiller.rounds, out / "online_returns.png")
            print(f"online rounds: {out / 'online_returns.png'}")
    if args.eval_episodes > 0:
        metrics.update(_evaluate_pair(teacher, env_factory, distiller.student, args, dataset))
    return metrics


def _evaluate_pair(teacher, env_factory, student, args: argparse.Namespace, dataset: TeacherDataset | None) -> dict:
    results = evaluate(
        env_factory,
        {"teacher": teacher.actor, "student": student},
        args.eval_episodes,
        seed=args.seed + 10_000,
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


def _loaded(spec: str, weights: str | Path | None, device: torch.device) -> tuple[Teacher, Any]:
    """The named teacher on ``device``, and its env factory."""
    teacher, env_factory = load_named_teacher(spec, weights)
    return teacher.to(device), env_factory


def _check_trained_on(student: StudentPolicy, dataset: TeacherDataset | None) -> None:
    """A student explained or evaluated against another dataset than its own points at rows
    that are not its prototypes' (or do not exist): say so instead."""
    if dataset is not None and student.trained_on is not None and student.trained_on != dataset_fingerprint(dataset):
        raise DatasetError(
            f"the student was distilled from another dataset than {dataset.path} (fingerprints {student.trained_on} "
            f"and {dataset_fingerprint(dataset)}): pass the dataset it was trained on (--data), or distil one on it."
        )


def _evaluate(args: argparse.Namespace) -> dict:
    folder = args.run
    if folder is None:  # the student's own run folder, when it has one
        beside = Path(args.student).parent if args.student else None
        folder = beside if beside is not None and (beside / RUN_FILE).is_file() else "runs/distill"
    teacher_spec, weights, student_path, data = _run_inputs(args, Path(folder), need_data=False)
    teacher, env_factory = _loaded(teacher_spec, weights, args.device)
    student = StudentPolicy.load(student_path, teacher, map_location=args.device)
    dataset = TeacherDataset.load(data) if data is not None else None
    _check_trained_on(student, dataset)
    results = _evaluate_pair(teacher, env_factory, student, args, dataset)
    # what was evaluated: explain and evaluate --run read it like distill's
    write_run(args.out, teacher=teacher_spec, weights=weights, data=data, student=student_path)
    return results


def _demo(args: argparse.Namespace) -> None:
    cfg = DemoConfig(seed=args.seed)
    if args.epochs is not None:
        cfg.distill.epochs = args.epochs
    metrics = run_demo(args.out, cfg, device=args.device)
    print(format_table({k: metrics[k] for k in ("teacher", "student")}))
    stages = ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in metrics["stages"].items())
    print(f"wall time {metrics['wall_s']:.0f} s ({stages}); results in {Path(args.out).resolve()}")
    print(f"explanations: {Path(metrics['report']).resolve()}")


def _explain(args: argparse.Namespace) -> None:
    run_dir = Path(args.run_dir)
    teacher_spec, weights, student_path, data = _run_inputs(args, run_dir, need_data=True)
    teacher, env_factory = _loaded(teacher_spec, weights, args.device)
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
        run_metrics=run_metrics,
        size_search=size_search,
        action_names=ACTION_NAMES.get(teacher_spec),
        steps=args.steps,
    )
    print(f"report: {page.resolve()}")


def _verify(args: argparse.Namespace) -> None:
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


# ---- the parser: one function per command adds its flags -----------------------------------------------------------


def _out_seed(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--out", default=out, help=f"output folder, where its {RUN_FILE} is written (default: {out})")
    p.add_argument("--seed", type=int, default=0)


def _teacher_flags(p: argparse.ArgumentParser, default: str | None, default_help: str) -> None:
    p.add_argument("--teacher", default=default, help=f"{TEACHER_HELP} (default: {default_help})")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)


def _train_teacher_flags(p: argparse.ArgumentParser) -> None:
    _out_seed(p, "runs/teacher")
    p.add_argument("--env", default=DEMO_TEACHER_ENV)
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="agent steps (the collector's frames, after action repeat); default 1,500,000 "
        "(CarRacing-v3: 375,000, i.e. 3M game frames at action repeat 8; HalfCheetah-v5: 1,000,000)",
    )
    p.add_argument(
        "--num-envs", type=POSITIVE_INT, default=None, help="default: 8 (CarRacing-v3: 4, in worker processes)"
    )
    p.add_argument(
        "--frames-per-batch",
        type=POSITIVE_INT,
        default=None,
        help="agent steps per PPO batch (default: 8192; CarRacing-v3: 2048; HalfCheetah-v5: 4096)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=POSITIVE_INT,
        default=None,
        help="batches between checkpoints, where a rerun resumes (default: 5; CarRacing-v3: 2)",
    )
    p.add_argument("--eval-episodes", type=COUNT, default=20)


def _collect_flags(p: argparse.ArgumentParser) -> None:
    _out_seed(p, "runs/collect")
    _teacher_flags(p, "demo", "demo")
    p.add_argument("--episodes", type=POSITIVE_INT, default=30)
    p.add_argument(
        "--exploration",
        type=_exploration,
        default="deterministic",
        metavar="{deterministic,random}",
        help="how the teacher acts: its mode / greedy action, or a draw from its distribution "
        "(the stored label is always its deterministic answer; 'sample' and an epsilon are still accepted)",
    )
    p.add_argument("--epsilon", type=float, default=None, help="epsilon-greedy on top (discrete teachers)")
    p.add_argument("--frame-size", default=None, help="store a small frame per state, e.g. 60x90")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    p.add_argument("--workers", type=POSITIVE_INT, default=1, help="env worker processes (MultiSyncCollector)")
    p.add_argument(
        "--num-envs",
        type=POSITIVE_INT,
        default=None,
        help=f"envs stepping together in this process (default: {BATCHED_ENVS}, {FRAMED_ENVS} with frames, "
        "1 with workers)",
    )
    p.add_argument("--ray-address", default=None, help="run the workers on this Ray cluster (RayCollector)")


def _distill_flags(p: argparse.ArgumentParser) -> None:
    _out_seed(p, "runs/distill")
    _teacher_flags(p, None, "the teacher in the run.json of --data or of its parent, else demo")
    p.add_argument("--data", default="runs/collect", help="a run folder of collect, or its data folder")
    p.add_argument("--eval-episodes", type=COUNT, default=30)
    p.add_argument("--prototypes", type=POSITIVE_INT, default=None, help="P, a fixed pool size (default: 8)")
    p.add_argument("--slots", type=POSITIVE_INT, default=None, help="S, slots per action (default: 2)")
    p.add_argument(
        "--size",
        choices=("auto",),
        default=None,
        help="auto: train the smallest pool (P doubling from the number of actions, S 2 or 3) within tolerance "
        "of an MLP head on held-out episodes (curve in size_search.json / .png); default: --prototypes/--slots",
    )
    p.add_argument("--max-prototypes", type=POSITIVE_INT, default=64, help="with --size auto: the largest P tried")
    p.add_argument(
        "--search-epochs", type=POSITIVE_INT, default=50, help="with --size auto: each candidate's (compressed) epochs"
    )
    p.add_argument("--init", choices=("kmeans", "random"), default="kmeans")
    p.add_argument("--distill", choices=("ce", "kl", "mse"), default=None, help="default: ce / mse")
    p.add_argument("--epochs", type=POSITIVE_INT, default=100)
    p.add_argument("--batch-size", type=POSITIVE_INT, default=32)
    p.add_argument("--lr", type=POSITIVE_FLOAT, default=0.01)
    p.add_argument("--freeze-last", type=COUNT, default=20)
    p.add_argument("--val-fraction", type=FRACTION, default=0.1, help="episodes held out to choose the kept epoch")
    cluster, separation = DEFAULT_CLUSTER_COEFFS["discrete"]  # the same for continuous students
    p.add_argument("--cluster-coeff", type=NON_NEGATIVE_FLOAT, default=None, help=f"default: {cluster}")
    p.add_argument("--separation-coeff", type=NON_NEGATIVE_FLOAT, default=None, help=f"default: {separation}")
    # --projection-*: the names of earlier releases, kept for one more
    p.add_argument("--push-start", "--projection-start", type=COUNT, default=10, help="first push epoch")
    p.add_argument("--push-every", "--projection-every", type=POSITIVE_INT, default=2, help="epochs between pushes")
    p.add_argument(
        "--collapse-guard",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="at each push, re-seed prototypes no slot uses while slots share others (DistillConfig.collapse_guard)",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="compile the training step with torch.compile (faster steps after seconds of compiling; "
        "on a CPU it needs a C++ compiler)",
    )
    p.add_argument("--logger", choices=("csv", "tensorboard"), default="csv")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
    _online_flags(p)


def _online_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--online", type=COUNT, default=0, help="DAgger rounds after the offline epochs (0: none)")
    p.add_argument("--online-frames", type=POSITIVE_INT, default=2000, help="states collected per round")
    p.add_argument(
        "--online-eval-episodes", type=int, default=10, help="student episodes after each round (0: none, no plot)"
    )
    p.add_argument("--beta", type=float, default=0.5, help="round 0's chance of the teacher's action (×0.5 per round)")
    p.add_argument(
        "--keep",
        choices=("faithful", "retrain", "best", "last"),
        default="faithful",
        help="the student left after the rounds: of the rounds' and a fresh one trained on the aggregated dataset, "
        "the most faithful on held-out visited episodes; the fresh one; the round agreeing most on its evaluation "
        "episodes; or the last round's",
    )


def _evaluate_flags(p: argparse.ArgumentParser) -> None:
    _out_seed(p, "runs/evaluate")
    p.add_argument(
        "--run",
        default=None,
        help=f"the run folder of distill whose {RUN_FILE} names the teacher, student and data not given as flags "
        "(default: the folder of --student when it has one, else runs/distill)",
    )
    _teacher_flags(p, None, "the run's")
    p.add_argument("--student", default=None, help="a student.pt (default: the run's)")
    p.add_argument("--data", default=None, help="teacher dataset for fidelity on its states (default: the run's)")
    p.add_argument("--eval-episodes", type=COUNT, default=30)


def _explain_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help=f"a run folder of distill or demo, e.g. runs/distill (reads its {RUN_FILE})")
    _teacher_flags(p, None, f"{RUN_FILE}'s")
    p.add_argument("--student", default=None, help=f"default: {RUN_FILE}'s")
    p.add_argument("--data", default=None, help=f"default: {RUN_FILE}'s")
    p.add_argument("--out", default=None, help="default: RUN_DIR/report")
    p.add_argument("--steps", type=POSITIVE_INT, default=400, help="steps of the explained evaluation episode")


def _demo_flags(p: argparse.ArgumentParser) -> None:
    _out_seed(p, "runs/demo")
    p.add_argument("--epochs", type=POSITIVE_INT, default=None, help="distillation epochs (default 100)")


class Command(NamedTuple):
    name: str
    run: Callable[[argparse.Namespace], dict | None]
    help: str
    flags: Callable[[argparse.ArgumentParser], None]


COMMANDS = (
    Command(
        "train-teacher", _train_teacher, "train a PPO teacher with TorchRL (resumes from --out)", _train_teacher_flags
    ),
    Command("collect", _collect, "collect a teacher dataset into a replay buffer on disk", _collect_flags),
    Command("distill", _distill, "distil a teacher dataset into Shared-PW-Net (resumes from --out)", _distill_flags),
    Command("evaluate", _evaluate, "evaluate a distilled student against its teacher", _evaluate_flags),
    Command("explain", _explain, "write the HTML explanation report of a run folder", _explain_flags),
    Command("demo", _demo, "bundled teacher → 30 episodes → Shared-PW-Net → evaluation", _demo_flags),
    Command(
        "verify",
        _verify,
        "check a teacher dataset: its files, sizes, hashes, meta.json and values",
        lambda p: p.add_argument("data", help="a teacher dataset folder, or the run folder of collect"),
    ),
)


def build_parser() -> argparse.ArgumentParser:
    """The ``protopool`` argument parser: one sub-command per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="protopool", description=__doc__)
    parser.add_argument(
        "--threads", type=POSITIVE_INT, default=1, help="torch CPU threads (tiny nets run fastest on 1)"
    )
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error, not one line")
    parser.add_argument(
        "--device",
        default=None,
        help="where teachers and students act and train, e.g. cpu, cuda, cuda:1 (default: cuda when available); "
        "envs step on the CPU",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        p.set_defaults(fn=command.run)
        command.flags(p)
    return parser


def _written_folder(args: argparse.Namespace) -> str | None:
    """The folder a command writes, locked for its duration (under torchrun only rank 0
    writes: the other ranks take no lock)."""
    if os.environ.get("RANK", "0") != "0" or args.command in ("explain", "verify"):
        return None
    return getattr(args, "out", None)


def main(argv: list[str] | None = None) -> int:
    """Run ``protopool`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        args.device = resolve_device(args.device)
        with run_lock(_written_folder(args)):
            metrics = args.fn(args)
    except USER_ERRORS as err:
        if args.debug:
            raise
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)  # one line, whatever the message
        return 1
    if metrics is not None:  # demo and explain write their own; other torchrun ranks write nothing
        write_metrics(Path(args.out), metrics)
        print(f"metrics: {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
