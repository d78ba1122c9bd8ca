"""Speed of ``collect_teacher_dataset`` with ``num_envs`` envs stepping together, as ratios
to a plain single-env gymnasium loop running the same teacher network, measured in one process.

1. No pixels: kept states per second of ``collect_teacher_dataset`` (TorchRL collector,
   teacher labelling, memory-mapped buffer) on LunarLander-v3 for each ``--num-envs``, over
   the steps per second of a bare loop: obs → the teacher's network → argmax → ``env.step``.
2. With frames: the same with ``from_pixels=True`` and ``--frame-size``, over a bare loop
   that also renders each step (``render_mode="rgb_array"``) and shrinks the frame with the
   library's own shrink (``ratio``), and over one that shrinks it with
   ``F.interpolate(mode="area")``, as a plain loop would (``ratio_interpolate``; the same
   bytes, about 1 ms a frame slower here).

Each ratio divides a collection by the bare loop run right after it for as many steps, so a
busy machine slows both alike; the whole sweep is repeated ``--repeats`` times (mean ± SE).

    python benchmarks/collect_speed.py --out benchmarks/results/core

Writes ``OUT/collect_speed.json`` and ``OUT/collect_speed.png``.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import matplotlib
import torch

from torchrl_protopool import Teacher, collect_teacher_dataset, make_env, wrap_teacher
from torchrl_protopool.data.frames import area_interpolate, shrink_frame
from torchrl_protopool.evaluation import mean_se
from torchrl_protopool.teachers import load_demo_teacher

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ENV = "LunarLander-v3"


def plain_gym_fps(
    net: torch.nn.Module,
    steps: int,
    seed: int,
    frame_size: tuple[int, int] | None,
    shrink: Callable[[torch.Tensor, tuple[int, int]], torch.Tensor] = shrink_frame,
) -> float:
    """Steps/s of a bare gymnasium loop: obs → teacher logits → argmax → step; with
    ``frame_size``, each step's frame rendered and shrunk by ``shrink``."""
    env = gym.make(ENV, render_mode="rgb_array" if frame_size else None)
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            if frame_size is not None:
                shrink(torch.from_numpy(env.render())[None], frame_size)
            action = int(net(torch.as_tensor(obs)).argmax())
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
    seconds = time.perf_counter() - t0
    env.close()
    return steps / seconds


def collect_fps(
    teacher: Teacher, episodes: int, num_envs: int, seed: int, frame_size: tuple[int, int] | None
) -> tuple[float, int]:
    """Kept states per second of one ``collect_teacher_dataset`` call (in RAM), and the states."""
    factory = functools.partial(make_env, ENV, **({"from_pixels": True} if frame_size else {}))
    env = factory if num_envs > 1 else factory()  # one env: as callers pass it today
    t0 = time.perf_counter()
    data = collect_teacher_dataset(
        env, teacher, episodes, frame_size=frame_size, seed=seed, num_envs=num_envs, progress=False
    )
    return len(data) / (time.perf_counter() - t0), len(data)


def sweep(args: argparse.Namespace, teacher: Teacher) -> dict:
    """Every (kind, num_envs) ratio, ``args.repeats`` times, and their mean ± SE."""
    net = teacher.actor.module[0].module  # the logits network the bare loop runs
    kinds = {"no_pixels": (args.episodes, None), "frames": (args.frame_episodes, args.frame_size)}
    runs: dict[str, dict[int, list[dict]]] = {kind: {n: [] for n in args.num_envs} for kind in kinds}
    for repeat in range(args.repeats):
        for kind, (episodes, frame_size) in kinds.items():
            for n in args.num_envs:
                fps, states = collect_fps(teacher, episodes, n, args.seed, frame_size)
                plain = plain_gym_fps(net, states, args.seed + repeat, frame_size)
                envs = min(n, episodes)  # the library makes no more envs than episodes
                row = {"envs": envs, "collect_fps": fps, "plain_fps": plain, "ratio": fps / plain, "states": states}
                if frame_size is not None:
                    # shrinking as a plain loop would write it: F.interpolate(mode="area")
                    slower = plain_gym_fps(net, states, args.seed + repeat, frame_size, area_interpolate)
                    row.update(plain_interpolate_fps=slower, ratio_interpolate=fps / slower)
                runs[kind][n].append(row)
                print(f"repeat {repeat} {kind} num_envs={n}: {fps:.0f} vs {plain:.0f} states/s = {fps / plain:.3f}")
    summary = {}
    for kind, per_n in runs.items():
        summary[kind] = {}
        for n, rows in per_n.items():
            mean, se = mean_se([r["ratio"] for r in rows])
            fps_mean, fps_se = mean_se([r["collect_fps"] for r in rows])
            summary[kind][str(n)] = {
                "envs": rows[0]["envs"],
                "ratio": mean,
                "ratio_se": se,
                "collect_fps": fps_mean,
                "collect_fps_se": fps_se,
            }
            if "ratio_interpolate" in rows[0]:
                mean, se = mean_se([r["ratio_interpolate"] for r in rows])
                summary[kind][str(n)].update(ratio_interpolate=mean, ratio_interpolate_se=se)
    return {
        "env": ENV,
        "episodes": args.episodes,
        "frame_episodes": args.frame_episodes,
        "frame_size": list(args.frame_size),
        "num_envs": args.num_envs,
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "summary": summary,
        "runs": {kind: {str(n): rows for n, rows in per_n.items()} for kind, per_n in runs.items()},
    }


def plot(results: dict, path: Path) -> None:
    """Ratio bars (mean ± SE) per ``num_envs``, one group per kind, against 1 (the bare loop)."""
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    ns, width = results["num_envs"], 0.8 / len(results["num_envs"])
    for k, n in enumerate(ns):
        rows = [results["summary"][kind][str(n)] for kind in ("no_pixels", "frames")]
        x = [i + (k - (len(ns) - 1) / 2) * width for i in range(2)]
        values, errors = [r["ratio"] for r in rows], [r["ratio_se"] or 0.0 for r in rows]
        ax.bar(x, values, width, yerr=errors, capsize=3, label=f"num_envs={n}")
        for xi, v in zip(x, values, strict=True):
            ax.text(xi, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xticks([0, 1], ["no pixels", f"frames {results['frame_size'][0]}×{results['frame_size'][1]}"])
    ax.set_ylabel("collect / plain gym loop\n(states/s, same process)")
    ax.set_title(f"collect_teacher_dataset on {results['env']}, {results['repeats']} repeats")
    ax.legend(fontsize=7, ncols=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results/core")
    parser.add_argument("--episodes", type=int, default=32, help="episodes per collection without pixels")
    parser.add_argument("--frame-episodes", type=int, default=5, help="episodes per collection with frames")
    parser.add_argument("--frame-size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(80, 120))
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 4, 8, 16])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # the nets are tiny: one thread, as the library's CLI runs them
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(ENV)
    teacher = wrap_teacher(load_demo_teacher(env), env=env)
    results = sweep(args, teacher)
    (out / "collect_speed.json").write_text(json.dumps(results, indent=2))
    plot(results, out / "collect_speed.png")
    print(json.dumps(results["summary"], indent=2))


if __name__ == "__main__":
    main()
