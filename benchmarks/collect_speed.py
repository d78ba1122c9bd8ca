"""Speed of ``collect_teacher_dataset`` with ``num_envs`` envs stepping together, as ratios
to bare gymnasium loops running the same teacher network, measured in one process.

1. No pixels: kept states per second of ``collect_teacher_dataset`` (teacher acting,
   labelling, memory-mapped buffer) on LunarLander-v3 for each ``--num-envs``, over the steps
   per second of two bare loops: one env, obs → the teacher's network → argmax → ``env.step``
   (``ratio``); and gymnasium's ``SyncVectorEnv`` of as many envs, the network run on all
   their observations at once (``ratio_vector``: the floor the batched collection is held to).
2. With ``--frames``: the same with ``from_pixels=True`` and ``--frame-size``, over bare loops
   that also render each step (``render_mode="rgb_array"``) and shrink the frames with the
   library's own shrink, and over a single-env one that shrinks it with
   ``F.interpolate(mode="area")``, as a plain loop would (``ratio_interpolate``; the same
   bytes, slower).

Each ratio divides a collection by the bare loops run right after it for as many steps, so a
busy machine slows both alike; the whole sweep is repeated ``--repeats`` times (mean ± SE, and
the ratio of the best repeats: the fastest collection over the fastest bare loop).

    python benchmarks/collect_speed.py --out benchmarks/results/core

Writes ``OUT/collect_speed.json`` and ``OUT/collect_speed.png``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import matplotlib
import numpy as np
import torch

from torchrl_protopool import Teacher, collect_teacher_dataset, make_env, wrap_teacher
from torchrl_protopool.data.frames import area_interpolate, shrink_frame
from torchrl_protopool.evaluation import mean_se
from torchrl_protopool.teachers import load_demo_teacher

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ENV = "LunarLander-v3"
#: a ratio's floor: the bare loop it divides by (its steps/s field in each run's row)
FLOORS = {"ratio": "plain_fps", "ratio_vector": "vector_fps", "ratio_interpolate": "plain_interpolate_fps"}

Shrink = Callable[[torch.Tensor, tuple[int, int]], torch.Tensor]


def plain_gym_fps(
    net: torch.nn.Module, steps: int, seed: int, frame_size: tuple[int, int] | None, shrink: Shrink = shrink_frame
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


def vector_gym_fps(net: torch.nn.Module, envs: int, steps: int, seed: int, frame_size: tuple[int, int] | None) -> float:
    """Env steps/s of a bare ``SyncVectorEnv`` loop of ``envs`` envs (each ended one reset
    within its step): all observations → teacher logits → argmax → step, ``steps`` env steps
    in all; with ``frame_size``, every env's frame rendered and all shrunk together."""
    makers = [functools.partial(gym.make, ENV, render_mode="rgb_array" if frame_size else None)] * envs
    vector = gym.vector.SyncVectorEnv(makers, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = vector.reset(seed=seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(math.ceil(steps / envs)):
            if frame_size is not None:
                shrink_frame(torch.from_numpy(np.stack(vector.render())), frame_size)
            actions = net(torch.as_tensor(obs)).argmax(-1).numpy()
            obs, *_ = vector.step(actions)
    seconds = time.perf_counter() - t0
    vector.close()
    return math.ceil(steps / envs) * envs / seconds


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


def floors(net: torch.nn.Module, envs: int, states: int, seed: int, frame_size: tuple[int, int] | None) -> dict:
    """The bare loops' steps/s over ``states`` steps: one env's, ``envs`` envs' vector loop,
    and with ``frame_size`` one env's shrinking with ``F.interpolate(mode="area")``."""
    rates = {"plain_fps": plain_gym_fps(net, states, seed, frame_size)}
    rates["vector_fps"] = vector_gym_fps(net, envs, states, seed, frame_size)
    if frame_size is not None:  # shrinking as a plain loop would write it
        rates["plain_interpolate_fps"] = plain_gym_fps(net, states, seed, frame_size, area_interpolate)
    return rates


def ratios(rate: float, row: dict) -> dict:
    """``rate`` over each bare loop's steps/s that ``row`` holds, by ratio name."""
    return {ratio: rate / row[floor] for ratio, floor in FLOORS.items() if floor in row}


def measure(
    teacher: Teacher, episodes: int, n: int, seed: int, repeat: int, frame_size: tuple[int, int] | None
) -> dict:
    """One collection (seeded ``seed``) and the bare loops right after it for as many steps
    (seeded ``seed + repeat``): their rates and ratios."""
    net = teacher.actor.module[0].module  # the logits network the bare loops run
    fps, states = collect_fps(teacher, episodes, n, seed, frame_size)
    envs = min(n, episodes)  # the library makes no more envs than episodes
    row = {"envs": envs, "collect_fps": fps, "states": states, **floors(net, envs, states, seed + repeat, frame_size)}
    return row | ratios(fps, row)


def summarise(rows: list[dict], rate: str) -> dict:
    """Mean ± SE over repeats of every ratio in ``rows`` and of their ``rate`` field, and each
    ratio of the best repeats (``<ratio>_best``: the fastest run over the fastest floor, as
    ``timeit`` takes the best of its repeats; a machine whose speed drifts from one run to the
    next slows a repeat, never speeds it up)."""
    mean, se = mean_se([r[rate] for r in rows])
    summary = {"envs": rows[0]["envs"], rate: mean, f"{rate}_se": se}
    for ratio in (r for r in FLOORS if r in rows[0]):
        mean, se = mean_se([r[ratio] for r in rows])
        best = max(r[rate] for r in rows) / max(r[FLOORS[ratio]] for r in rows)
        summary.update({ratio: mean, f"{ratio}_se": se, f"{ratio}_best": best})
    return summary


def sweep(args: argparse.Namespace, teacher: Teacher) -> dict:
    """Every (kind, num_envs) row, ``args.repeats`` times, and their mean ± SE."""
    kinds = {"no_pixels": (args.episodes, None)}
    if args.frames:
        kinds["frames"] = (args.frame_episodes, args.frame_size)
    runs: dict[str, dict[int, list[dict]]] = {kind: {n: [] for n in args.num_envs} for kind in kinds}
    for repeat in range(args.repeats):
        for kind, (episodes, frame_size) in kinds.items():
            for n in args.num_envs:
                # at least one episode per env: fewer would step fewer envs than the row says
                row = measure(teacher, max(episodes, n), n, args.seed, repeat, frame_size)
                runs[kind][n].append(row)
                print(
                    f"repeat {repeat} {kind} num_envs={n}: {row['collect_fps']:.0f} states/s = "
                    f"{row['ratio']:.3f} of one env's loop, {row['ratio_vector']:.3f} of the vector loop"
                )
    return {
        "env": ENV,
        "episodes": args.episodes,
        "frame_episodes": args.frame_episodes if args.frames else None,
        "frame_size": list(args.frame_size) if args.frames else None,
        "num_envs": args.num_envs,
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "summary": {
            kind: {str(n): summarise(rows, "collect_fps") for n, rows in ns.items()} for kind, ns in runs.items()
        },
        "runs": {kind: {str(n): rows for n, rows in ns.items()} for kind, ns in runs.items()},
    }


def plot_ratios(results: dict, path: Path, title: str, groups: dict[str, str]) -> None:
    """Ratio bars (mean ± SE) per ``num_envs`` for each ``(kind, ratio)`` group (label →
    ``"kind/ratio"``), against 1 (the bare loop)."""
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(groups), 3.4))
    ns, width = results["num_envs"], 0.8 / len(results["num_envs"])
    for k, n in enumerate(ns):
        rows = [(results["summary"][g.split("/")[0]][str(n)], g.split("/")[1]) for g in groups.values()]
        x = [i + (k - (len(ns) - 1) / 2) * width for i in range(len(rows))]
        values, errors = [r[ratio] for r, ratio in rows], [r[f"{ratio}_se"] or 0.0 for r, ratio in rows]
        ax.bar(x, values, width, yerr=errors, capsize=3, label=f"num_envs={n}")
        for xi, v in zip(x, values, strict=True):
            ax.text(xi, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xticks(range(len(groups)), list(groups), fontsize=8)
    ax.set_ylabel("library / bare gym loop\n(states/s, same process)")
    ax.set_title(f"{title}, {results['repeats']} repeats", fontsize=9)
    ax.legend(fontsize=7, ncols=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot(results: dict, path: Path) -> None:
    """The collection's ratios: no pixels (and frames) over the single-env and the vector loop."""
    groups = {"no pixels\nvs one env": "no_pixels/ratio", "no pixels\nvs vector env": "no_pixels/ratio_vector"}
    if "frames" in results["summary"]:
        size = "×".join(map(str, results["frame_size"]))
        groups |= {f"frames {size}\nvs one env": "frames/ratio", f"frames {size}\nvs vector env": "frames/ratio_vector"}
    plot_ratios(results, path, f"collect_teacher_dataset on {results['env']}", groups)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results/core")
    parser.add_argument("--episodes", type=int, default=256, help="episodes per collection without pixels")
    parser.add_argument("--frames", action="store_true", help="also collect with frames (from_pixels=True)")
    parser.add_argument(
        "--frame-episodes", type=int, default=5, help="episodes per collection with frames (at least one per env)"
    )
    parser.add_argument("--frame-size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(80, 120))
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    return run_sweep(parser.parse_args(argv), "collect_speed", sweep, plot)


def run_sweep(args: argparse.Namespace, stem: str, sweep: Callable, plot: Callable) -> dict:
    """``sweep(args, teacher)`` with the demo teacher on one thread, written to
    ``OUT/STEM.json`` and plotted to ``OUT/STEM.png``; its summary printed."""
    torch.set_num_threads(1)  # the nets are tiny: one thread, as the library's CLI runs them
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(ENV)
    results = sweep(args, wrap_teacher(load_demo_teacher(env), env=env))
    (out / f"{stem}.json").write_text(json.dumps(results, indent=2))
    plot(results, out / f"{stem}.png")
    print(json.dumps(results["summary"], indent=2))
    return results


if __name__ == "__main__":
    main()
