"""Evaluate a trained CarRacing PPO teacher on both protocols (its deterministic, mean action):

    python benchmarks/carracing_teacher.py --episodes 10 --out benchmarks/results/carracing-ppo

``standard``: gymnasium's reward over the full episode (the ≥ 700 target); ``paper``: each
frame's reward clipped to [−1, 1], the episode ended after 30 agent steps without a positive
reward (the paper's scale: its black box scored 218.41 ± 3.00). Both on the same episode
seeds. ``--weights`` defaults to the shipped teacher (``carracing-ppo``); a ``train-teacher``
output's ``teacher.pt`` evaluates a run in progress. Writes OUT/teacher.json with the training
progress read from ``--checkpoint`` (agent steps, game frames, wall time).
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import torch

from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.evaluation import run_episodes
from torchrl_protopool.teachers import load_named_teacher


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default="carracing-ppo", help="'carracing-ppo' or a teacher.pt")
    parser.add_argument("--checkpoint", default="benchmarks/results/carracing-ppo/teacher/checkpoint.pt")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--num-envs", type=int, default=2, help="envs stepping together (one batched forward)")
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--out", default="benchmarks/results/carracing-ppo")
    args = parser.parse_args()
    torch.set_num_threads(1)
    teacher, env_factory = load_named_teacher(args.weights)
    results: dict = {"weights": args.weights, "episodes": args.episodes, "seed": args.seed}
    ckpt_path = Path(args.checkpoint)
    if ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, "ppo_trainer", required=("batch", "frames"))
        results["training"] = {
            "agent_steps": ckpt.state["frames"],
            "game_frames": ckpt.state["frames"] * ckpt.config["frame_skip"],
            "wall_s": ckpt.state.get("wall_s"),
            "train_protocol": ckpt.config.get("train_protocol"),
        }
    for protocol in ("standard", "paper"):
        t0 = time.perf_counter()
        res = run_episodes(
            functools.partial(env_factory, protocol=protocol),
            teacher.actor,
            args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
            progress=True,
            desc=protocol,
        )
        results[protocol] = {k: res[k] for k in ("returns", "return_mean", "return_se", "steps")}
        results[protocol]["wall_s"] = time.perf_counter() - t0
        print(
            f"{protocol}: {res['return_mean']:.2f} ± {res['return_se']:.2f} over {args.episodes} episodes", flush=True
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "teacher.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
