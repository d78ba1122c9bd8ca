"""Eager vs compiled distillation: the cold and the warm compile, and whether compiled students
are as faithful as eager ones.

Workloads: ``demo`` (the bundled LunarLander teacher, 30 episodes), ``lunarlander-ac`` (its
30-episode Table 1 dataset), each a ``SharedPWNet(teacher)`` with the library's default
``DistillConfig`` (100 epochs); ``pong-sized`` (synthetic 1536-d latents, Pong's latent size, as
``scale.py`` writes them; ``--pong-epochs`` epochs: time only). Per workload and seed, three
fresh processes on one thread each, one after the other: ``eager``; ``cold``, compiled with an
empty Inductor cache; ``warm``, compiled again on the cache ``cold`` left. Each reports the seconds of
``Distiller.fit``; the real workloads also the held-out agreement or MSE on ``--heldout-episodes``
teacher episodes seeded apart, and the return over ``--episodes`` episodes.

    PROTOPOOL_TEACHERS_DIR=... python benchmarks/compile_speed.py --seeds 3

Writes ``OUT/compile_speed.json`` (every run, and per workload the mean ± SE over seeds) and
``OUT/compile_speed.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch
from ratios import pm

from torchrl_protopool import DistillConfig, Distiller, SharedPWNet, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import dataset_fidelity, evaluate, mean_se
from torchrl_protopool.teachers import load_named_teacher

WORKLOADS = ("demo", "lunarlander-ac", "pong-sized")
MODES = ("eager", "cold", "warm")


def dataset(workload: str, scratch: Path, split: str) -> TeacherDataset:
    """The workload's training (``"train"``) or held-out (``"heldout"``) dataset, made once."""
    path = scratch / "data" / workload / split
    if (path / "meta.json").exists():
        return TeacherDataset.load(path)
    if workload == "pong-sized":
        from scale import write_synthetic

        write_synthetic(path, 20_000)
        return TeacherDataset.load(path)
    teacher, env_factory = load_named_teacher(workload)
    episodes, seed = (30, 0) if split == "train" else (5, 90_000)
    return collect_teacher_dataset(env_factory(), teacher, episodes, path, seed=seed, progress=False)


def child(workload: str, mode: str, seed: int, args: argparse.Namespace) -> dict:
    """One fit in this process (``mode`` says eager or compiled; the cache folder is the caller's)."""
    torch.set_num_threads(1)
    scratch = Path(args.scratch)
    train = dataset(workload, scratch, "train")
    if workload == "pong-sized":
        from scale import wide_teacher

        teacher, env_factory = wide_teacher(), None
        config = DistillConfig(epochs=args.pong_epochs, freeze_last=1, val_fraction=0.0, seed=seed)
    else:
        teacher, env_factory = load_named_teacher(workload)
        config = DistillConfig(seed=seed)
        if args.epochs is not None:  # a short check of the script; the results use the default schedule
            config = DistillConfig(epochs=args.epochs, freeze_last=1, seed=seed)
    distiller = Distiller(SharedPWNet(teacher), train, config, logger=None, progress=False, compile=mode != "eager")
    t0 = time.perf_counter()
    distiller.fit(resume=False)
    row = {"workload": workload, "mode": mode, "seed": seed, "fit_s": time.perf_counter() - t0}
    if env_factory is not None:
        student = distiller.student
        row["held_out"] = dataset_fidelity(student, teacher, dataset(workload, scratch, "heldout"))
        res = evaluate(env_factory, {"student": student}, args.episodes, seed=40_000 + seed, progress=False)
        row["return_mean"] = res["student"]["return_mean"]
    return row


def spawn(workload: str, mode: str, seed: int, cache: Path, args: argparse.Namespace) -> subprocess.Popen:
    argv = [sys.executable, __file__, "--child", workload, mode, str(seed), *forwarded(args)]
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, text=True)


def result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode:
        raise RuntimeError(f"{proc.args} exited with {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def forwarded(args: argparse.Namespace) -> list[str]:
    return [
        "--scratch", args.scratch, "--episodes", str(args.episodes), "--pong-epochs", str(args.pong_epochs),
        *(["--epochs", str(args.epochs)] if args.epochs is not None else []),
    ]  # fmt: skip


def measure_seed(workload: str, seed: int, args: argparse.Namespace) -> list[dict]:
    """Eager, then cold, then warm, each in its own process and alone (two such processes side
    by side each ran about half as fast on the 2-core machine here); the cache starts empty."""
    cache = Path(args.scratch) / "inductor" / f"{workload}-seed{seed}"
    shutil.rmtree(cache, ignore_errors=True)
    dataset(workload, Path(args.scratch), "train")
    if workload != "pong-sized":
        dataset(workload, Path(args.scratch), "heldout")
    return [result(spawn(workload, mode, seed, cache, args)) for mode in MODES]


def summarise(rows: list[dict]) -> list[dict]:
    """Per workload: each mode's seconds, held-out fidelity and return, mean ± SE over seeds."""
    table = []
    for workload in dict.fromkeys(r["workload"] for r in rows):
        entry = {"workload": workload, "seeds": len({r["seed"] for r in rows if r["workload"] == workload})}
        for mode in MODES:
            mine = [r for r in rows if (r["workload"], r["mode"]) == (workload, mode)]
            entry[f"{mode}_s"] = mean_se([r["fit_s"] for r in mine])
            if "held_out" in mine[0]:
                metric = next(k for k in ("dataset_accuracy", "dataset_mse") if k in mine[0]["held_out"])
                entry["metric"] = metric
                entry[f"{mode}_{metric}"] = mean_se([r["held_out"][metric] for r in mine])
                entry[f"{mode}_return"] = mean_se([r["return_mean"] for r in mine])
        table.append(entry)
    return table


def markdown(table: list[dict]) -> str:
    lines = [
        "| workload | seeds | eager s | compiled, cold cache s | compiled, warm cache s | held-out eager / compiled "
        "| return eager / compiled |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in table:
        metric = e.get("metric")
        fidelity = "—"
        if metric:
            fidelity = f"{metric.removeprefix('dataset_')} {pm(e['eager_' + metric], 4)} / {pm(e['warm_' + metric], 4)}"
        returns = f"{pm(e['eager_return'], 1)} / {pm(e['warm_return'], 1)}" if metric else "—"
        lines.append(
            f"| {e['workload']} | {e['seeds']} | {pm(e['eager_s'], 1)} | {pm(e['cold_s'], 1)} "
            f"| {pm(e['warm_s'], 1)} | {fidelity} | {returns} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=WORKLOADS)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per student")
    parser.add_argument("--pong-epochs", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=None, help="override the real workloads' 100 (a quick check)")
    parser.add_argument("--out", default="benchmarks/results/core")
    parser.add_argument("--scratch", default="/tmp/protopool-compile", help="datasets and caches (not committed)")
    parser.add_argument("--child", nargs=3, metavar=("WORKLOAD", "MODE", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], args.child[1], int(args.child[2]), args)))
        return
    out = Path(args.out) / "compile_speed.json"
    rows = json.loads(out.read_text())["rows"] if out.exists() else []
    done = {(r["workload"], r["seed"]) for r in rows}
    for workload in args.workloads:
        for seed in range(1 if workload == "pong-sized" else args.seeds):
            if (workload, seed) not in done:
                rows += measure_seed(workload, seed, args)
                table = summarise(rows)
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text(json.dumps({"table": table, "rows": rows}, indent=2))
                out.with_suffix(".md").write_text(markdown(table))
                print(f"{workload} seed {seed}: " + ", ".join(f"{r['mode']} {r['fit_s']:.1f} s" for r in rows[-3:]))
    print(markdown(summarise(rows)))


if __name__ == "__main__":
    main()
