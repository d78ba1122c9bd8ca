"""The core-speed ratios on a GPU, in under 5 minutes: run it once whenever a CUDA machine is
at hand and commit its JSON (the project never needs one; everything runs on the CPU).

    python benchmarks/gpu_speed.py                  # writes benchmarks/results/gpu/gpu_speed.{json,png}
    python benchmarks/gpu_speed.py --device cpu --quick --out /tmp/g   # what the test runs

Distillation epochs (ours against the plain loop of ``core_speed.py``, both on the GPU), the
vmapped seeds, student/teacher forward at batch 1 and 256 on the GPU, and collection (the
envs on the CPU); every figure a ratio measured in this one process.
"""

from __future__ import annotations

import argparse
import time

import core_speed
import torch


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", default="benchmarks/results/gpu")
    parser.add_argument("--data", default="runs/gpu-speed/data", help="a demo dataset (collected if missing)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the script runs, measures nothing")
    args = parser.parse_args(argv)
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here: run it on a GPU machine, or pass --device cpu")
    sizes = ["--epochs", "1", "--repeats", "5", "--members", "2", "--collect-episodes", "1", "--dataset-episodes", "2"]
    if not args.quick:
        sizes = ["--epochs", "5", "--repeats", "300", "--members", "15", "--collect-episodes", "3"]
    t0 = time.perf_counter()
    common = ["--device", args.device, "--out", args.out, "--data", args.data, "--stem", "gpu_speed"]
    results = core_speed.main([*common, *sizes])
    print(f"gpu_speed: {time.perf_counter() - t0:.0f} s")
    return results


if __name__ == "__main__":
    main()
