"""Measure the Pong DQN teacher as TorchRL wraps it: greedy and the paper's protocol (2.5%
random actions), BatchNorm on running statistics vs per-frame statistics (as the original
ran), and evaluation speed (episodes per minute, several envs stepping together).

    python benchmarks/pong_teacher.py --episodes 4 --out benchmarks/results/pong-dqn
    python benchmarks/pong_teacher.py --speed-only --num-envs 8 --out benchmarks/results/pong-dqn

Speed, student vs teacher in the same process: agent steps per second of the teacher and of a
Shared-PW-Net P8-S2 on its encoder, every step of ``--num-envs`` envs stepping together counted
(the student's weights do not change its cost), and the episodes per minute that makes at the
teacher's episode length. Written to OUT/speed.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, SerialEnv

from torchrl_protopool import SharedPWNet
from torchrl_protopool.envs import keep_num_threads
from torchrl_protopool.evaluation import EpsilonRandomAction, run_episodes
from torchrl_protopool.teachers import default_weights
from torchrl_protopool.teachers.pong import load_pong_dqn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--weights",
        default=default_weights("pong-dqn"),
        help="pong-cnn-900.pkl (default: in PROTOPOOL_TEACHERS_DIR)",
    )
    parser.add_argument("--episodes", type=int, default=4, help="episodes of the epsilon protocol per BN mode")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--speed-steps", type=int, default=500, help="agent steps per env of each speed run")
    parser.add_argument(
        "--episode-length", type=int, default=2356, help="agent steps per episode (the teacher dataset's: 70,674 / 30)"
    )
    parser.add_argument("--speed-only", action="store_true", help="skip the return part")
    parser.add_argument("--out", default="benchmarks/results/pong-dqn")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.speed_only:
        (out / "teacher.json").write_text(json.dumps(measure_returns(args), indent=2))
    (out / "speed.json").write_text(json.dumps(measure_speed(args), indent=2))


def _steps_per_s(env_factory, policy, num_envs: int, steps: int) -> float:
    """Agent steps per second of ``policy`` on ``num_envs`` envs stepping together
    (Collector, auto-reset, the protocol's 2.5% random actions), every step counted."""
    env = SerialEnv(num_envs, env_factory)
    env.set_seed(10_000)
    acting = TensorDictSequential(policy, EpsilonRandomAction(env.action_spec[0], 0.025))
    collector = Collector(
        env,
        acting,
        frames_per_batch=num_envs * steps,
        total_frames=-1,
        exploration_type=ExplorationType.DETERMINISTIC,
        auto_register_policy_transforms=False,
    )
    t0 = time.perf_counter()
    next(iter(collector))
    seconds = time.perf_counter() - t0
    with keep_num_threads():
        collector.shutdown()
    return num_envs * steps / seconds


def measure_speed(args: argparse.Namespace) -> dict:
    """Teacher and student alternately in this process (teacher, student, teacher,
    student: a change of load hits both), same envs and seeds."""
    teacher, env_factory = load_pong_dqn(args.weights)
    policies = {"teacher": teacher.actor, "student P8-S2": SharedPWNet(teacher, 8, 2)}
    rates: dict[str, list[float]] = {name: [] for name in policies}
    for _ in range(2):
        for name, policy in policies.items():
            with torch.no_grad():
                rates[name].append(_steps_per_s(env_factory, policy, args.num_envs, args.speed_steps))
            print(name, f"{rates[name][-1]:.1f} agent steps/s", flush=True)
    results: dict = {
        "num_envs": args.num_envs,
        "steps_per_env": args.speed_steps,
        "episode_length": args.episode_length,
    }
    for name, values in rates.items():
        mean = sum(values) / len(values)
        results[name] = {"steps_per_s": values, "episodes_per_minute": mean * 60 / args.episode_length}
    results["student_over_teacher_steps_per_s"] = sum(rates["student P8-S2"]) / sum(rates["teacher"])
    return results


def measure_returns(args: argparse.Namespace) -> dict:
    """Greedy and epsilon-protocol returns with each BatchNorm mode."""
    results = {}
    for per_frame_bn in (False, True):
        teacher, env_factory = load_pong_dqn(args.weights, per_frame_bn=per_frame_bn)
        mode = "per_frame_bn" if per_frame_bn else "running_bn"
        for protocol, eps, episodes in (("greedy", 0.0, 1), ("epsilon_0.025", 0.025, args.episodes)):
            t0 = time.perf_counter()
            res = run_episodes(env_factory, teacher.actor, episodes, seed=10_000, num_envs=args.num_envs, epsilon=eps)
            res["episodes_per_minute"] = episodes / (time.perf_counter() - t0) * 60
            keep = ("returns", "return_mean", "return_se", "steps", "episodes_per_minute")
            results[f"{mode}/{protocol}"] = {
                **{key: res[key] for key in keep},
                "num_envs": min(args.num_envs, episodes),
            }
            print(mode, protocol, res["returns"], f"{res['episodes_per_minute']:.2f} episodes/min", flush=True)
    return results


if __name__ == "__main__":
    main()
