"""Table 2 of the paper: Shared-PW-Net over P prototypes × S slots × init (random, k-means).

    python benchmarks/table2.py --teacher lunarlander-ac --seeds 15 --episodes 30 \
        --grid 4x1,8x2,8x3,12x3 --out benchmarks/results/lunarlander-ac

Shares OUT/data and OUT/runs with table1.py (same dataset, per-seed results, resumable);
writes OUT/table2.json, OUT/table2.md and OUT/table2.png.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from torchrl_protopool.benchmark import ModelSpec, aggregate, load_named_teacher, run_protocol, write_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", default="lunarlander-ac", help="demo, lunarlander-ac or lunarlander-td3")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--seeds", type=int, default=15)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--grid", default=None, help="PxS pairs, comma separated (default: N·1, 2N·2, 2N·3, 3N·3)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    out = Path(args.out or f"benchmarks/results/{args.teacher}")
    teacher, _ = load_named_teacher(args.teacher, args.weights)
    n = teacher.num_actions
    grid = args.grid or f"{n}x1,{2 * n}x2,{2 * n}x3,{3 * n}x3"
    pairs = [tuple(int(v) for v in item.split("x")) for item in grid.split(",")]
    models = [
        ModelSpec(f"Shared-PW-Net P{p}-S{s} {init}", "shared", p, s, init)
        for p, s in pairs
        for init in ("random", "kmeans")
    ]
    t0 = time.time()
    rows = run_protocol(
        args.teacher, models, args.seeds, args.episodes, out, weights=args.weights, workers=args.workers
    )
    table = aggregate(rows, teacher.discrete)
    title = f"Table 2, {args.teacher}: {args.seeds} seeds x {args.episodes} episodes"
    write_table(table, out, "table2", title, teacher.discrete)
    print((out / "table2.md").read_text())
    print(f"wall time of this invocation: {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
