"""``protopool``: train a teacher, collect its dataset, distil, evaluate, or run the demo."""

from __future__ import annotations

import argparse
import functools
import json
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from torchrl_protopool.data import TeacherDataset, collect_teacher_dataset
from torchrl_protopool.distributed import init_from_env, world
from torchrl_protopool.evaluation import evaluate, mean_se, run_episodes
from torchrl_protopool.explain.report import ACTION_NAMES, write_report
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import wrap_teacher
from torchrl_protopool.pipeline import DemoConfig, format_table, run_demo, write_metrics
from torchrl_protopool.teachers import DEMO_TEACHER_ENV, load_named_teacher
from torchrl_protopool.teachers.ppo import PPOConfig, carracing_config, ppo_teacher_encoder, train_ppo_teacher
from torchrl_protopool.training.distiller import DistillConfig, Distiller
from torchrl_protopool.training.online import OnlineConfig, OnlineDistiller
from torchrl_protopool.training.schedules import PushSchedule

TEACHER_HELP = (
    "'demo' (the bundled LunarLander teacher), 'carracing-ppo' (the project's CarRacing PPO), a "
    "third-party teacher (lunarlander-ac, lunarlander-td3, pong-dqn; see --weights), or the teacher.pt "
    "written by train-teacher"
)


def _train_teacher(args: argparse.Namespace) -> dict:
    overrides = {"seed": args.seed}
    overrides.update({"total_frames": args.frames} if args.frames else {})
    overrides.update({"num_envs": args.num_envs} if args.num_envs else {})
    if args.env == "CarRacing-v3":
        cfg = carracing_config(**overrides)
    else:
        cfg = PPOConfig(env_name=args.env, **{"total_frames": 1_500_000, **overrides})
    actor, summary = train_ppo_teacher(cfg, args.out)
    res = run_episodes(cfg.make_env, actor, args.eval_episodes, seed=args.seed + 10_000)
    teacher = wrap_teacher(actor, ppo_teacher_encoder(actor, cfg), env=cfg.make_env())
    metrics = {"teacher": res, "train": summary, "latent_dim": teacher.latent_dim, "config": asdict(cfg)}
    print(f"teacher return over {res['episodes']} episodes: {res['return_mean']:.2f} ± {res['return_se']:.2f}")
    return metrics


def _collect(args: argparse.Namespace) -> dict:
    teacher, env_factory = load_named_teacher(args.teacher, args.weights)
    env_kwargs = {"from_pixels": True} if args.frame_size is not None else {}
    remote = args.workers > 1 or args.ray_address is not None
    env = functools.partial(env_factory, **env_kwargs) if remote else env_factory(**env_kwargs)
    exploration = args.exploration if args.exploration in ("deterministic", "sample") else float(args.exploration)
    size = tuple(int(v) for v in args.frame_size.split("x")) if args.frame_size else None
    data = collect_teacher_dataset(
        env,
        teacher,
        args.episodes,
        Path(args.out) / "data",
        exploration=exploration,
        frame_size=size,
        seed=args.seed,
        workers=args.workers,
        ray_address=args.ray_address,
        overwrite=args.overwrite,
    )
    mean, se = mean_se(data.meta["teacher_returns"])
    print(f"{len(data)} states from {data.meta['episodes']} episodes, teacher return {mean:.2f}")
    return {"teacher": {"return_mean": mean, "return_se": se, "episodes": data.meta["episodes"]}, "states": len(data)}


def _distill(args: argparse.Namespace) -> dict | None:
    # under torchrun (WORLD_SIZE > 1) every rank trains on its slice of each batch
    distributed = init_from_env()
    teacher, env_factory = load_named_teacher(args.teacher, args.weights)
    dataset = TeacherDataset.load(args.data, batch_size=args.batch_size)
    cfg = DistillConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        freeze_last=args.freeze_last,
        init=args.init,
        distill=args.distill,
        seed=args.seed,
        push=PushSchedule(start=args.push_start, every=args.push_every),
    )
    student = SharedPWNet(teacher, args.prototypes, args.slots)
    student.check_env(env_factory())
    if args.online:
        online = OnlineConfig(rounds=args.online, frames_per_round=args.online_frames, beta=args.beta, keep=args.keep)
        distiller: Distiller = OnlineDistiller(
            student,
            dataset,
            cfg,
            teacher=teacher,
            env_factory=env_factory,
            online=online,
            out_dir=args.out,
            logger=args.logger,
        )
    else:
        distiller = Distiller(student, dataset, cfg, out_dir=args.out, logger=args.logger)
    history = distiller.fit(resume=not args.restart)
    if distributed and world()[0] != 0:
        return None  # rank 0 evaluates and writes
    metrics: dict = {"distill": {"epochs": len(history), "final_loss": history[-1]["loss"]}}
    if args.online:
        metrics["online"] = distiller.rounds
        # which student the metrics are of: a round's, or the one retrained on the aggregate
        retrained = len(distiller.retrain_history)
        metrics["online_kept"] = {"keep": args.keep, "round": distiller.kept_round, "retrain_epochs": retrained}
    if args.eval_episodes > 0:
        metrics.update(_evaluate_pair(teacher, env_factory, student, args, dataset))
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


def _evaluate(args: argparse.Namespace) -> dict:
    teacher, env_factory = load_named_teacher(args.teacher, args.weights)
    student = StudentPolicy.load(args.student, teacher)
    dataset = TeacherDataset.load(args.data) if args.data else None
    return _evaluate_pair(teacher, env_factory, student, args, dataset)


def _demo(args: argparse.Namespace) -> None:
    cfg = DemoConfig(seed=args.seed)
    if args.epochs is not None:
        cfg.distill.epochs = args.epochs
    metrics = run_demo(args.out, cfg)
    print(format_table({k: metrics[k] for k in ("teacher", "student")}))
    print(f"wall time {metrics['wall_s']:.0f} s; results in {Path(args.out).resolve()}")
    print(f"explanations: {Path(metrics['report']).resolve()}")


def _explain(args: argparse.Namespace) -> None:
    run_dir = Path(args.run_dir)
    run = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    teacher_name = args.teacher or run.get("teacher", "demo")
    teacher, env_factory = load_named_teacher(teacher_name, args.weights)
    student_path = Path(args.student) if args.student else run_dir / run.get("student", "student/student.pt")
    student = StudentPolicy.load(student_path, teacher)
    dataset = TeacherDataset.load(Path(args.data) if args.data else run_dir / run.get("data", "data"))
    metrics_file = run_dir / "metrics.json"
    run_metrics = json.loads(metrics_file.read_text()) if metrics_file.exists() else None
    page = write_report(
        Path(args.out) if args.out else run_dir / "report",
        student,
        dataset,
        env_factory,
        run_metrics=run_metrics,
        action_names=ACTION_NAMES.get(teacher_name),
        steps=args.steps,
    )
    print(f"report: {page.resolve()}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="protopool", description=__doc__)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (tiny nets run fastest on 1)")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, fn, help_: str, out: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(fn=fn)
        p.add_argument("--out", default=out, help=f"output folder (default: {out})")
        p.add_argument("--seed", type=int, default=0)
        return p

    p = command(
        "train-teacher", _train_teacher, "train a PPO teacher with TorchRL (resumes from --out)", "runs/teacher"
    )
    p.add_argument("--env", default=DEMO_TEACHER_ENV)
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="agent steps (the collector's frames, after action repeat); default 1,500,000 "
        "(CarRacing-v3: 375,000, i.e. 3M game frames at action repeat 8)",
    )
    p.add_argument("--num-envs", type=int, default=None, help="default: 8 (CarRacing-v3: 4, in worker processes)")
    p.add_argument("--eval-episodes", type=int, default=20)

    for name, fn, help_, out in (
        ("collect", _collect, "collect a teacher dataset into a replay buffer on disk", "runs/collect"),
        ("distill", _distill, "distil a teacher dataset into Shared-PW-Net (resumes from --out)", "runs/distill"),
        ("evaluate", _evaluate, "evaluate a distilled student against its teacher", "runs/evaluate"),
    ):
        p = command(name, fn, help_, out)
        p.add_argument("--teacher", default="demo", help=TEACHER_HELP)
        p.add_argument(
            "--weights",
            default=None,
            help="a third-party teacher's state dict (default: ../shared/teachers), or a teacher.pt for carracing-ppo "
            "(default: the shipped one)",
        )
        if name == "collect":
            p.add_argument("--episodes", type=int, default=30)
            p.add_argument("--exploration", default="deterministic", help="deterministic, sample, or an epsilon")
            p.add_argument("--frame-size", default=None, help="store a small frame per state, e.g. 60x90")
            p.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
            p.add_argument("--workers", type=int, default=1, help="env worker processes (MultiSyncCollector)")
            p.add_argument("--ray-address", default=None, help="run the workers on this Ray cluster (RayCollector)")
        if name in ("distill", "evaluate"):
            p.add_argument("--data", default=None if name == "evaluate" else "runs/collect/data")
            p.add_argument("--eval-episodes", type=int, default=30)
        if name == "evaluate":
            p.add_argument("--student", default="runs/distill/student.pt")
        if name == "distill":
            p.add_argument("--prototypes", type=int, default=8)
            p.add_argument("--slots", type=int, default=2)
            p.add_argument("--init", choices=("kmeans", "random"), default="kmeans")
            p.add_argument("--distill", choices=("ce", "kl", "mse"), default=None, help="default: ce / mse")
            p.add_argument("--epochs", type=int, default=100)
            p.add_argument("--batch-size", type=int, default=32)
            p.add_argument("--lr", type=float, default=0.01)
            p.add_argument("--freeze-last", type=int, default=20)
            # --projection-*: the names of earlier releases, kept for one more
            p.add_argument("--push-start", "--projection-start", type=int, default=10, help="first push epoch")
            p.add_argument("--push-every", "--projection-every", type=int, default=2, help="epochs between pushes")
            p.add_argument("--logger", choices=("csv", "tensorboard"), default="csv")
            p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
            p.add_argument("--online", type=int, default=0, help="DAgger rounds after the offline epochs (0: none)")
            p.add_argument("--online-frames", type=int, default=2000, help="states collected per round")
            p.add_argument(
                "--beta", type=float, default=0.5, help="round 0's chance of the teacher's action (×0.5 per round)"
            )
            p.add_argument(
                "--keep",
                choices=("best", "last", "retrain"),
                default="retrain",
                help="the student left after the rounds: the round agreeing most on its own states, the last, "
                "or a fresh one trained on the aggregated dataset",
            )

    p = sub.add_parser("explain", help="write the HTML explanation report of a run folder")
    p.set_defaults(fn=_explain)
    p.add_argument("run_dir", help="a run folder, e.g. runs/demo (reads its run.json)")
    p.add_argument("--teacher", default=None, help=TEACHER_HELP + " (default: run.json's)")
    p.add_argument("--weights", default=None)
    p.add_argument("--student", default=None, help="default: RUN_DIR/student/student.pt")
    p.add_argument("--data", default=None, help="default: RUN_DIR/data")
    p.add_argument("--out", default=None, help="default: RUN_DIR/report")
    p.add_argument("--steps", type=int, default=400, help="steps of the explained evaluation episode")

    p = command("demo", _demo, "bundled teacher → 30 episodes → Shared-PW-Net → evaluation", "runs/demo")
    p.add_argument("--epochs", type=int, default=None, help="distillation epochs (default 100)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    metrics = args.fn(args)
    if metrics is not None:  # the demo writes its own; other torchrun ranks write nothing
        write_metrics(Path(args.out), metrics)
        print(f"metrics: {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
