"""Measure the Pong DQN teacher as TorchRL wraps it: greedy and the paper's protocol (2.5%
random actions), BatchNorm on running statistics vs per-frame statistics (as the original
ran), and evaluation speed (episodes per minute, several envs stepping together).

    python benchmarks/pong_teacher.py --episodes 4 --out benchmarks/results/pong-dqn
    python benchmarks/pong_teacher.py --speed-only --speed-episodes 8 --out benchmarks/results/pong-dqn

Speed, student vs teacher in the same process on the same episodes: agent steps per second
and episodes per minute of the teacher and of a Shared-PW-Net P8-S2 on its encoder (the
student's weights do not change its cost; an untrained one loses faster, so its episodes
are shorter: compare steps per second). Written to OUT/speed.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_protopool import SharedPWNet
from torchrl_protopool.evaluation import run_episodes
from torchrl_protopool.teachers import DEFAULT_WEIGHTS
from torchrl_protopool.teachers.pong import load_pong_dqn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS["pong-dqn"]))
    parser.add_argument("--episodes", type=int, default=4, help="episodes of the epsilon protocol per BN mode")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--speed-episodes", type=int, default=8, help="episodes per policy of the speed part")
    parser.add_argument("--speed-only", action="store_true", help="skip the return part")
    parser.add_argument("--out", default="benchmarks/results/pong-dqn")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.speed_only:
        (out / "teacher.json").write_text(json.dumps(measure_returns(args), indent=2))
    (out / "speed.json").write_text(json.dumps(measure_speed(args), indent=2))


def _timed(env_factory, policy, episodes: int, num_envs: int, eps: float) -> dict:
    t0 = time.perf_counter()
    res = run_episodes(env_factory, policy, episodes, seed=10_000, num_envs=num_envs, epsilon=eps)
    seconds = time.perf_counter() - t0
    return {
        **res,
        "seconds": seconds,
        "episodes_per_minute": episodes / seconds * 60,
        "steps_per_s": res["steps"] / seconds,
    }


def measure_speed(args: argparse.Namespace) -> dict:
    """Teacher and student, one after the other in this process, on the same episodes."""
    teacher, env_factory = load_pong_dqn(args.weights)
    student = SharedPWNet(teacher, 8, 2)
    results = {}
    for name, policy in (("teacher", teacher.actor), ("student P8-S2", student)):
        res = _timed(env_factory, policy, args.speed_episodes, args.num_envs, 0.025)
        keep = ("episodes", "steps", "seconds", "episodes_per_minute", "steps_per_s", "return_mean")
        results[name] = {key: res[key] for key in keep}
        print(name, {key: round(results[name][key], 2) for key in keep}, flush=True)
    results["student_over_teacher_steps_per_s"] = (
        results["student P8-S2"]["steps_per_s"] / results["teacher"]["steps_per_s"]
    )
    results["num_envs"] = min(args.num_envs, args.speed_episodes)
    return results


def measure_returns(args: argparse.Namespace) -> dict:
    """Greedy and epsilon-protocol returns with each BatchNorm mode."""
    results = {}
    for per_frame_bn in (False, True):
        teacher, env_factory = load_pong_dqn(args.weights, per_frame_bn=per_frame_bn)
        mode = "per_frame_bn" if per_frame_bn else "running_bn"
        for protocol, eps, episodes in (("greedy", 0.0, 1), ("epsilon_0.025", 0.025, args.episodes)):
            res = _timed(env_factory, teacher.actor, episodes, args.num_envs, eps)
            keep = ("returns", "return_mean", "return_se", "steps", "episodes_per_minute")
            results[f"{mode}/{protocol}"] = {
                **{key: res[key] for key in keep},
                "num_envs": min(args.num_envs, episodes),
            }
            print(mode, protocol, res["returns"], f"{res['episodes_per_minute']:.2f} episodes/min", flush=True)
    return results


if __name__ == "__main__":
    main()
