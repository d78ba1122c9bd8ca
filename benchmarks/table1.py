"""Table 1 of the paper: Shared-PW-Net vs PW-Net, PW-Net*, PW-Net**, BC-MLP on one teacher.

    python benchmarks/table1.py --teacher lunarlander-ac --seeds 15 --episodes 30 \
        --out benchmarks/results/lunarlander-ac

Per-seed results land in OUT/runs/ as they finish (re-running resumes); the table goes to
OUT/table1.json, OUT/table1.md and OUT/table1.png.
"""

from __future__ import annotations

import argparse

from harness import PROTOCOLS, ModelSpec, Protocol, add_protocol_arguments, paper_models, run_table

from torchrl_protopool import Teacher


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_protocol_arguments(parser)
    parser.add_argument(
        "--prototypes", type=int, default=None, help="Shared-PW-Net P (default: the teacher's protocol, or 2N)"
    )
    parser.add_argument(
        "--slots", type=int, default=None, help="Shared-PW-Net S (default: the teacher's protocol, or 2)"
    )
    args = parser.parse_args()

    def models(teacher: Teacher) -> list[ModelSpec]:
        p, s = PROTOCOLS.get(args.teacher, Protocol()).shared or (2 * teacher.num_actions, 2)
        return paper_models(args.prototypes or p, args.slots or s, teacher.discrete)

    run_table(args, models, "table1", "Table 1")


if __name__ == "__main__":
    main()
