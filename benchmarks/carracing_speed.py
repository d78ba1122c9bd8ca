"""Where a CarRacing PPO batch spends its time, measured in one process:

    python benchmarks/carracing_speed.py --out benchmarks/results/carracing-ppo

1. env: agent steps per second of one ``make_carracing`` env (random actions) at action
   repeat 4 and 8, which draws only the last frame of each repeat
   (:class:`~torchrl_protopool.envs.carracing.RenderLastFrameRepeat`), against
   ``GymEnv(frame_skip=8)``, which draws all 8;
2. PPO update: samples per second of ``ClipPPOLoss`` forward + backward + Adam step on
   minibatches of 128 states, with the critic recomputing the conv trunk (a full critic) and
   with the critic's head reading the features the actor wrote
   (:func:`~torchrl_protopool.teachers.carracing.carracing_loss_networks`, what
   ``train-teacher`` uses).

Writes OUT/speed.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.objectives import ClipPPOLoss

from torchrl_protopool.envs.carracing import CarRacingGray, make_carracing
from torchrl_protopool.teachers.carracing import build_carracing_actor_critic, carracing_loss_networks


def env_steps_per_s(frame_skip: int, steps: int, every_frame_drawn: bool = False) -> float:
    if every_frame_drawn:  # torchrl's own action repeat: gymnasium draws each of the frames
        env = TransformedEnv(GymEnv("CarRacing-v3", continuous=True, frame_skip=frame_skip), CarRacingGray())
    else:
        env = make_carracing(frame_skip=frame_skip)
    env.set_seed(0)
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        td = env.step(td.set("action", env.action_spec.rand()))["next"]
        if td["done"].item():
            td = env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def update_samples_per_s(shared_trunk: bool, minibatches: int, size: int = 128) -> float:
    env = make_carracing()
    actor, critic = build_carracing_actor_critic(env)
    networks = carracing_loss_networks(actor, critic) if shared_trunk else (actor.module[0], critic)
    loss_module = ClipPPOLoss(*networks, entropy_coeff=0.0)
    loss_module.set_keys(action="beta_action", sample_log_prob="beta_action_log_prob")
    optim = torch.optim.Adam(loss_module.parameters(), lr=1e-4)
    batch = env.fake_tensordict().expand(size).clone()
    batch["observation"] = torch.rand(size, 4, 96, 96)
    with torch.no_grad():
        actor(batch)
    batch["advantage"], batch["value_target"] = torch.randn(size, 1), torch.randn(size, 1)
    env.close()
    seconds = 0.0
    for i in range(minibatches + 1):
        t0 = time.perf_counter()
        losses = loss_module(batch)
        (losses["loss_objective"] + losses["loss_critic"]).backward()
        optim.step()
        optim.zero_grad()
        seconds += (time.perf_counter() - t0) if i else 0.0  # the first one warms up
    return minibatches * size / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-steps", type=int, default=300)
    parser.add_argument("--minibatches", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the PPO update")
    parser.add_argument("--out", default="benchmarks/results/carracing-ppo")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results: dict = {"env_agent_steps_per_s": {}, "update_samples_per_s": {}, "threads": args.threads}
    for name, repeat, every in (
        ("repeat_8_every_frame_drawn", 8, True),
        ("repeat_8", 8, False),
        ("repeat_4", 4, False),
    ):
        rate = env_steps_per_s(repeat, args.env_steps, every)
        results["env_agent_steps_per_s"][name] = rate
        print(f"env, {name}: {rate:.1f} agent steps/s ({rate * repeat:.0f} frames/s)", flush=True)
    env = results["env_agent_steps_per_s"]
    results["last_drawn_over_every_drawn"] = env["repeat_8"] / env["repeat_8_every_frame_drawn"]
    torch.set_num_threads(args.threads)
    for name, shared in (("critic_recomputes_trunk", False), ("shared_trunk", True)):
        rate = update_samples_per_s(shared, args.minibatches)
        results["update_samples_per_s"][name] = rate
        print(f"PPO update, {name}: {rate:.0f} samples/s", flush=True)
    ups = results["update_samples_per_s"]
    results["shared_over_recomputed"] = ups["shared_trunk"] / ups["critic_recomputes_trunk"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
