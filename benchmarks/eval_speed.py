"""Speed of ``run_episodes`` (the evaluation, the closed-loop gate and the online rounds play
their episodes with it) on ``num_envs`` envs, as ratios to bare gymnasium loops running the
same teacher network, measured in one process.

Kept states per second of ``run_episodes`` with the bundled LunarLander-v3 teacher acting
(deterministic) for each ``--num-envs``: the policy alone (``plain``), and with the teacher
labelling every state it visits (``labelled``, as a student's evaluation measures fidelity),
over the steps per second of the bare loops of ``collect_speed.py`` run right after it for as
many steps: one env (``ratio``), and gymnasium's ``SyncVectorEnv`` of as many envs
(``ratio_vector``). The whole sweep is repeated ``--repeats`` times (mean ± SE).

    python benchmarks/eval_speed.py --out benchmarks/results/core

Writes ``OUT/eval_speed.json`` and ``OUT/eval_speed.png``.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import torch
from collect_speed import ENV, floors, plot_ratios, ratios, run_sweep, summarise

from torchrl_protopool import Teacher, make_env
from torchrl_protopool.evaluation import run_episodes

#: what the episodes are played with: the policy alone, or labelled by the teacher too
KINDS = ("plain", "labelled")


def eval_fps(teacher: Teacher, episodes: int, num_envs: int, seed: int, labelled: bool) -> tuple[float, int]:
    """Kept states per second of one ``run_episodes`` call of the teacher's actor, and the states."""
    factory = functools.partial(make_env, ENV)
    t0 = time.perf_counter()
    result = run_episodes(
        factory, teacher.actor, episodes, seed, teacher=teacher if labelled else None, num_envs=num_envs
    )
    return result["steps"] / (time.perf_counter() - t0), result["steps"]


def measure(teacher: Teacher, episodes: int, n: int, seed: int, repeat: int, labelled: bool) -> dict:
    """One evaluation (seeded ``seed``) and the bare loops right after it for as many steps
    (seeded ``seed + repeat``): their rates and ratios."""
    net = teacher.actor.module[0].module  # the logits network the bare loops run
    fps, states = eval_fps(teacher, episodes, n, seed, labelled)
    envs = min(n, episodes)  # run_episodes makes no more envs than episodes
    row = {"envs": envs, "eval_fps": fps, "states": states, **floors(net, envs, states, seed + repeat, None)}
    return row | ratios(fps, row)


def sweep(args: argparse.Namespace, teacher: Teacher) -> dict:
    """Every (kind, num_envs) row, ``args.repeats`` times, and their mean ± SE."""
    runs: dict[str, dict[int, list[dict]]] = {kind: {n: [] for n in args.num_envs} for kind in KINDS}
    for repeat in range(args.repeats):
        for kind in KINDS:
            for n in args.num_envs:
                row = measure(teacher, args.episodes, n, args.seed, repeat, kind == "labelled")
                runs[kind][n].append(row)
                print(
                    f"repeat {repeat} {kind} num_envs={n}: {row['eval_fps']:.0f} states/s = "
                    f"{row['ratio']:.3f} of one env's loop, {row['ratio_vector']:.3f} of the vector loop"
                )
    return {
        "env": ENV,
        "episodes": args.episodes,
        "num_envs": args.num_envs,
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "summary": {kind: {str(n): summarise(rows, "eval_fps") for n, rows in ns.items()} for kind, ns in runs.items()},
        "runs": {kind: {str(n): rows for n, rows in ns.items()} for kind, ns in runs.items()},
    }


def plot(results: dict, path: Path) -> None:
    """The evaluation's ratios, with and without labels, over the single-env and the vector loop."""
    groups = {
        "policy\nvs one env": "plain/ratio",
        "policy\nvs vector env": "plain/ratio_vector",
        "+ teacher labels\nvs one env": "labelled/ratio",
        "+ teacher labels\nvs vector env": "labelled/ratio_vector",
    }
    plot_ratios(results, path, f"run_episodes on {results['env']}", groups)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results/core")
    parser.add_argument("--episodes", type=int, default=256, help="episodes per evaluation")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=10_000)
    return run_sweep(parser.parse_args(argv), "eval_speed", sweep, plot)


if __name__ == "__main__":
    main()
