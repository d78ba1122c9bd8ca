"""The paper's evaluation protocol, shared by ``table1.py``, ``table2.py`` and ``online.py``.

One teacher dataset; for each model and seed an independently trained student, evaluated
over its own episodes (the teacher on the same episodes); per-seed results written to disk
as they finish, so an interrupted sweep resumes; mean ± standard error over seeds.

It lives beside the scripts, not in the package: run them as ``python benchmarks/table1.py``
(their folder is then on ``sys.path``, so they ``import harness``).
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing as mp
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torchrl.envs import ExplorationType
from tqdm.auto import tqdm

from torchrl_protopool.data import TeacherDataset, collect_teacher_dataset, select_pwnet_prototypes
from torchrl_protopool.evaluation import evaluate, mean_se
from torchrl_protopool.modules import BCMLP, PWNet, PWNetStar, SharedPWNet, StudentPolicy, Teacher
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import DistillConfig, Distiller, from_states

__all__ = [
    "ACTING",
    "PAPER_COEFFS",
    "PROTOCOLS",
    "Job",
    "ModelSpec",
    "Protocol",
    "add_protocol_arguments",
    "aggregate",
    "collect_exploration",
    "ensure_dataset",
    "paper_models",
    "parse_key_value",
    "plan_jobs",
    "run_job",
    "run_jobs",
    "run_protocol",
    "run_table",
    "seed_file",
    "write_table",
]


#: the cluster / separation coefficients of the paper's Pong run, which every committed table
#: here was trained with (the library's defaults are a tenth: see DEFAULT_CLUSTER_COEFFS)
PAPER_COEFFS = {"cluster_coeff": 0.008, "separation_coeff": 0.0008}


@dataclass
class ModelSpec:
    """A student family and its training settings.

    ``kind``: ``shared`` (Shared-PW-Net, ``prototypes`` × ``slots``, ``init``), ``pwnet``,
    ``pwnet_star`` (``slots`` per action; ``final_push``: PW-Net*, its prototypes pushed onto
    real states once, at the end; otherwise PW-Net**, pushed on the distiller's schedule), ``bc_mlp``,
    ``chosen`` (a Shared-PW-Net whose ``prototypes`` are states a person chose and pinned,
    :func:`~torchrl_protopool.training.from_states`: here, as a person with no model at hand
    would, states evenly spaced through the dataset).
    """

    name: str
    kind: str
    prototypes: int = 8
    slots: int = 2
    init: str = "kmeans"
    final_push: bool = False
    config: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict) -> ModelSpec:
        """A spec from its fields (``final_projection``, the older name of ``final_push``, is read too)."""
        d = dict(d)
        if "final_projection" in d:
            d.setdefault("final_push", d.pop("final_projection"))
        return cls(**d)

    def build(self, teacher: Teacher, dataset: TeacherDataset) -> tuple[StudentPolicy, DistillConfig]:
        cfg = dict(self.config)
        if self.kind == "shared":
            student: StudentPolicy = SharedPWNet(teacher, self.prototypes, self.slots)
        elif self.kind == "pwnet":
            indices, w_prime = select_pwnet_prototypes(dataset)
            student = PWNet(teacher, indices, w_prime, prototype_latents=dataset.latents(indices))
        elif self.kind == "pwnet_star":
            build = PWNetStar.pwnet_star if self.final_push else PWNetStar.pwnet_star_star
            student = build(teacher, self.slots)
        elif self.kind == "bc_mlp":
            student = BCMLP(teacher)
        elif self.kind == "chosen":
            rows = torch.linspace(0, len(dataset) - 1, self.prototypes).round().long().tolist()
            student = from_states(teacher, dataset, rows, self.slots)
        else:
            raise ValueError(f"unknown model kind {self.kind!r}.")
        # the paper's protocol (and the committed tables): no held-out episodes, the kept epoch by train loss
        paper = {"val_fraction": 0.0, **PAPER_COEFFS}
        return student, DistillConfig(init=self.init, **{**paper, **cfg})


def paper_models(prototypes: int, slots: int, discrete: bool) -> list[ModelSpec]:
    """Table 1's rows: Shared-PW-Net, PW-Net (10 epochs, as Kenny et al.), PW-Net*, PW-Net**, BC-MLP.

    PW-Net* / PW-Net** get as many prototypes as PW-Net: one per discrete action, two per
    continuous dimension (its two signs, e.g. left / right), since one non-negative
    similarity per dimension cannot drive a tanh output both ways.
    """
    pw_config = {"epochs": 10, "freeze_last": 0}
    star_slots = 1 if discrete else 2
    return [
        ModelSpec(f"Shared-PW-Net P{prototypes}-S{slots} kmeans", "shared", prototypes, slots),
        ModelSpec("PW-Net", "pwnet", config=pw_config),
        ModelSpec("PW-Net*", "pwnet_star", slots=star_slots, final_push=True),
        ModelSpec("PW-Net**", "pwnet_star", slots=star_slots),
        ModelSpec("BC-MLP", "bc_mlp", config={"freeze_last": 0}),
    ]


@dataclass(frozen=True)
class Protocol:
    """How a teacher's dataset is collected and its students evaluated (the paper's rules).

    ``collect``: the teacher's acting while collecting (``"deterministic"``, ``"sample"`` or
    an epsilon); ``eval_epsilon``: random actions during evaluation (every policy alike);
    ``frame_size``: small frames kept for visualisation; ``shared``: Table 1's Shared-PW-Net
    (P, S); ``grid``: Table 2's P×S pairs (``None``: N·1, 2N·2, 2N·3, 3N·3 for N actions);
    ``batch_size``: the prototype students' minibatch (PW-Net keeps Kenny et al.'s 32).
    """

    collect: str | float = "deterministic"
    eval_epsilon: float = 0.0
    frame_size: tuple[int, int] | None = None
    shared: tuple[int, int] | None = None
    grid: str | None = None
    batch_size: int = 32


#: per teacher; the others use ``Protocol()`` (deterministic, P = 2N, S = 2)
PROTOCOLS: dict[str, Protocol] = {
    # the paper's Pong: epsilon-greedy teacher data, students greedy with 2.5% random actions
    "pong-dqn": Protocol(
        collect=0.0495,
        eval_epsilon=0.025,
        frame_size=(42, 32),
        shared=(8, 2),
        grid="6x2,8x2,8x3,10x3",
        batch_size=64,  # the reference's Pong setting
    ),
    # the paper's Car Racing: deterministic teacher data (30 episodes), Table 1's P6-S2, the
    # reference's batch 32; evaluation on the standard reward, or --eval-env protocol=paper
    "carracing-ppo": Protocol(frame_size=(48, 48), shared=(6, 2), grid="4x2,6x2,6x3,8x3"),
    # the best of Table 2 with the overlapping seed streams (docs/benchmarks.md)
    "lunarlander-td3": Protocol(shared=(4, 3)),
    # the best of Table 2 with the overlapping seed streams (docs/benchmarks.md)
    "lunarlander-ac": Protocol(shared=(12, 3)),
}


#: the command line's ``--acting`` words, as the ExplorationType every policy acts with
ACTING: dict[str, ExplorationType] = {
    "deterministic": ExplorationType.DETERMINISTIC,
    "sample": ExplorationType.RANDOM,
}


def collect_exploration(collect: str | float) -> dict:
    """:attr:`Protocol.collect` as :func:`collect_teacher_dataset`'s ``exploration_type`` and
    ``epsilon`` keywords: a float is epsilon-greedy around the teacher's greedy action."""
    if isinstance(collect, float):
        return {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": collect}
    if collect not in ACTING:
        raise ValueError(f"collect must be 'deterministic', 'sample' or a float epsilon, got {collect!r}.")
    return {"exploration_type": ACTING[collect], "epsilon": 0.0}


@dataclass(frozen=True)
class Job:
    """The missing seeds of one model (``spec`` None: the teacher), as one worker process
    trains and evaluates them; plain data, so that it pickles into a spawn Pool."""

    teacher_name: str
    weights: str | Path | None
    data_path: Path
    episodes: int
    exploration_type: ExplorationType
    eval_epsilon: float
    eval_env: dict
    spec: ModelSpec | None = None
    seeds: tuple[int, ...] = ()
    out_files: tuple[Path, ...] = ()


def _train(job: Job, teacher: Teacher, dataset: TeacherDataset) -> tuple[str, list]:
    """The policies of ``job``'s seeds: its model's students, trained together, or the teacher."""
    if job.spec is None:
        return "teacher", [teacher.actor] * len(job.seeds)
    template, cfg = job.spec.build(teacher, dataset)
    if job.exploration_type is ExplorationType.RANDOM and teacher.discrete and job.spec.kind != "pwnet":
        cfg.distill = "kl"  # match the sampling teacher's distribution, then sample from it
    distiller = Distiller(template, dataset, cfg, seeds=list(job.seeds), logger=None, progress=False)
    distiller.fit(resume=False)
    return job.spec.name, distiller.students


def run_job(job: Job) -> list[dict]:
    """Train ``job``'s students, then evaluate each on its seed's episodes (the teacher on
    the same ones); runs in a worker process and writes each seed's row once evaluated."""
    torch.set_num_threads(1)
    teacher, env_factory = load_named_teacher(job.teacher_name, job.weights)
    eval_factory = functools.partial(env_factory, **job.eval_env)
    dataset = TeacherDataset.load(job.data_path)
    name, policies = _train(job, teacher, dataset)
    rows = []
    for seed, policy, out_file in zip(job.seeds, policies, job.out_files, strict=True):
        res = evaluate(
            eval_factory,
            {name: policy},
            job.episodes,
            seed=10_000 + 1_000 * seed,
            teacher=teacher,
            dataset=dataset,
            exploration_type=job.exploration_type,
            epsilon=job.eval_epsilon,
            progress=False,
        )
        row = {"model": name, "seed": seed, "eval_env": job.eval_env, **res[name]}
        Path(out_file).parent.mkdir(parents=True, exist_ok=True)
        Path(out_file).write_text(json.dumps(row))
        rows.append(row)
    return rows


def seed_file(out_dir: Path, model: str, seed: int) -> Path:
    """Where one (model, seed) row is kept: ``out_dir/runs/<model>/seed<s>.json``."""
    return out_dir / "runs" / model.replace("*", "star").replace(" ", "_") / f"seed{seed}.json"


def ensure_dataset(
    teacher_name: str,
    weights: str | Path | None,
    data_path: Path,
    episodes: int,
    protocol: Protocol,
    exploration_type: ExplorationType,
) -> None:
    """Collect the teacher dataset at ``data_path`` unless it is already there; a sampling
    protocol (``RANDOM``) collects sampling, whatever ``protocol.collect`` says."""
    if (data_path / "meta.json").exists():
        return
    teacher, env_factory = load_named_teacher(teacher_name, weights)
    collect = "sample" if exploration_type is ExplorationType.RANDOM else protocol.collect
    collect_teacher_dataset(
        env_factory(), teacher, episodes, data_path, frame_size=protocol.frame_size, **collect_exploration(collect)
    )


def _load_row(out_file: Path, episodes: int, eval_env: dict) -> dict:
    """A finished seed's row, if it was evaluated under the same protocol."""
    row = json.loads(out_file.read_text())
    if row["episodes"] != episodes or row.get("eval_env", {}) != eval_env:
        raise ValueError(
            f"{out_file} was evaluated over {row['episodes']} episodes in env {row.get('eval_env', {})}, "
            f"not {episodes} in {eval_env}: use another --out for a different protocol, or the same "
            "--episodes and --eval-env to resume."
        )
    return row


def plan_jobs(
    base: Job, models: list[ModelSpec], seeds: int, out_dir: Path, batch_size: int
) -> tuple[list[Job], list[dict]]:
    """The jobs of the (model, seed) pairs not yet on disk (the teacher first), and the rows
    of those that are; ``batch_size`` is the prototype students' (PW-Net keeps its own)."""
    jobs, rows = [], []
    for spec in [None, *models]:
        name = "teacher" if spec is None else spec.name
        missing = []
        for seed in range(seeds):
            out_file = seed_file(out_dir, name, seed)
            if out_file.exists():
                rows.append(_load_row(out_file, base.episodes, base.eval_env))
            else:
                missing.append((seed, out_file))
        if not missing:
            continue
        if spec is not None and spec.kind != "pwnet":
            spec = replace(spec, config={"batch_size": batch_size, **spec.config})
        todo, files = zip(*missing, strict=True)
        jobs.append(replace(base, spec=spec, seeds=todo, out_files=files))
    return jobs, rows


def run_jobs(jobs: list[Job], workers: int, desc: str) -> list[dict]:
    """Every job's rows: in a spawn Pool of ``workers`` processes when there are several
    jobs (fork would copy this process's torch threads), otherwise here."""
    rows: list[dict] = []
    bar = tqdm(total=sum(len(job.seeds) for job in jobs), desc=desc, unit="run")
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            for done in pool.imap_unordered(run_job, jobs):
                rows += done
                bar.update(len(done))
    else:
        for job in jobs:
            done = run_job(job)
            rows += done
            bar.update(len(done))
    bar.close()
    return rows


def run_protocol(
    teacher_name: str,
    models: list[ModelSpec],
    seeds: int,
    episodes: int,
    out_dir: Path,
    *,
    weights: str | Path | None = None,
    dataset_episodes: int = 30,
    workers: int = 2,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    protocol: Protocol | None = None,
    collect_only: bool = False,
    data_dir: Path | None = None,
    eval_env: dict | None = None,
) -> list[dict]:
    """Collect the dataset once (``out_dir/data``), then train/evaluate every (model, seed)
    not already in ``out_dir/runs``; returns all per-seed rows (none with ``collect_only``:
    only the dataset, e.g. on one core while another sweep runs).

    The seeds of one model train together (:class:`Distiller` with ``seeds``); the models
    and the teacher's evaluation are spread over ``workers`` processes.

    ``exploration_type=ExplorationType.RANDOM``: the teacher collects and is evaluated
    sampling its actions, the discrete prototype students are distilled with KL to its
    logits and sample too (PW-Net's fixed W' keeps cross-entropy). Accuracy stays agreement
    with the teacher's greedy action; ``dataset_executed_accuracy`` is agreement with the
    sampled one. ``DETERMINISTIC`` (the default): everyone acts on its mode / argmax.

    ``protocol`` defaults to :data:`PROTOCOLS` of the teacher (e.g. Pong's epsilons).
    ``data_dir``: the teacher dataset (default ``out_dir/data``), e.g. one dataset shared by
    two evaluation protocols. ``eval_env``: keyword arguments of the teacher's env factory for
    the evaluation only (e.g. ``{"protocol": "paper"}`` for CarRacing's clipped rewards); the
    dataset is collected in the teacher's own env.
    """
    if exploration_type not in ACTING.values():
        raise ValueError(f"exploration_type must be DETERMINISTIC or RANDOM, got {exploration_type!r}.")
    protocol = protocol or PROTOCOLS.get(teacher_name, Protocol())
    out_dir = Path(out_dir)
    data_path = Path(data_dir) if data_dir is not None else out_dir / "data"
    ensure_dataset(teacher_name, weights, data_path, dataset_episodes, protocol, exploration_type)
    if collect_only:
        return []
    eval_env = dict(eval_env or {})
    base = Job(teacher_name, weights, data_path, episodes, exploration_type, protocol.eval_epsilon, eval_env)
    jobs, rows = plan_jobs(base, models, seeds, out_dir, protocol.batch_size)
    rows += run_jobs(jobs, workers, f"{teacher_name}: students")
    order = {name: i for i, name in enumerate(["teacher", *(m.name for m in models)])}
    return sorted(rows, key=lambda r: (order[r["model"]], r["seed"]))  # table rows in model order


def aggregate(rows: list[dict], discrete: bool) -> list[dict]:
    """One row per model (the teacher first): return mean ± SE over seeds (each seed's
    mean over its episodes), fidelity averaged over seeds, return ratio to the teacher."""
    fid = "accuracy" if discrete else "mse"
    out = []
    for model in ["teacher", *dict.fromkeys(r["model"] for r in rows if r["model"] != "teacher")]:
        mine = [r for r in rows if r["model"] == model]
        mean, se = mean_se([r["return_mean"] for r in mine])
        row = {"model": model, "return_mean": mean, "return_se": se, "seeds": len(mine)}
        if model != "teacher":
            row[fid] = mean_se([r["fidelity"][fid] for r in mine])[0]
            for key in (f"dataset_{fid}", f"dataset_executed_{fid}"):
                if all(key in r["fidelity"] for r in mine):
                    row[key] = mean_se([r["fidelity"][key] for r in mine])[0]
            if not discrete:
                # the paper's "MSE": the per-step errors summed over an episode, averaged over episodes
                per_episode = [r["fidelity"]["mse"] * r["fidelity"]["states"] / r["episodes"] for r in mine]
                row["mse_per_episode"] = mean_se(per_episode)[0]
            row["return_ratio"] = mean / out[0]["return_mean"] if out[0]["return_mean"] else None
        out.append(row)
    return out


def write_table(table: list[dict], out_dir: Path, stem: str, title: str, discrete: bool) -> None:
    """``stem.json``, ``stem.md`` and a bar plot ``stem.png`` (return ± SE per model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.json").write_text(json.dumps(table, indent=2))
    fid = "accuracy" if discrete else "mse"
    columns = {fid: "own states", f"dataset_{fid}": "teacher dataset"}
    if any(f"dataset_executed_{fid}" in row for row in table):
        columns[f"dataset_executed_{fid}"] = "teacher's executed actions"
    if not discrete:
        columns["mse_per_episode"] = "own states, summed per episode"
    header = " | ".join(f"{fid} ({what})" for what in columns.values())
    lines = [f"| model | return (mean ± SE over seeds) | ratio | {header} | seeds |", "|---" * (len(columns) + 4) + "|"]
    for row in table:
        se = f" ± {row['return_se']:.2f}" if row["return_se"] is not None else ""
        ratio = f"{row['return_ratio']:.3f}" if row.get("return_ratio") is not None else "–"
        cells = " | ".join(f"{row[key]:.4f}" if key in row else "–" for key in columns)
        lines.append(f"| {row['model']} | {row['return_mean']:.2f}{se} | {ratio} | {cells} | {row['seeds']} |")
    (out_dir / f"{stem}.md").write_text(f"# {title}\n\n" + "\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(1.2 * len(table) + 2, 3.5))
    names = [r["model"] for r in table]
    ax.bar(
        names,
        [r["return_mean"] for r in table],
        yerr=[r["return_se"] or 0 for r in table],
        capsize=4,
        color=["tab:gray"] + ["tab:blue"] * (len(table) - 1),
    )
    ax.set_ylabel("return (mean ± SE over seeds)")
    ax.set_title("\n".join(textwrap.wrap(title, 70)), fontsize=9)
    ax.tick_params(axis="x", rotation=20)
    fig.tight_layout()
    fig.savefig(out_dir / f"{stem}.png", dpi=120)
    plt.close(fig)


def add_protocol_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every table script shares."""
    teachers = "demo, lunarlander-ac, lunarlander-td3, pong-dqn, carracing-ppo"
    parser.add_argument("--teacher", default="lunarlander-ac", help=teachers)
    weights = (
        "state-dict path (default: under $PROTOPOOL_TEACHERS_DIR), or a teacher.pt for carracing-ppo (default: shipped)"
    )
    parser.add_argument("--weights", default=None, help=weights)
    parser.add_argument("--seeds", type=int, default=15)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--acting",
        choices=tuple(ACTING),
        default="deterministic",
        help="how teacher and students act (sample: KL distillation, sampled actions)",
    )
    parser.add_argument("--out", default=None, help="default: benchmarks/results/<teacher>[-sample]")
    parser.add_argument("--collect-only", action="store_true", help="collect OUT/data (if missing) and stop")
    parser.add_argument("--data", default=None, help="the teacher dataset folder (default: OUT/data)")
    parser.add_argument(
        "--eval-env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="env option for the evaluation only, e.g. protocol=paper (CarRacing); repeatable",
    )


def parse_key_value(item: str) -> tuple[str, object]:
    """``KEY=VALUE`` → (key, value), the value read as JSON where it is (numbers, booleans)."""
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise ValueError(f"--eval-env takes KEY=VALUE, got {item!r}.")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def run_table(
    args: argparse.Namespace, models_for: Callable[[Teacher], list[ModelSpec]], stem: str, label: str
) -> list[dict]:
    """Run the protocol for ``models_for(teacher)``, write ``OUT/<stem>.{json,md,png}``, print it."""
    # the collection here steps one env with one small forward per step: a second torch
    # thread gains nothing there and, beside the workers or another sweep, stalls on a busy core
    torch.set_num_threads(1)
    suffix = "-sample" if args.acting == "sample" else ""
    out = Path(args.out or f"benchmarks/results/{args.teacher}{suffix}")
    teacher, _ = load_named_teacher(args.teacher, args.weights)
    t0 = time.time()
    rows = run_protocol(
        args.teacher,
        models_for(teacher),
        args.seeds,
        args.episodes,
        out,
        weights=args.weights,
        workers=args.workers,
        exploration_type=ACTING[args.acting],  # the command line's word, mapped once here
        collect_only=args.collect_only,
        data_dir=args.data,
        eval_env=dict(parse_key_value(item) for item in args.eval_env),
    )
    if args.collect_only:
        print(f"dataset in {out / 'data'} ({time.time() - t0:.0f} s)")
        return []
    table = aggregate(rows, teacher.discrete)
    title = f"{label}, {args.teacher} ({args.acting}): {args.seeds} seeds x {args.episodes} episodes"
    title += f", evaluated with {', '.join(args.eval_env)}" if args.eval_env else ""
    write_table(table, out, stem, title, teacher.discrete)
    print((out / f"{stem}.md").read_text())
    print(f"wall time of this invocation: {time.time() - t0:.0f} s")
    return table
