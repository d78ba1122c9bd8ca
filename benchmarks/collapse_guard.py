"""The collapse guard (``DistillConfig.collapse_guard``), off against on, on the TD3 teacher.

    python benchmarks/collapse_guard.py --out benchmarks/results/lunarlander-td3/collapse_guard

One dataset of ``--episodes`` deterministic teacher episodes (seed 0). For each pool size
(``--sizes``, P-S) and initial slot assignment (aligned, the default, and the reference's
random logits), ``--seeds`` students train at once (vmapped) with the guard off, then with it
on, ``--epochs`` epochs with the last 10 frozen (pushes every 2 epochs from epoch 10), kept by
held-out MSE. Per seed: the slots' prototypes, whether the kept student is collapsed
(:func:`~torchrl_protopool.training.assignment_collapse`), its held-out MSE, the
prototypes the guard re-seeded; for the seeds the guard changed, the return of both students
over ``--return-episodes`` episodes (the same ones). Writes OUT/collapse_guard_P8-S2.json and
.md (named after ``--sizes``); the dataset goes to OUT/data (not committed).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from harness import PAPER_COEFFS

from torchrl_protopool import DistillConfig, Distiller, SharedPWNet, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import evaluate
from torchrl_protopool.modules import StudentPolicy, Teacher
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training.collapse import assignment_collapse


def train(teacher: Teacher, data: TeacherDataset, size: tuple[int, int], aligned: bool, guard: bool, args) -> tuple:
    """The students of every seed, and per seed what the guard did (re-seeded per push epoch)."""
    guarded = {"collapse_guard": bool(guard), "align_assignment": aligned}
    # the paper's coefficients, as the committed results were trained
    cfg = DistillConfig(epochs=args.epochs, freeze_last=10, **guarded, **PAPER_COEFFS)
    d = Distiller(SharedPWNet(teacher, *size), data, cfg, seeds=range(args.seeds), logger=None, progress=False)
    history = d.fit()
    rows = []
    for i, student in enumerate(d.students):
        rows.append(
            {
                "seed": i,
                "slots": student.head.assigned_prototypes().tolist(),
                "collapsed": assignment_collapse(student.head)["collapsed"],
                "val_mse": d.validation_fidelity(student)["val_mse"],
                "reseeded": sum(h["reseeded"][i] for h in history),
            }
        )
    return d.students, rows


def returns(env_factory, pairs: dict[int, tuple[StudentPolicy, StudentPolicy]], episodes: int) -> dict[int, list]:
    """Per seed, the return of the guard-off and guard-on students on the same episodes."""
    out = {}
    for seed, (off, on) in pairs.items():
        policies = {"off": off, "on": on}
        res = evaluate(
            env_factory, policies, episodes, seed=10_000 + 1_000 * seed, num_envs=min(8, episodes), progress=False
        )
        out[seed] = [res["off"]["return_mean"], res["on"]["return_mean"]]
    return out


def summary(off: list[dict], on: list[dict], ret: dict[int, list]) -> dict:
    """Collapsed seeds, held-out MSE over all seeds and over those the guard changed, their return."""
    changed = [r["seed"] for r in on if r["reseeded"]]

    def mean(values):
        return statistics.fmean(values) if values else None

    return {
        "collapsed": [sum(r["collapsed"] for r in off), sum(r["collapsed"] for r in on)],
        "val_mse": [mean(r["val_mse"] for r in off), mean(r["val_mse"] for r in on)],
        "changed": changed,
        "changed_val_mse": [mean(off[s]["val_mse"] for s in changed), mean(on[s]["val_mse"] for s in changed)],
        "changed_return": [mean(ret[s][0] for s in changed), mean(ret[s][1] for s in changed)],
        "changed_better_mse": sum(on[s]["val_mse"] < off[s]["val_mse"] for s in changed),
        "changed_better_return": sum(ret[s][1] > ret[s][0] for s in changed),
    }


def write_markdown(results: list[dict], path: Path) -> None:
    lines = [
        "| P-S | initial assignment | collapsed (off → on) | held-out MSE, all seeds | seeds changed "
        "| their MSE (off → on) | their return (off → on) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r["summary"]
        n = len(s["changed"])
        lines.append(
            f"| P{r['size'][0]}-S{r['size'][1]} | {'aligned' if r['aligned'] else 'random'} "
            f"| {s['collapsed'][0]} → {s['collapsed'][1]} of {len(r['off'])} "
            f"| {s['val_mse'][0]:.4f} → {s['val_mse'][1]:.4f} | {n} "
            + (
                f"| {s['changed_val_mse'][0]:.4f} → {s['changed_val_mse'][1]:.4f} ({s['changed_better_mse']} better) "
                f"| {s['changed_return'][0]:.1f} → {s['changed_return'][1]:.1f} ({s['changed_better_return']} better) |"
                if n
                else "| – | – |"
            )
        )
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/lunarlander-td3/collapse_guard"))
    p.add_argument("--episodes", type=int, default=15, help="teacher episodes in the dataset")
    p.add_argument("--sizes", nargs="+", default=["8-2"], help="P-S pool sizes, e.g. 8-2 4-2")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--return-episodes", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    teacher, env_factory = load_named_teacher("lunarlander-td3")
    args.out.mkdir(parents=True, exist_ok=True)
    data_dir = args.out / "data"
    if (data_dir / "meta.json").exists():  # a rerun (another --sizes) trains on the same states
        data = TeacherDataset.load(data_dir)
    else:
        data = collect_teacher_dataset(env_factory, teacher, args.episodes, data_dir, seed=0, progress=False)
    results = []
    for size in [tuple(int(x) for x in s.split("-")) for s in args.sizes]:
        for aligned in (True, False):
            start = time.time()
            (off_students, off), (on_students, on) = (train(teacher, data, size, aligned, g, args) for g in (0, 1))
            pairs = {r["seed"]: (off_students[r["seed"]], on_students[r["seed"]]) for r in on if r["reseeded"]}
            ret = returns(env_factory, pairs, args.return_episodes)
            results.append({"size": size, "aligned": aligned, "off": off, "on": on, "returns": ret})
            results[-1]["summary"] = summary(off, on, ret)
            print(size, "aligned" if aligned else "random", results[-1]["summary"], f"{time.time() - start:.0f} s")
    stem = "collapse_guard_" + "_".join(f"P{s.replace('-', '-S')}" for s in args.sizes)
    (args.out / f"{stem}.json").write_text(json.dumps(results, indent=1))
    write_markdown(results, args.out / f"{stem}.md")
    return results


if __name__ == "__main__":
    main()
