"""Table 2 of the paper: Shared-PW-Net over P prototypes × S slots × init (random, k-means).

    python benchmarks/table2.py --teacher lunarlander-ac --seeds 15 --episodes 30 \
        --grid 4x1,8x2,8x3,12x3 --out benchmarks/results/lunarlander-ac

Shares OUT/data and OUT/runs with table1.py (same dataset, per-seed results, resumable);
writes OUT/table2.json, OUT/table2.md and OUT/table2.png.
"""

from __future__ import annotations

import argparse

from harness import PROTOCOLS, ModelSpec, Protocol, add_protocol_arguments, run_table

from torchrl_protopool import Teacher


def grid_models(grid: str) -> list[ModelSpec]:
    pairs = [tuple(int(v) for v in item.split("x")) for item in grid.split(",")]
    return [
        ModelSpec(f"Shared-PW-Net P{p}-S{s} {init}", "shared", p, s, init)
        for p, s in pairs
        for init in ("random", "kmeans")
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_protocol_arguments(parser)
    parser.add_argument(
        "--grid", default=None, help="PxS pairs, comma separated (default: the paper's, or N·1, 2N·2, 2N·3, 3N·3)"
    )
    args = parser.parse_args()

    def models(teacher: Teacher) -> list[ModelSpec]:
        n = teacher.num_actions
        grid = args.grid or PROTOCOLS.get(args.teacher, Protocol()).grid
        return grid_models(grid or f"{n}x1,{2 * n}x2,{2 * n}x3,{3 * n}x3")

    run_table(args, models, "table2", "Table 2")


if __name__ == "__main__":
    main()
