"""The time of one (model, seed) of the Pong protocol: the paper's teacher dataset collected
once, then one Shared-PW-Net P8-S2 k-means student distilled on it (Table 1's settings: 100
epochs, batch 64, no held-out episodes), eagerly and with ``Distiller(compile=True)``, and
the eager student evaluated over ``--episodes`` episodes beside the teacher (greedy, 2.5%
random actions, as the tables).

    PROTOPOOL_TEACHERS_DIR=... python benchmarks/pong_time.py --data benchmarks/results/pong-dqn/data

Writes ``OUT/time.json`` (default ``benchmarks/results/pong-dqn``): each stage's seconds, the
two students' final losses and the evaluation. One thread; run it with the other core quiet.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from harness import PROTOCOLS, ensure_dataset, paper_models
from torchrl.envs import ExplorationType

from torchrl_protopool import Distiller, TeacherDataset
from torchrl_protopool.evaluation import evaluate
from torchrl_protopool.teachers import load_named_teacher

TEACHER = "pong-dqn"


def distil(dataset: TeacherDataset, teacher, compile: bool) -> tuple[float, object, dict]:
    """Seconds, the student and its last epoch's history row, for Table 1's Shared-PW-Net."""
    spec = paper_models(8, 2, discrete=True)[0]
    student, cfg = spec.build(teacher, dataset)
    cfg.batch_size = PROTOCOLS[TEACHER].batch_size
    t0 = time.perf_counter()
    history = Distiller(student, dataset, cfg, logger=None, progress=False, compile=compile).fit(resume=False)
    return time.perf_counter() - t0, student, history[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="benchmarks/results/pong-dqn/data", help="collected here if missing")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--out", default="benchmarks/results/pong-dqn")
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = Path(args.data)
    result: dict = {"teacher": TEACHER, "torch_threads": 1}
    t0 = time.perf_counter()
    if not (data / "meta.json").exists():
        ensure_dataset(TEACHER, None, data, 30, PROTOCOLS[TEACHER], ExplorationType.DETERMINISTIC)
        result["collect_s"] = time.perf_counter() - t0
    teacher, env_factory = load_named_teacher(TEACHER)
    dataset = TeacherDataset.load(data)
    result["states"] = len(dataset)
    for mode, compiled in (("eager", False), ("compiled", True)):
        seconds, student, last = distil(dataset, teacher, compiled)
        result[f"distill_{mode}_s"] = seconds
        result[f"loss_{mode}"] = last["loss"]
        result[f"epoch_{mode}_s"] = last["train_s"]
        print(f"distill ({mode}): {seconds:.0f} s, last loss {last['loss']:.4f}", flush=True)
        if not compiled:
            eager = student
    t0 = time.perf_counter()
    res = evaluate(
        env_factory,
        {"teacher": teacher.actor, "Shared-PW-Net P8-S2 kmeans": eager},
        args.episodes,
        seed=10_000,
        teacher=teacher,
        dataset=dataset,
        epsilon=PROTOCOLS[TEACHER].eval_epsilon,
        progress=False,
    )
    result["evaluate_s"] = time.perf_counter() - t0
    result["episodes"] = args.episodes
    result["evaluation"] = {name: {k: v for k, v in r.items() if k != "returns"} for name, r in res.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "time.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
