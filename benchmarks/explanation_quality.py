"""Whether the explanations hold: every explanation test for Shared-PW-Net and the PW-Nets.

For each teacher, its Table 1 models (Shared-PW-Net at the protocol's size, PW-Net, PW-Net*,
PW-Net**; the paper's protocol, ``harness.py``) and a Shared-PW-Net of the same size whose
prototypes a person chose (pinned on states evenly spaced through the dataset: the choice of
someone with no model at hand; only φ, the assignment and W train), each trained per seed on
the Table 1 dataset, then measured with :mod:`torchrl_protopool.explain`'s tests:

- faithfulness by deletion (:func:`~torchrl_protopool.explain.deletion_curve`) on held-out
  teacher states (``--heldout-episodes`` episodes collected apart from the training ones):
  the named prototypes' curve against random ones, and the area ratio;
- the return lost without each prototype in the env (:func:`~torchrl_protopool.explain.ablation_returns`,
  ``--ablation-episodes`` per prototype);
- stability under observation noise and along episodes (:func:`~torchrl_protopool.explain.explanation_stability`);
- compactness (:func:`~torchrl_protopool.explain.compactness`);
- across seeds, prototype consistency (:func:`~torchrl_protopool.explain.prototype_consistency`)
  of seed s with seed s + 1;
- an edit case study (:func:`~torchrl_protopool.training.edit_student`): the most-used
  prototype dropped, the return without it, then with W refitted (``"weights"``) and with W and
  the slot assignment refitted (``"weights+assignment"``, where the assignment is learned), each
  against the unedited student on the same ``--ablation-episodes`` episodes, and each refit's seconds.

    python benchmarks/explanation_quality.py --teachers lunarlander-ac lunarlander-td3 --seeds 5

Each (teacher, model, seed) is written to ``OUT/runs/<teacher>/<model>/seed<s>.json`` with the
student beside it (``student.pt``, in ``--work-dir``), so a sweep resumes;
``OUT/explanation_quality.json`` / ``.md`` / ``.png`` (the deletion curves, mean over seeds) are
rewritten from every row present.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from harness import PROTOCOLS, ModelSpec, Protocol, collect_exploration, ensure_dataset, paper_models
from ratios import pm

from torchrl_protopool import TeacherDataset, collect_teacher_dataset
from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.explain import (
    ablation_returns,
    compactness,
    deletion_curve,
    explanation_stability,
    prototype_consistency,
)
from torchrl_protopool.modules import StudentPolicy
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import Distiller, edit_student

#: the models measured: Table 1's, without the BC-MLP (it has no prototypes), then the chosen prototypes
MODELS = 5


def datasets(name: str, args: argparse.Namespace) -> tuple[TeacherDataset, TeacherDataset]:
    """The Table 1 training dataset and the held-out episodes (seeded apart), collected once."""
    protocol = PROTOCOLS.get(name, Protocol())
    exploration = collect_exploration(protocol.collect)
    train = Path(args.data_dir) / name / "data"
    ensure_dataset(name, None, train, args.train_episodes, protocol, exploration["exploration_type"])
    held = Path(args.data_dir) / name / "heldout"
    if not (held / "meta.json").exists():
        teacher, env_factory = load_named_teacher(name)
        collect_teacher_dataset(env_factory(), teacher, args.heldout_episodes, held, seed=90_000, progress=False)
    return TeacherDataset.load(train), TeacherDataset.load(held)


def trained(
    name: str, model: int, seed: int, args: argparse.Namespace, dataset: TeacherDataset
) -> tuple[str, StudentPolicy]:
    """The model's name and its student of ``seed`` (trained now, or loaded from ``--work-dir``)."""
    teacher, _ = load_named_teacher(name)
    protocol = PROTOCOLS.get(name, Protocol())
    size = protocol.shared or (2 * dataset.meta["num_actions"], 2)
    table1 = paper_models(*size, teacher.discrete)[:-1]  # the BC-MLP has no prototypes to explain
    spec = [*table1, ModelSpec(f"Shared-PW-Net P{size[0]}-S{size[1]} chosen prototypes", "chosen", *size)][model]
    path = Path(args.work_dir) / name / spec.name.replace("*", "star").replace(" ", "_") / f"seed{seed}.pt"
    if path.exists():
        return spec.name, StudentPolicy.load(path, teacher)
    template, cfg = spec.build(teacher, dataset)
    if args.epochs is not None:  # a short check of the script; the results use the protocol's
        cfg = replace(cfg, epochs=args.epochs, freeze_last=min(cfg.freeze_last, args.epochs - 1))
    distiller = Distiller(template, dataset, cfg, seeds=[seed], logger=None, progress=False)
    distiller.fit(resume=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    distiller.student.save(path)
    return spec.name, distiller.student


def measure(name: str, model: int, seed: int, args: argparse.Namespace) -> dict:
    """Every explanation test of one (model, seed)."""
    dataset, heldout = datasets(name, args)
    teacher, env_factory = load_named_teacher(name)
    t0 = time.perf_counter()
    model_name, student = trained(name, model, seed, args, dataset)
    row = {"teacher": name, "model": model, "model_name": model_name, "seed": seed, "train_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    m = student.head.num_prototypes
    ks = sorted({0, 1, 2, 4, m // 2, m} - {k for k in (m // 2, m) if k > m})
    row["deletion"] = deletion_curve(student, heldout, ks=ks, seed=seed)
    row["ablation"] = ablation_returns(student, env_factory, episodes=args.ablation_episodes, seed=20_000 + seed)
    row["stability"] = explanation_stability(student, heldout, seed=seed)
    row["compactness"] = compactness(student, dataset, teacher=teacher)
    row["metrics_s"] = time.perf_counter() - t0
    row["edit"] = edit_case_study(student, dataset, env_factory, seed, args.ablation_episodes)
    if seed > 0:  # the previous seed's prototypes against these
        _, previous = trained(name, model, seed - 1, args, dataset)
        row["consistency_with_previous_seed"] = prototype_consistency(previous, student, dataset)
    return row


def edit_case_study(student: StudentPolicy, dataset: TeacherDataset, env_factory, seed: int, episodes: int) -> dict:
    """The most-used prototype dropped: returns of the unedited student, the dropped one and the
    refitted one on the same episodes (each ratio and paired difference to the unedited), the
    refit's seconds and held-out fidelities."""
    usage = compactness(student, dataset)["usage"]
    top = max(range(len(usage)), key=usage.__getitem__)
    edits = {"dropped": edit_student(student, dataset, drop=[top], refit="none", seed=seed)}
    if isinstance(student.head.weight, torch.nn.Parameter):  # PW-Net's W' is fixed: nothing to refit
        edits["refitted"] = edit_student(student, dataset, drop=[top], seed=seed)
    if student.head.assignment_logits is not None:  # the slots may also move to other prototypes
        edits["reassigned"] = edit_student(student, dataset, drop=[top], refit="weights+assignment", seed=seed)
    if _movable(student):
        edits["moved"] = edit_student(student, dataset, drop=[top], refit="weights+prototypes", seed=seed)
    policies = {"original": student} | {name: edit.student for name, edit in edits.items()}
    res = evaluate(env_factory, policies, episodes, seed=30_000 + seed, progress=False)
    base = res["original"]["returns"]
    out = {"prototype": top, "usage": usage[top], "original": res["original"]["return_mean"]}
    out |= {"refitted": None, "reassigned": None, "moved": None}
    for name in ("refitted", "reassigned", "moved"):
        if name in edits:
            out |= {f"{name}_s": edits[name].seconds, f"{name}_held_out": edits[name].held_out}
    scale = max(abs(out["original"]), 1e-8)
    for name in edits:
        paired = [e - o for o, e in zip(base, res[name]["returns"], strict=True)]
        mean = res[name]["return_mean"]
        out[name] = {"return_mean": mean, "difference": mean_se(paired), "ratio": 1 + (mean - out["original"]) / scale}
    return out


def _movable(student: StudentPolicy) -> bool:
    """Whether a refit can move W and some prototypes (not PW-Net's fixed W', not all pinned)."""
    return isinstance(student.head.weight, torch.nn.Parameter) and not bool(student.head.pinned.all())


def edit_again(out: Path, args: argparse.Namespace) -> None:
    """The edit case study of every row present of ``--teachers`` measured again (its student
    from ``--work-dir``) where a refit can move prototypes: the rest of each row is kept."""
    for path in sorted(p for name in args.teachers for p in (out / "runs" / name).glob("model*/seed*.json")):
        row = json.loads(path.read_text())
        dataset, _ = datasets(row["teacher"], args)
        _, student = trained(row["teacher"], row["model"], row["seed"], args, dataset)
        if not _movable(student) or row["edit"].get("moved") is not None:
            continue
        _, env_factory = load_named_teacher(row["teacher"])
        row["edit"] = edit_case_study(student, dataset, env_factory, row["seed"], args.ablation_episodes)
        path.write_text(json.dumps(row, indent=2))
        print(f"{path}: edit measured again", flush=True)


def summarise(rows: list[dict]) -> list[dict]:
    """Per (teacher, model): each test's headline number, mean ± SE over seeds."""
    table = []
    for key in dict.fromkeys((r["teacher"], r["model_name"]) for r in rows):
        mine = [r for r in rows if (r["teacher"], r["model_name"]) == key]
        consistent = [r["consistency_with_previous_seed"]["consistency"] for r in mine if r["seed"] > 0]
        table.append({
            "teacher": key[0], "model": key[1], "seeds": len(mine),
            "deletion_ratio": mean_se([r["deletion"]["ratio"]["student"] for r in mine]),
            "largest_drop": mean_se([max(a["drop_mean"] for a in r["ablation"]["ablations"]) for r in mine]),
            "top1_unchanged_1pct": mean_se([r["stability"]["top_unchanged"][0] for r in mine]),
            "needed_90": mean_se([r["compactness"]["prototypes_needed"]["0.9"] for r in mine]),
            "consistency": mean_se(consistent) if consistent else None,
            "dropped_ratio": mean_se([r["edit"]["dropped"]["ratio"] for r in mine]),
            "refitted_ratio": _edit_mean(mine, "refitted", "ratio"),
            "refit_s": _edit_mean(mine, "refitted_s"),
            "reassigned_ratio": _edit_mean(mine, "reassigned", "ratio"),
            "reassigned_s": _edit_mean(mine, "reassigned_s"),
            "moved_ratio": _edit_mean(mine, "moved", "ratio"),
            "moved_s": _edit_mean(mine, "moved_s"),
        })  # fmt: skip
    return table


def _edit_mean(rows: list[dict], *path: str) -> tuple[float, float | None] | None:
    """Mean ± SE of an edit figure over the rows that have it (``None``: a model with nothing to refit)."""
    values = []
    for r in rows:
        value = r["edit"]
        for key in path:
            value = value.get(key) if isinstance(value, dict) else None
        if value is not None:
            values.append(value)
    return mean_se(values) if values else None


def markdown(table: list[dict]) -> str:
    lines = [
        "| teacher | model | seeds | deletion area ratio (named / random) | largest return drop without one prototype "
        "| top prototype unchanged at 1% noise | prototypes for 90% of decisions | prototypes matched across seeds "
        "| most-used prototype dropped: return / unedited | after refitting W (s) | after refitting W and the "
        "assignment (s) | after refitting W and the other prototypes (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in table:
        lines.append(
            f"| {e['teacher']} | {e['model']} | {e['seeds']} | {pm(e['deletion_ratio'], 2)} "
            f"| {pm(e['largest_drop'], 1)} | {pm(e['top1_unchanged_1pct'], 3)} | {pm(e['needed_90'], 1)} "
            f"| {pm(e['consistency'], 2)} | {pm(e['dropped_ratio'])} "
            f"| {pm(e['refitted_ratio'])} ({pm(e['refit_s'], 1)}) "
            f"| {pm(e['reassigned_ratio'])} ({pm(e['reassigned_s'], 1)}) "
            f"| {pm(e['moved_ratio'])} ({pm(e['moved_s'], 1)}) |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    """Per teacher, each model's deletion curve (the student's agreement, or MSE, to its
    unablated self as k prototypes are removed), the named ones solid and random ones dashed,
    mean over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    teachers = list(dict.fromkeys(r["teacher"] for r in rows))
    fig, axes = plt.subplots(1, len(teachers), figsize=(6 * len(teachers), 4), squeeze=False)
    for ax, name in zip(axes[0], teachers, strict=True):
        mine = [r for r in rows if r["teacher"] == name]
        for i, model in enumerate(dict.fromkeys(r["model_name"] for r in mine)):
            runs = [r["deletion"] for r in mine if r["model_name"] == model]
            for kind, style in (("explanation", "-"), ("random", "--")):
                curve = torch.tensor([d[kind]["student"] for d in runs]).mean(0)
                label = model if kind == "explanation" else None
                ax.plot(runs[0]["ks"], curve, style, color=f"C{i}", marker="o", markersize=3, label=label)
        ax.set(title=f"{name}: named (solid) vs random (dashed)", xlabel="prototypes removed (k)")
        ax.set_ylabel("agreement with the student" if runs[0]["metric"] == "accuracy" else "MSE to the student")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", default=["lunarlander-ac", "lunarlander-td3"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--ablation-episodes", type=int, default=10)
    parser.add_argument("--heldout-episodes", type=int, default=5)
    parser.add_argument("--train-episodes", type=int, default=30, help="the training dataset's (Table 1's: 30)")
    parser.add_argument("--epochs", type=int, default=None, help="override the protocol's (for a quick check)")
    parser.add_argument("--out", default="benchmarks/results/explanation_quality")
    parser.add_argument("--data-dir", default="/tmp/protopool-explanations/data", help="datasets (not committed)")
    parser.add_argument("--work-dir", default="/tmp/protopool-explanations/students", help="students (not committed)")
    parser.add_argument(
        "--edit-only", action="store_true", help="measure only the edit case study again, of the rows present"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    if args.edit_only:
        edit_again(out, args)
    for seed in range(args.seeds):
        for name in args.teachers:
            for model in range(MODELS):
                path = out / "runs" / name / f"model{model}" / f"seed{seed}.json"
                if not path.exists():
                    row = measure(name, model, seed, args)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text(json.dumps(row, indent=2))
                    print(f"{name} model {model} seed {seed}: deletion ratio {row['deletion']['ratio']}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/model*/seed*.json"))]
    table = summarise(rows)
    (out / "explanation_quality.json").write_text(json.dumps({"table": table, "rows": rows}, indent=2))
    (out / "explanation_quality.md").write_text(markdown(table))
    plot(rows, out / "explanation_quality.png")
    print(markdown(table))


if __name__ == "__main__":
    main()
