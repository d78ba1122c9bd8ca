"""Measure the Pong DQN teacher as TorchRL wraps it: greedy and the paper's protocol (2.5%
random actions), BatchNorm on running statistics vs per-frame statistics (as the original
ran), and evaluation speed (episodes per minute, several envs stepping together).

    python benchmarks/pong_teacher.py --episodes 4 --out benchmarks/results/pong-dqn
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_protopool.evaluation import run_episodes
from torchrl_protopool.teachers import DEFAULT_WEIGHTS
from torchrl_protopool.teachers.pong import load_pong_dqn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS["pong-dqn"]))
    parser.add_argument("--episodes", type=int, default=4, help="episodes of the epsilon protocol per BN mode")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--out", default="benchmarks/results/pong-dqn")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {}
    for per_frame_bn in (False, True):
        teacher, env_factory = load_pong_dqn(args.weights, per_frame_bn=per_frame_bn)
        mode = "per_frame_bn" if per_frame_bn else "running_bn"
        for protocol, eps, episodes in (("greedy", 0.0, 1), ("epsilon_0.025", 0.025, args.episodes)):
            t0 = time.perf_counter()
            res = run_episodes(env_factory, teacher.actor, episodes, seed=10_000, num_envs=args.num_envs, epsilon=eps)
            minutes = (time.perf_counter() - t0) / 60
            results[f"{mode}/{protocol}"] = {
                "returns": res["returns"],
                "return_mean": res["return_mean"],
                "return_se": res["return_se"],
                "steps": res["steps"],
                "episodes_per_minute": episodes / minutes,
                "num_envs": min(args.num_envs, episodes),
            }
            print(mode, protocol, res["returns"], f"{episodes / minutes:.2f} episodes/min", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "teacher.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
