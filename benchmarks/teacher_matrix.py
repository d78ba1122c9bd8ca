"""The teacher matrix: the README recipe and ``--size auto`` on every teacher we can build.

For each teacher (the project's six, and the Stable-Baselines3 agents of
``matrix_teachers.py``: a discrete PPO, a DQN, an unbounded-Gaussian PPO, SAC, TD3, and a 17-d TD3 humanoid
that saturates): one dataset of 30 deterministic teacher episodes (seed 0; 10 for HalfCheetah's
1,000-step episodes); for each seed two students, each judged as the library judges it and then
measured on episodes of their own:

- ``recipe``: the README's "use it on your own actor" recipe (``SharedPWNet(teacher)``, its
  default size, 40 epochs with the last 10 frozen);
- ``auto``: ``protopool distill --size auto`` (the size search, the library's 100-epoch schedule);
- ``online``: only where ``auto`` raised a ``LowFidelityWarning``, what the warning says to try:
  the size ``auto`` chose followed by online (DAgger) rounds (``--online``, its defaults).

Both run through :func:`~torchrl_protopool.workflows.distill_run` with ``--gate-episodes``
closed-loop episodes, which give both verdicts: the offline gate's (held-out error against an
MLP head's) and the closed-loop gate's (the student's return short of the teacher's beyond
the noise). The verdicts are then checked against ``--eval-episodes`` fresh episodes (seeded
apart from the gate's): how often does each criterion pass a student below 0.9 of its teacher,
or flag one above 0.95? And is each teacher's target met: the recipe at 0.9 of the teacher or
warned, ``auto`` at 0.95 with no seed below 0.8, or warned and brought to 0.95 online?

    python benchmarks/matrix_teachers.py                       # the SB3 agents, once (minutes)
    python benchmarks/teacher_matrix.py --seeds 5              # every teacher, seed by seed
    python benchmarks/teacher_matrix.py --teachers sb3-td3-humanoid --seeds 5

Each (teacher, seed) row is written to ``OUT/runs/<teacher>/seed<s>.json`` when done, so an
interrupted sweep resumes; ``OUT/teacher_matrix.json`` / ``.md`` / ``.png`` are rewritten from
every row present. Third-party teachers need ``PROTOPOOL_TEACHERS_DIR``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from matrix_teachers import SB3_TEACHERS, train
from ratios import pm, ratio_bars

from torchrl_protopool import Teacher, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import DistillConfig, OnlineConfig, SizeSearchConfig
from torchrl_protopool.workflows import distill_run

#: the order of a sweep; Pong and CarRacing (pixels) last
TEACHERS = [
    "demo", "sb3-ppo-cartpole", "sb3-dqn-acrobot", "sb3-td3-humanoid", "sb3-ppo-hopper", "lunarlander-td3",
    "lunarlander-ac", "sb3-sac-walker2d", "sb3-td3-bipedal", "halfcheetah-ppo", "carracing-ppo", "pong-dqn",
]  # fmt: skip
#: teacher episodes per dataset: 30, or 10 for the 1,000-step MuJoCo episodes
EPISODES = {"halfcheetah-ppo": 10}
#: the README recipe's schedule
RECIPE = {"epochs": 40, "freeze_last": 10}
#: what counts as a student that falls short, and one that does not
SHORT, FINE = 0.9, 0.95
#: the students of a row (``online`` only where ``auto`` was warned)
KINDS = ("recipe", "auto", "online")


def load(name: str) -> tuple[Teacher, object]:
    """The wrapped teacher and its env factory (an SB3 agent is trained first if missing)."""
    if name in SB3_TEACHERS:
        train(name)
        return load_named_teacher(SB3_TEACHERS[name].spec(name))
    return load_named_teacher(name)


def dataset_for(name: str, data_dir: Path) -> TeacherDataset:
    """The teacher's dataset (collected once, seed 0, deterministic)."""
    path = data_dir / name
    if (path / "meta.json").exists():
        return TeacherDataset.load(path)
    teacher, env_factory = load(name)
    return collect_teacher_dataset(env_factory(), teacher, EPISODES.get(name, 30), path, seed=0, progress=False)


def teacher_facts(dataset: TeacherDataset, env_factory) -> dict:
    """The teacher's shape: observation and action sizes; continuous: how often it sits at a
    bound (within 1% of the box) and how often its labels were clipped into the box."""
    env = env_factory()
    facts = {"states": len(dataset), "discrete": dataset.discrete, "actions": dataset.meta["num_actions"]}
    facts["observation_shape"] = list(env.observation_spec["observation"].shape)
    if not dataset.discrete:
        space = env.action_spec.space
        labels = dataset.labels()
        width = (space.high - space.low).clamp_min(1e-8)
        at_bound = ((labels - space.low) < 0.01 * width) | ((space.high - labels) < 0.01 * width)
        facts["at_bound"] = float(at_bound.float().mean())
        facts["clipped_labels"] = dataset.meta.get("clipped_labels", 0.0)
    return facts


def distilled(
    kind: str, teacher: Teacher, dataset: TeacherDataset, env_factory, seed: int, out: Path, gate: int,
    size: tuple[int, int] | None = None,
) -> dict:  # fmt: skip
    """One student (``recipe``, ``auto``, or ``online`` at ``size``) trained in ``out``, judged by both gates."""
    t0 = time.perf_counter()
    settings = {
        "recipe": (DistillConfig(seed=seed, **RECIPE), None, None),
        "auto": (DistillConfig(seed=seed), SizeSearchConfig(), None),
        "online": (DistillConfig(seed=seed), size, OnlineConfig()),
    }
    cfg, size, online = settings[kind]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = distill_run(
            out, teacher, dataset, cfg, size=size, online=online, env_factory=env_factory, eval_episodes=gate,
            logger=None, progress=False, device="cpu",
        )  # fmt: skip
    offline, closed = run.metrics["fidelity_gate"], run.metrics["closed_loop_gate"]
    head = run.student.head
    facts = {"prototypes": head.num_prototypes, "slots": head.num_slots, "seconds": time.perf_counter() - t0}
    facts["offline_gate"] = offline
    kept = ("passed", "verdict", "shortfall", "shortfall_se", "episodes", "drift", "on_policy_error", "offline_error")
    facts["closed_loop_gate"] = {k: closed[k] for k in kept if k in closed}
    # the teacher's labels on the student's own states of the gate's episodes (what DAgger bounds)
    facts["closed_loop_fidelity"] = run.metrics["student"]["fidelity"]
    facts["warnings"] = sorted({type(w.message).__name__ + ": " + str(w.message)[:300] for w in caught})
    return {"student": run.student, "facts": facts}


def run_seed(name: str, seed: int, args: argparse.Namespace) -> dict:
    """Both students of one seed, then the teacher and both on ``--eval-episodes`` fresh episodes."""
    dataset = dataset_for(name, Path(args.data_dir))
    teacher, env_factory = load(name)
    work = Path(args.work_dir) / name / f"seed{seed}"
    students = {
        kind: distilled(kind, teacher, dataset, env_factory, seed, work / kind, args.gate_episodes)
        for kind in ("recipe", "auto")
    }
    auto = students["auto"]["facts"]
    if not _passed(auto, "warned"):  # what the warning says to try
        size = (auto["prototypes"], auto["slots"])
        students["online"] = distilled("online", teacher, dataset, env_factory, seed, work / "online",
                                       args.gate_episodes, size)  # fmt: skip
    policies = {"teacher": teacher.actor} | {kind: s["student"] for kind, s in students.items()}
    # apart from the gate's episodes (seeded from the run's seed + 10,000)
    res = evaluate(
        env_factory, policies, args.eval_episodes, seed=50_000 + 1_000 * seed, teacher=teacher, progress=False
    )
    row = {"teacher": name, "seed": seed, "episodes": args.eval_episodes, "facts": teacher_facts(dataset, env_factory)}
    row["cpu"] = {"capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads()}
    row["teacher_return"] = t = res["teacher"]["return_mean"]
    for kind, s in students.items():
        row[kind] = s["facts"] | {k: res[kind][k] for k in ("return_mean", "return_se", "fidelity")}
        # s / t for a positive teacher return; for any sign, 1 ± the gap in units of |t|
        row[kind]["ratio"] = 1 + (res[kind]["return_mean"] - t) / abs(t)
    return row


def misjudged(rows: list[dict], only: Callable[[dict], bool] = lambda student: True) -> dict:
    """Per criterion (``offline``, ``closed_loop``, ``warned``), over every student of ``rows`` (that
    ``only`` keeps): how many fell short (ratio < SHORT) and were passed, and how many were fine
    (ratio > FINE) and flagged."""
    out = {}
    students = [r[k] for r in rows for k in KINDS if k in r and only(r[k])]
    for criterion in ("offline", "closed_loop", "warned"):
        verdicts = [(s["ratio"], _passed(s, criterion)) for s in students]
        short = [p for ratio, p in verdicts if ratio < SHORT]
        fine = [p for ratio, p in verdicts if ratio > FINE]
        out[criterion] = {"students": len(verdicts), "short": len(short), "short_passed": sum(short),
                          "fine": len(fine), "fine_flagged": len(fine) - sum(fine)}  # fmt: skip
    return out


def sequential(student: dict) -> bool:
    """Whether the student was judged by the closed-loop gate that plays more episodes while it
    cannot tell (its report has a ``verdict``; the first gate passed what it could not tell)."""
    return "verdict" in student["closed_loop_gate"]


def _passed(student: dict, criterion: str) -> bool:
    """A criterion's verdict on a student: a gate's, or (``warned``) whether the run raised no
    ``LowFidelityWarning`` at all (the size search warns on its own, offline)."""
    if criterion == "warned":
        return not any(w.startswith("LowFidelityWarning") for w in student["warnings"])
    return student[f"{criterion}_gate"]["passed"]


def summarise(rows: list[dict]) -> list[dict]:
    """Per teacher: return ratios (mean ± SE over seeds, the smallest), sizes, seconds, verdicts."""
    table = []
    for name in dict.fromkeys(r["teacher"] for r in rows):
        mine = [r for r in rows if r["teacher"] == name]
        entry = {"teacher": name, "seeds": len(mine), "facts": mine[0]["facts"]}
        entry["teacher_return"] = mean_se([r["teacher_return"] for r in mine])
        for kind in KINDS:
            students = [r[kind] for r in mine if kind in r]
            if students:
                entry[kind] = _students_summary(students)
        entry["misjudged"] = misjudged(mine)
        entry["targets"] = targets(mine)
        table.append(entry)
    return table


def _students_summary(students: list[dict]) -> dict:
    """One kind's students over seeds: ratio (mean ± SE, smallest), sizes, seconds, flags."""
    ratios = [s["ratio"] for s in students]
    return {
        "seeds": len(students),
        "ratio": mean_se(ratios),
        "min_ratio": min(ratios),
        "sizes": sorted({f"P{s['prototypes']}-S{s['slots']}" for s in students}),
        "seconds": mean_se([s["seconds"] for s in students]),
        "offline_flagged": sum(not s["offline_gate"]["passed"] for s in students),
        "closed_loop_flagged": sum(not s["closed_loop_gate"]["passed"] for s in students),
        "error_over_head": mean_se([_over_head(s["offline_gate"]) for s in students]),
    }


def targets(rows: list[dict]) -> dict:
    """One teacher's targets: the recipe at SHORT of the teacher or warned on every seed; ``auto``
    at FINE on average with no seed below 0.8 (``"met"``), or warned and brought to FINE online
    (``"met online"``), else ``"missed"``."""
    recipe = all(r["recipe"]["ratio"] >= SHORT or not _passed(r["recipe"], "warned") for r in rows)
    ratios = [r["auto"]["ratio"] for r in rows]
    online = [r["online"]["ratio"] for r in rows if "online" in r]
    if mean_se(ratios)[0] >= FINE and min(ratios) >= 0.8:
        auto = "met"
    else:
        auto = "met online" if online and mean_se(online)[0] >= FINE else "missed"
    return {"recipe": "met" if recipe else "missed", "auto": auto}


def _over_head(gate: dict) -> float:
    """The student's held-out error over the MLP head's (1 − accuracy, or MSE)."""
    if gate["metric"] == "accuracy":
        return (1 - gate["student"]) / max(1 - gate["reference"], 1e-12)
    return gate["student"] / max(gate["reference"], 1e-12)


def _shape(facts: dict) -> str:
    obs = "×".join(map(str, facts["observation_shape"]))
    if facts["discrete"]:
        return f"{obs} → {facts['actions']} actions"
    return f"{obs} → {facts['actions']}-d ({facts['at_bound']:.0%} at a bound, {facts['clipped_labels']:.0%} clipped)"


def markdown(table: list[dict], rows: list[dict]) -> str:
    """The matrix's table and the criteria's misjudgements, as Markdown."""
    lines = [
        "| teacher | shape | seeds | teacher return | recipe size | recipe / teacher (min) | recipe flagged "
        "offline / closed loop | auto sizes | auto / teacher (min) | auto flagged offline / closed loop | auto s "
        "| warned auto + online / teacher (seeds) | targets recipe / auto |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in table:
        r, a, o = e["recipe"], e["auto"], e.get("online")
        online = f"{pm(o['ratio'])} ({o['seeds']})" if o else "—"
        lines.append(
            f"| {e['teacher']} | {_shape(e['facts'])} | {e['seeds']} | {pm(e['teacher_return'], 1)} "
            f"| {', '.join(r['sizes'])} | {pm(r['ratio'])} ({r['min_ratio']:.3f}) "
            f"| {r['offline_flagged']} / {r['closed_loop_flagged']} | {', '.join(a['sizes'])} "
            f"| {pm(a['ratio'])} ({a['min_ratio']:.3f}) | {a['offline_flagged']} / {a['closed_loop_flagged']} "
            f"| {pm(a['seconds'], 0)} | {online} | {e['targets']['recipe']} / {e['targets']['auto']} |"
        )
    lines += ["", f"| criterion | students | below {SHORT} | of them passed | above {FINE} | of them flagged |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    judged = [("", misjudged(rows))]
    if any(sequential(r[k]) for r in rows for k in KINDS if k in r):
        judged.append((", sequential gate", misjudged(rows, sequential)))
    for label, counts in judged:
        for criterion, m in counts.items():
            lines.append(f"| {criterion.replace('_', ' ')}{label} | {misjudged_cells(m)} |")
    return "\n".join(lines) + "\n"


def misjudged_cells(m: dict) -> str:
    """One criterion's :func:`misjudged` counts as table cells: students, short, short passed,
    fine, fine flagged."""
    return f"{m['students']} | {m['short']} | {m['short_passed']} | {m['fine']} | {m['fine_flagged']}"


def write_outputs(table: list[dict], rows: list[dict], out: Path) -> None:
    """``teacher_matrix.json`` (table and rows), ``.md`` (the tables) and ``.png``."""
    (out / "teacher_matrix.json").write_text(json.dumps({"table": table, "rows": rows}, indent=2))
    (out / "teacher_matrix.md").write_text(markdown(table, rows))
    series = {kind: [e[kind]["ratio"] for e in table] for kind in ("recipe", "auto")}
    ratio_bars([e["teacher"] for e in table], series, out / "teacher_matrix.png", FINE, figsize=(8.0, 3.6),
               fontsize=7, rotation=30)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", default=TEACHERS, choices=TEACHERS)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--eval-episodes", type=int, default=10, help="fresh episodes that measure each student")
    parser.add_argument("--gate-episodes", type=int, default=10, help="the closed-loop gate's episodes")
    parser.add_argument("--out", default="benchmarks/results/teacher_matrix")
    parser.add_argument("--data-dir", default="/tmp/protopool-matrix/data", help="teacher datasets (not committed)")
    parser.add_argument("--work-dir", default="/tmp/protopool-matrix/runs", help="student runs (not committed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    for seed in range(args.seeds):  # seed by seed: an interrupted sweep has covered every teacher evenly
        for name in args.teachers:
            path = out / "runs" / name / f"seed{seed}.json"
            if path.exists():
                continue
            row = run_seed(name, seed, args)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(row, indent=2))
            ratios = ", ".join(f"{k} {row[k]['ratio']:.3f}" for k in KINDS if k in row)
            print(f"{name} seed {seed}: {ratios}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/seed*.json"))]
    rows.sort(key=lambda r: (TEACHERS.index(r["teacher"]), r["seed"]))
    write_outputs(summarise(rows), rows, out)
    print((out / "teacher_matrix.md").read_text())


if __name__ == "__main__":
    main()
