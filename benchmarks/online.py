"""Offline-only vs online (DAgger) distillation with the same number of teacher labels.

    python benchmarks/online.py --teacher lunarlander-ac --seeds 5 --episodes 30 \
        --out benchmarks/results/online/lunarlander-ac

Offline: Shared-PW-Net on the whole teacher dataset (OUT/../<teacher>/data from table1.py, or
collected here: 30 episodes). Online: the same model on the first half of the episodes, then
DAgger rounds that add the other half's worth of labels on states the student visits; --keep
picks the online student evaluated (``OnlineConfig.keep``: the round agreeing most with the
teacher on its own states, the last round's, or a fresh student trained with the offline
schedule on the aggregated dataset). Each
(mode, seed) runs in one of --workers processes and is evaluated over --episodes episodes:
return, and agreement with the teacher on the student's own states; the teacher is evaluated
on the same episodes. Per-seed results in
OUT/runs/<mode>/seed<s>.json (re-running resumes); OUT/online.json, OUT/online.md,
OUT/online.png (mean ± SE over seeds) and OUT/rounds.png (return and agreement per round).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from harness import PAPER_COEFFS, PROTOCOLS, Protocol, aggregate, collect_exploration, write_table
from tqdm.auto import tqdm

from torchrl_protopool import SharedPWNet, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import DistillConfig, Distiller, OnlineConfig, OnlineDistiller


@dataclass(frozen=True)
class OnlineJob:
    """One (mode, seed) run; plain data, so that it pickles into the spawn Pool."""

    teacher_name: str
    weights: str | None
    mode: str  # "teacher", "offline" or "online"
    seed: int
    episodes: int
    rounds: int
    keep: str
    path: Path


def run_one(job: OnlineJob) -> dict:
    """Train (mode "offline" / "online") or take the teacher, evaluate, write OUT/runs/<mode>/seed<s>.json."""
    mode, seed = job.mode, job.seed
    torch.set_num_threads(1)
    teacher, env_factory = load_named_teacher(job.teacher_name, job.weights)
    protocol = PROTOCOLS.get(job.teacher_name, Protocol())
    p, s = protocol.shared or (2 * teacher.num_actions, 2)
    full = TeacherDataset.load(f"benchmarks/results/{job.teacher_name}/data")
    half = full.first_episodes(full.meta["episodes"] // 2)
    # as the committed results: no held-out episodes, the paper's coefficients
    cfg = DistillConfig(seed=seed, val_fraction=0.0, **PAPER_COEFFS)
    history: list[dict] = []
    kept = selection = None
    policy = teacher.actor if mode == "teacher" else SharedPWNet(teacher, p, s)
    if mode == "offline":
        Distiller(policy, full, cfg, logger=None, progress=False).fit(resume=False)
    elif mode == "online":
        frames = (len(full) - len(half)) // job.rounds
        online = OnlineConfig(rounds=job.rounds, frames_per_round=frames, eval_episodes=5, keep=job.keep)
        kwargs = {"teacher": teacher, "env_factory": env_factory, "online": online}
        distiller = OnlineDistiller(policy, half, cfg, logger=None, progress=False, **kwargs)
        distiller.fit(resume=False)
        history, kept, selection = distiller.rounds, distiller.kept_round, distiller.selection
    res = evaluate(
        env_factory,
        {mode: policy},
        job.episodes,
        seed=10_000 + 1_000 * seed,
        teacher=None if mode == "teacher" else teacher,
        epsilon=protocol.eval_epsilon,
        progress=False,
    )[mode]
    row = {
        "model": mode,
        "seed": seed,
        "student": f"P{p}-S{s}",
        "labels": len(full),
        "rounds": history,
        "kept_round": kept,
        "keep": job.keep if mode == "online" else None,
        "selection": selection,  # keep="faithful": each candidate's held-out fidelity, the kept one
        **res,
    }
    job.path.parent.mkdir(parents=True, exist_ok=True)
    job.path.write_text(json.dumps(row))
    return row


def plot_rounds(rows: list[dict], path: Path, discrete: bool) -> None:
    """Per DAgger round, mean ± SE over seeds of the round's return and agreement on its own
    states, beside the teacher, offline and the final online student (30-episode returns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def mean_se0(values: list[float]) -> tuple[float, float]:
        mean, se = mean_se(values)
        return mean, se or 0.0

    online = [r for r in rows if r["model"] == "online"]
    n_rounds = min(len(r["rounds"]) for r in online)
    fid = "accuracy" if discrete else "mse"
    fig, (ax_ret, ax_fid) = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, value in ((ax_ret, lambda rd: rd["return_mean"]), (ax_fid, lambda rd: rd["fidelity"][fid])):
        stats = [mean_se0([value(r["rounds"][i]) for r in online]) for i in range(n_rounds)]
        ax.errorbar(range(n_rounds), *zip(*stats, strict=True), marker="o", capsize=3, label="round (5 episodes)")
        ax.set_xlabel("DAgger round")
    final = {fid: lambda r: r["fidelity"][fid], "return": lambda r: r["return_mean"]}
    for model, color in (("teacher", "tab:gray"), ("offline", "tab:orange"), ("online", "tab:green")):
        for ax, key in ((ax_ret, "return"), (ax_fid, fid)):
            chosen = [r for r in rows if r["model"] == model]
            if not chosen or (key == fid and model == "teacher"):
                continue
            m, se = mean_se0([final[key](r) for r in chosen])
            ax.axhline(m, color=color, ls="--", label=f"{model}{', final' if model == 'online' else ''} (30 episodes)")
            ax.axhspan(m - se, m + se, color=color, alpha=0.15)
    ax_ret.set_ylabel("return (mean ± SE over seeds)")
    ax_fid.set_ylabel(f"{fid} on the student's own states")
    ax_ret.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ensure_dataset(teacher_name: str, weights: str | None) -> Path:
    """Table 1's dataset of the teacher (``benchmarks/results/<teacher>/data``), collected if missing."""
    data_dir = Path(f"benchmarks/results/{teacher_name}/data")
    if not (data_dir / "meta.json").exists():
        teacher, env_factory = load_named_teacher(teacher_name, weights)
        collect = PROTOCOLS.get(teacher_name, Protocol()).collect
        collect_teacher_dataset(env_factory(), teacher, 30, data_dir, **collect_exploration(collect))
    return data_dir


def plan_runs(args: argparse.Namespace, out: Path, student: str) -> tuple[list[OnlineJob], list[dict]]:
    """The (mode, seed) runs not yet in OUT/runs, and the rows of those that are (checked to
    be of the same student and ``--keep``)."""
    jobs, rows = [], []
    for mode in ("teacher", "offline", "online"):
        for seed in range(args.seeds):
            path = out / "runs" / mode / f"seed{seed}.json"
            if not path.exists():
                jobs.append(
                    OnlineJob(args.teacher, args.weights, mode, seed, args.episodes, args.rounds, args.keep, path)
                )
                continue
            row = json.loads(path.read_text())
            if mode != "teacher" and row.get("student", student) != student:
                raise SystemExit(f"{path} is of a {row['student']} student, not {student}: use another --out.")
            if mode == "online" and row.get("keep", "best") != args.keep:
                raise SystemExit(
                    f"{path} kept the {row.get('keep', 'best')} student, not {args.keep}: use another --out."
                )
            rows.append(row)
    return jobs, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", default="lunarlander-ac")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=30, help="evaluation episodes per student")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--keep",
        choices=("best", "last", "retrain", "faithful"),
        default="retrain",
        help="the online student evaluated: the best round, the last, a fresh one trained on the aggregate, "
        "or the most faithful of the rounds' and the fresh one on held-out visited states",
    )
    parser.add_argument("--workers", type=int, default=2, help="processes running the (mode, seed) jobs")
    parser.add_argument("--out", default=None, help="default: benchmarks/results/online/<teacher>")
    args = parser.parse_args()
    out = Path(args.out or f"benchmarks/results/online/{args.teacher}")
    teacher, _ = load_named_teacher(args.teacher, args.weights)
    labels = len(TeacherDataset.load(ensure_dataset(args.teacher, args.weights)))
    p, s = PROTOCOLS.get(args.teacher, Protocol()).shared or (2 * teacher.num_actions, 2)
    student = f"P{p}-S{s}"
    t0 = time.time()
    jobs, rows = plan_runs(args, out, student)
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for row in tqdm(pool.imap_unordered(run_one, jobs), total=len(jobs), desc="runs"):
            rows.append(row)
            print(row["model"], row["seed"], f"{row['return_mean']:.1f}", row.get("fidelity"), flush=True)
    table = aggregate(rows, teacher.discrete)
    title = f"offline vs online (keep {args.keep}), {args.teacher}, Shared-PW-Net {student}: "
    title += f"{args.seeds} seeds x {args.episodes} episodes"
    title += f", {labels} labels"
    write_table(table, out, "online", title, teacher.discrete)
    plot_rounds(rows, out / "rounds.png", teacher.discrete)
    print((out / "online.md").read_text())
    print(f"wall time {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
