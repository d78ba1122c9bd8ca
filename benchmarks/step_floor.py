"""The floor of one training step on this machine: the bare loop of ``core_speed.py``
(:func:`core_speed.plain_step`: the head, the five loss terms, Adam (fused, as the library's, or
``--adam foreach``), eager or with ``--compile`` (the loss and its backward through
``torch.compile``, as ``Distiller(compile=True)``; its compile time is not counted); tensors in RAM) on
synthetic latents of each ``--dims``, batch ``--batch-size``, one thread; the seconds an epoch
of ``--rows`` rows would take at that rate. No library code between the steps: what the
library's epoch is compared with.

    python benchmarks/step_floor.py --dims 64 1536 --out benchmarks/results/scale

Writes ``OUT/step_floor.json`` (``OUT/step_floor_foreach.json`` with ``--adam foreach``,
``OUT/step_floor_compiled.json`` with ``--compile``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import core_speed
import torch

from torchrl_protopool.evaluation import mean_se
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.training.compile import compiled_step


def step_seconds(
    dim: int, batch: int, steps: int, repeats: int, adam: str = "fused", compiled: bool = False
) -> tuple[float, float | None]:
    """Mean ± SE over ``repeats`` of the seconds per step of ``steps`` bare steps at ``dim``."""
    torch.manual_seed(0)
    head = PrototypeHead(dim, num_actions=4, num_prototypes=8, num_slots=2).train()
    latents, labels = torch.randn(steps * batch, dim), torch.randint(0, 4, (steps * batch,))
    opt = torch.optim.Adam(head.parameters(), lr=0.01, weight_decay=1e-8, **{adam: True})
    loss = core_speed.plain_loss
    if compiled:
        loss = compiled_step(loss)
        core_speed.plain_step(head, latents[:batch], labels[:batch], opt, loss)  # compiles, not timed
    per_step = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for idx in torch.randperm(len(latents)).split(batch):
            core_speed.plain_step(head, latents[idx], labels[idx], opt, loss)
        per_step.append((time.perf_counter() - t0) / steps)
    return mean_se(per_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", type=int, nargs="+", default=[64, 1536])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--adam", choices=("fused", "foreach"), default="fused", help="Adam's implementation")
    parser.add_argument("--compile", action="store_true", help="the loss and its backward through torch.compile")
    parser.add_argument("--out", default="benchmarks/results/scale")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for dim in args.dims:
        mean, se = step_seconds(dim, args.batch_size, args.steps, args.repeats, args.adam, args.compile)
        epoch = mean * args.rows / args.batch_size
        rows.append({"dim": dim, "step_s": mean, "step_se": se, "epoch_s": epoch, "rows": args.rows})
        print(f"latent {dim}: {mean * 1e3:.3f} ms per step of {args.batch_size}; {args.rows:,} rows: {epoch:.1f} s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "step_floor" + ("" if args.adam == "fused" else f"_{args.adam}") + ("_compiled" if args.compile else "")
    result = {"batch_size": args.batch_size, "adam": args.adam, "compiled": args.compile, "rows": rows}
    (out / f"{stem}.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
