"""Table 1 of the paper: Shared-PW-Net vs PW-Net, PW-Net*, PW-Net**, BC-MLP on one teacher.

    python benchmarks/table1.py --teacher lunarlander-ac --seeds 15 --episodes 30 \
        --out benchmarks/results/lunarlander-ac

Per-seed results land in OUT/runs/ as they finish (re-running resumes); the table goes to
OUT/table1.json, OUT/table1.md and OUT/table1.png.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from torchrl_protopool.benchmark import aggregate, load_named_teacher, paper_models, run_protocol, write_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", default="lunarlander-ac", help="demo, lunarlander-ac or lunarlander-td3")
    parser.add_argument("--weights", default=None, help="state-dict path (default: ../shared/teachers/...)")
    parser.add_argument("--seeds", type=int, default=15)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--prototypes", type=int, default=None, help="Shared-PW-Net P (default: 2 per action)")
    parser.add_argument("--slots", type=int, default=2, help="Shared-PW-Net S")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    out = Path(args.out or f"benchmarks/results/{args.teacher}")
    teacher, _ = load_named_teacher(args.teacher, args.weights)
    prototypes = args.prototypes or 2 * teacher.num_actions
    t0 = time.time()
    rows = run_protocol(
        args.teacher,
        paper_models(prototypes, args.slots),
        args.seeds,
        args.episodes,
        out,
        weights=args.weights,
        workers=args.workers,
    )
    table = aggregate(rows, teacher.discrete)
    title = f"Table 1, {args.teacher}: {args.seeds} seeds x {args.episodes} episodes"
    write_table(table, out, "table1", title, teacher.discrete)
    print((out / "table1.md").read_text())
    print(f"wall time of this invocation: {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
