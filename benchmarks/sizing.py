"""Automatic pool sizing against the default size, on every teacher the project has.

For each teacher: one dataset of its deterministic episodes (seed 0); for each seed, a
Shared-PW-Net of the default size (``--default-size``, the CLI's P8-S2) and one sized by
:class:`~torchrl_protopool.training.PoolSizeSearch`, both distilled with the library's
defaults (held-out episodes, kept epoch by held-out fidelity), each evaluated with the teacher
on the same ``--eval-episodes`` episodes of the seed. A seed's ratio is the student's mean
return over the teacher's on those episodes; the table gives mean ± standard error over
seeds, the smallest seed's ratio, and the auto sizes chosen.

    python benchmarks/sizing.py --teachers demo lunarlander-ac lunarlander-td3 halfcheetah-ppo --seeds 5

Each (teacher, seed) row is written to ``OUT/runs/<teacher>/seed<s>.json`` as soon as it is
done, so an interrupted sweep resumes where it stopped; ``OUT/sizing.json``, ``OUT/sizing.md``
and ``OUT/sizing.png`` are rewritten from every row present at the end. Third-party teachers
need ``PROTOPOOL_TEACHERS_DIR``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from ratios import pm, ratio_bars

from torchrl_protopool import Teacher, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import DistillConfig, SizeSearchConfig
from torchrl_protopool.workflows import distill_run

#: teacher episodes per dataset: 30 as the paper's, 10 for the 1,000-step MuJoCo episodes
EPISODES = {"halfcheetah-ppo": 10}


def dataset_for(name: str, data_dir: Path) -> TeacherDataset:
    """The teacher's dataset (collected once, seed 0, deterministic)."""
    path = data_dir / name
    if (path / "meta.json").exists():
        return TeacherDataset.load(path)
    teacher, env_factory = load_named_teacher(name)
    return collect_teacher_dataset(env_factory(), teacher, EPISODES.get(name, 30), path, seed=0)


def _distilled(
    teacher: Teacher,
    dataset: TeacherDataset,
    seed: int,
    size: tuple[int, int] | None,
    out: Path,
    sizing: SizeSearchConfig | None = None,
) -> dict:
    """One student (``size`` None: auto-sized with ``sizing``) trained in ``out``: the student and its facts."""
    cfg = DistillConfig(seed=seed)
    t0 = time.perf_counter()
    run = distill_run(
        out, teacher, dataset, cfg, size=sizing or SizeSearchConfig() if size is None else size, logger=None,
        progress=False, device="cpu",
    )  # fmt: skip
    distiller, search = run.distiller, run.search
    size = search.chosen if search is not None else size
    curve, kept = (search.candidates, search.kept) if search is not None else (None, None)
    gate = distiller.fidelity[0] if distiller.fidelity else None
    facts = {"prototypes": size[0], "slots": size[1], "seconds": time.perf_counter() - t0, "gate": gate}
    facts["coeffs"] = {k: distiller.loss_module.coeffs[k] for k in ("cluster", "separation")}
    if kept is not None:  # the chosen candidate's head, or its full run's
        facts["kept"] = kept
    return {"student": distiller.student, "facts": facts, "curve": curve}


def run_seed(name: str, seed: int, args: argparse.Namespace) -> dict:
    """Both students of one seed, evaluated with the teacher on the seed's episodes."""
    dataset = dataset_for(name, Path(args.data_dir))
    teacher, env_factory = load_named_teacher(name)
    work = Path(args.work_dir) / name / f"seed{seed}"
    default = _distilled(teacher, dataset, seed, tuple(args.default_size), work / "default")
    sizing = search_config(args)
    auto = _distilled(teacher, dataset, seed, None, work / "auto", sizing)
    policies = {"teacher": teacher.actor, "default": default["student"], "auto": auto["student"]}
    res = evaluate(
        env_factory, policies, args.eval_episodes, seed=10_000 + 1_000 * seed, teacher=teacher, progress=False
    )
    row = {"teacher": name, "seed": seed, "episodes": args.eval_episodes, "states": len(dataset)}
    # the float kernels this machine ran: another CPU can give other episodes and students for a seed
    row["cpu"] = {"capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads()}
    row["teacher_return"] = res["teacher"]["return_mean"]
    for kind, trained in (("default", default), ("auto", auto)):
        row[kind] = {**trained["facts"], "return_mean": res[kind]["return_mean"], "return_se": res[kind]["return_se"]}
        row[kind]["ratio"] = res[kind]["return_mean"] / row["teacher_return"]
    row["auto"]["curve"] = auto["curve"]
    row["auto"]["tolerance"] = asdict(sizing.tolerance)
    row["auto"]["search_epochs"] = sizing.epochs
    return row


def search_config(args: argparse.Namespace) -> SizeSearchConfig:
    """The library's search, with ``--mse-gap`` / ``--accuracy-gap`` / ``--ratio`` /
    ``--search-epochs`` where given."""
    tolerance = SizeSearchConfig().tolerance
    given = {"ratio": args.ratio, "accuracy_gap": args.accuracy_gap, "mse_gap": args.mse_gap}
    tolerance = replace(tolerance, **{k: v for k, v in given.items() if v is not None})
    epochs = {"epochs": args.search_epochs} if args.search_epochs is not None else {}
    return SizeSearchConfig(tolerance=tolerance, **epochs)


def summarise(rows: list[dict]) -> list[dict]:
    """Per teacher: return ratios to the teacher (mean ± SE over seeds, the smallest) and sizes."""
    table = []
    for name in dict.fromkeys(r["teacher"] for r in rows):
        mine = [r for r in rows if r["teacher"] == name]
        entry = {"teacher": name, "seeds": len(mine), "teacher_return": mean_se([r["teacher_return"] for r in mine])}
        for kind in ("default", "auto"):
            ratios = [r[kind]["ratio"] for r in mine]
            entry[kind] = {
                "ratio": mean_se(ratios),
                "min_ratio": min(ratios),
                "sizes": sorted({f"P{r[kind]['prototypes']}-S{r[kind]['slots']}" for r in mine}),
                "seconds": mean_se([r[kind]["seconds"] for r in mine]),
            }
        table.append(entry)
    return table


def write_outputs(table: list[dict], rows: list[dict], out: Path) -> None:
    """``sizing.json`` (table and rows), ``sizing.md`` (the table) and ``sizing.png``."""
    (out / "sizing.json").write_text(json.dumps({"table": table, "rows": rows}, indent=2))
    lines = [
        "| teacher | seeds | teacher return | default size | default / teacher (min) | auto sizes "
        "| auto / teacher (min) | auto s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in table:
        d, a = e["default"], e["auto"]
        lines.append(
            f"| {e['teacher']} | {e['seeds']} | {pm(e['teacher_return'], 1)} | {', '.join(d['sizes'])} "
            f"| {pm(d['ratio'])} ({d['min_ratio']:.3f}) | {', '.join(a['sizes'])} "
            f"| {pm(a['ratio'])} ({a['min_ratio']:.3f}) | {pm(a['seconds'], 0)} |"
        )
    (out / "sizing.md").write_text("\n".join(lines) + "\n")
    series = {kind: [e[kind]["ratio"] for e in table] for kind in ("default", "auto")}
    ratio_bars([e["teacher"] for e in table], series, out / "sizing.png", 0.97)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", default=["demo", "lunarlander-ac", "lunarlander-td3"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--default-size", type=int, nargs=2, default=[8, 2], metavar=("P", "S"))
    parser.add_argument("--ratio", type=float, default=None, help="search tolerance: × the reference's error")
    parser.add_argument(
        "--accuracy-gap", type=float, default=None, help="search tolerance: accuracy below the reference"
    )
    parser.add_argument("--mse-gap", type=float, default=None, help="search tolerance: MSE above the reference")
    parser.add_argument("--search-epochs", type=int, default=None, help="the candidates' compressed schedule")
    parser.add_argument("--out", default="benchmarks/results/sizing")
    parser.add_argument("--data-dir", default="/tmp/protopool-sizing/data", help="teacher datasets (not committed)")
    parser.add_argument("--work-dir", default="/tmp/protopool-sizing/runs", help="student runs (not committed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    for name in args.teachers:
        for seed in range(args.seeds):
            path = out / "runs" / name / f"seed{seed}.json"
            if path.exists():
                continue
            row = run_seed(name, seed, args)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(row, indent=2))
            print(f"{name} seed {seed}: default {row['default']['ratio']:.3f}, auto {row['auto']['ratio']:.3f}")
    rows = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/seed*.json"))]
    table = summarise(rows)
    write_outputs(table, rows, out)
    print((out / "sizing.md").read_text())


if __name__ == "__main__":
    main()
