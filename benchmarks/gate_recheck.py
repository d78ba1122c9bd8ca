"""The teacher matrix's verdicts checked on many more fresh episodes.

``teacher_matrix.py`` measures each student on 10 fresh episodes, too few to see a failure that
comes once in ten or twenty episodes (a lander that crashes now and then): its count of the
students each criterion misjudged is itself noisy. This plays the matrix's students again, with
their teacher, on ``--episodes`` fresh episodes (seeded apart from the gate's and the matrix's:
``90,000 + 1,000·seed``) and counts the misjudgements against that longer measure. It reads the
matrix's rows (``--results``) and the students its runs left (``--work-dir``); a (teacher, seed)
whose students are gone is skipped, and said so.

    PROTOPOOL_TEACHERS_DIR=... MUJOCO_GL=egl python benchmarks/gate_recheck.py --episodes 100

Each (teacher, seed) goes to ``OUT/runs/<teacher>/seed<s>.json`` when done (a rerun resumes);
``OUT/gate_recheck.json`` and ``.md`` are rewritten from every row present.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from ratios import pm
from teacher_matrix import FINE, KINDS, SHORT, TEACHERS, load, misjudged, misjudged_cells, sequential

from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.modules.policy import StudentPolicy


def recheck(row: dict, work_dir: Path, episodes: int) -> dict | None:
    """The matrix row's students and teacher on ``episodes`` fresh episodes: each student's
    return ratio, and the episodes it ended below the teacher's worst of the same episodes;
    ``None`` where a student's run is gone."""
    name, seed = row["teacher"], row["seed"]
    kinds = [k for k in KINDS if k in row]
    paths = {k: work_dir / name / f"seed{seed}" / k / "student.pt" for k in kinds}
    if not all(p.exists() for p in paths.values()):
        return None
    teacher, env_factory = load(name)
    policies = {"teacher": teacher.actor} | {k: StudentPolicy.load(p, teacher) for k, p in paths.items()}
    res = evaluate(env_factory, policies, episodes, seed=90_000 + 1_000 * seed, progress=False)
    t = res["teacher"]["return_mean"]
    worst = min(res["teacher"]["returns"])
    out = {"teacher": name, "seed": seed, "episodes": episodes, "teacher_return": t}
    for kind in kinds:
        returns = res[kind]["returns"]
        out[kind] = {
            "ratio": 1 + (res[kind]["return_mean"] - t) / abs(t),  # as the matrix's, for any sign
            "return_mean": res[kind]["return_mean"],
            "return_se": res[kind]["return_se"],
            "below_teacher_worst": sum(r < worst for r in returns),
            "matrix_ratio": row[kind]["ratio"],
            "closed_loop_gate": row[kind]["closed_loop_gate"],
            "offline_gate": row[kind]["offline_gate"],
            "warnings": row[kind]["warnings"],
        }
    return out


def markdown(rows: list[dict]) -> str:
    """Per teacher the ratios on the long measure beside the matrix's, then the misjudgement counts."""
    episodes = sorted({r["episodes"] for r in rows})
    lines = [
        f"| teacher | seeds | student | ratio on {'/'.join(map(str, episodes))} episodes (min) "
        "| ratio on the matrix's 10 | episodes below the teacher's worst | closed-loop gate passed |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r["teacher"] for r in rows):
        mine = [r for r in rows if r["teacher"] == name]
        for kind in KINDS:
            students = [r[kind] for r in mine if kind in r]
            if not students:
                continue
            long = [s["ratio"] for s in students]
            lines.append(
                f"| {name} | {len(students)} | {kind} | {pm(mean_se(long))} ({min(long):.3f}) "
                f"| {pm(mean_se([s['matrix_ratio'] for s in students]))} "
                f"| {', '.join(str(s['below_teacher_worst']) for s in students)} "
                f"| {sum(s['closed_loop_gate']['passed'] for s in students)} of {len(students)} |"
            )
    lines += ["", f"| criterion | judged against | students | below {SHORT} | of them passed | above {FINE} "
              "| of them flagged |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    matrix = [r | {k: r[k] | {"ratio": r[k]["matrix_ratio"]} for k in KINDS if k in r} for r in rows]
    for label, judged in (("the matrix's 10 episodes", matrix), (f"{'/'.join(map(str, episodes))} episodes", rows)):
        for criterion, m in misjudged(judged, sequential).items():
            lines.append(f"| {criterion.replace('_', ' ')} | {label} | {misjudged_cells(m)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", default=TEACHERS, choices=TEACHERS)
    parser.add_argument("--episodes", type=int, default=100, help="fresh episodes per student")
    parser.add_argument("--results", default="benchmarks/results/teacher_matrix", help="the matrix's results")
    parser.add_argument("--work-dir", default="/tmp/protopool-matrix/runs", help="the matrix's student runs")
    parser.add_argument("--out", default="benchmarks/results/teacher_matrix/recheck")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    for name in args.teachers:
        for path in sorted((Path(args.results) / "runs" / name).glob("seed*.json")):
            target = out / "runs" / name / path.name
            if target.exists():
                continue
            row = recheck(json.loads(path.read_text()), Path(args.work_dir), args.episodes)
            if row is None:
                print(f"{name} {path.stem}: its students are not in {args.work_dir}, skipped", flush=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(row, indent=2))
            print(f"{name} {path.stem}: " + ", ".join(f"{k} {row[k]['ratio']:.3f}" for k in KINDS if k in row))
    rows = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/seed*.json"))]
    rows.sort(key=lambda r: (TEACHERS.index(r["teacher"]), r["seed"]))
    out.mkdir(parents=True, exist_ok=True)
    (out / "gate_recheck.json").write_text(json.dumps(rows, indent=2))
    (out / "gate_recheck.md").write_text(markdown(rows))
    print((out / "gate_recheck.md").read_text())


if __name__ == "__main__":
    main()
