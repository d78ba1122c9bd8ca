"""What closes the gap on a many-dimension bang-bang teacher: more slots, a larger pool, or rounds?

On one teacher of the matrix (default: the 17-d TD3 humanoid of ``matrix_teachers.py``, in
±0.4 and at its bounds most of the time), the default Shared-PW-Net (``SharedPWNet(teacher)``)
against one change at a time: three slots per dimension, twice the pool, and the default size
followed by online (DAgger) rounds. Every variant trains with the library's defaults otherwise
(:class:`~torchrl_protopool.training.DistillConfig`), on the matrix's dataset, and is measured
as the matrix measures (``--eval-episodes`` fresh episodes per seed, the teacher on the same).

    python benchmarks/many_dims.py --seeds 3

Each (variant, seed) is written to ``OUT/runs/<variant>/seed<s>.json`` when done (resumable);
``OUT/many_dims.json`` / ``.md`` / ``.png`` are rewritten from every row present.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from ratios import pm, ratio_bars
from teacher_matrix import dataset_for, load

from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.modules import default_size
from torchrl_protopool.training import DistillConfig, OnlineConfig
from torchrl_protopool.workflows import distill_run

#: variant → (prototypes × the default's, slots, online rounds)
VARIANTS = {"default": (1, None, False), "3 slots": (1, 3, False), "2x pool": (2, None, False),
            "online": (1, None, True)}  # fmt: skip


def run_variant(variant: str, seed: int, args: argparse.Namespace) -> dict:
    """One student of ``variant``, then it and the teacher on fresh episodes."""
    teacher, env_factory = load(args.teacher)
    dataset = dataset_for(args.teacher, Path(args.data_dir))
    scale, slots, online = VARIANTS[variant]
    p, s = default_size(dataset.meta["num_actions"])
    size = (p * scale, slots or s)
    t0 = time.perf_counter()
    run = distill_run(
        Path(args.work_dir) / args.teacher / variant.replace(" ", "_") / f"seed{seed}", teacher, dataset,
        DistillConfig(seed=seed), size=size, online=OnlineConfig() if online else None, env_factory=env_factory,
        logger=None, progress=False, device="cpu",
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    policies = {"teacher": teacher.actor, "student": run.student}
    res = evaluate(
        env_factory, policies, args.eval_episodes, seed=50_000 + 1_000 * seed, teacher=teacher, progress=False
    )
    t, r = res["teacher"]["return_mean"], res["student"]["return_mean"]
    row = {"variant": variant, "seed": seed, "prototypes": size[0], "slots": size[1], "online": online}
    row |= {"seconds": seconds, "teacher_return": t, "return_mean": r, "ratio": 1 + (r - t) / abs(t)}
    row["fidelity"] = res["student"]["fidelity"]
    row["offline_gate"] = run.metrics.get("fidelity_gate")
    return row


def write_outputs(rows: list[dict], out: Path, teacher: str) -> None:
    """``many_dims.json`` (table and rows), ``.md``, ``.png``: ratio mean ± SE per variant."""
    table = []
    for variant in VARIANTS:
        mine = [r for r in rows if r["variant"] == variant]
        if mine:
            entry = {"variant": variant, "seeds": len(mine), "size": f"P{mine[0]['prototypes']}-S{mine[0]['slots']}"}
            entry |= {"ratio": mean_se([r["ratio"] for r in mine]), "min_ratio": min(r["ratio"] for r in mine)}
            entry["seconds"] = mean_se([r["seconds"] for r in mine])
            table.append(entry)
    (out / "many_dims.json").write_text(json.dumps({"teacher": teacher, "table": table, "rows": rows}, indent=2))
    lines = ["| variant | size | seeds | student / teacher (min) | seconds |", "|---|---|---|---|---|"]
    for e in table:
        ratio, seconds = pm(e["ratio"]), f"{e['seconds'][0]:.0f}"
        lines.append(f"| {e['variant']} | {e['size']} | {e['seeds']} | {ratio} ({e['min_ratio']:.3f}) | {seconds} |")
    (out / "many_dims.md").write_text("\n".join(lines) + "\n")
    labels = [f"{e['variant']}\n{e['size']}" for e in table]
    ratio_bars(labels, {teacher: [e["ratio"] for e in table]}, out / "many_dims.png", 0.95, figsize=(5.0, 3.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", default="sb3-td3-humanoid")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", default="benchmarks/results/many_dims")
    parser.add_argument("--data-dir", default="/tmp/protopool-matrix/data", help="the matrix's datasets (shared)")
    parser.add_argument("--work-dir", default="/tmp/protopool-many-dims/runs", help="student runs (not committed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    for seed in range(args.seeds):
        for variant in VARIANTS:
            path = out / "runs" / variant.replace(" ", "_") / f"seed{seed}.json"
            if not path.exists():
                row = run_variant(variant, seed, args)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(row, indent=2))
                print(f"{variant} seed {seed}: {row['ratio']:.3f}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/seed*.json"))]
    write_outputs(rows, out, args.teacher)
    print((out / "many_dims.md").read_text())


if __name__ == "__main__":
    main()
