"""The report's "Do the explanations hold?" sections: deletion faithfulness, the return lost
without each prototype in the env, stability under noise and compactness, each measured by
:mod:`~torchrl_protopool.explain.quality` and :mod:`~torchrl_protopool.explain.consistency`
(this module only chooses their inputs and shows their results)."""

from __future__ import annotations

import html
from collections.abc import Callable
from pathlib import Path

import torch
from torchrl.envs import EnvBase

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.explain.consistency import explanation_stability
from torchrl_protopool.explain.explanation import prototype_head
from torchrl_protopool.explain.figures import plot_ablation, plot_deletion_curve
from torchrl_protopool.explain.page import fmt, table
from torchrl_protopool.explain.quality import ablation_returns, compactness, deletion_curve
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["explanation_tests", "quality_sections"]


#: the most states the deletion and stability tests read where observations are images
IMAGE_STATES = 1000


def _image_observations(student: StudentPolicy, dataset: TeacherDataset) -> bool:
    """Whether the student's stored observations are images (two or more dimensions a row)."""
    stored = dataset.all_rows.keys(include_nested=True)
    return any(k in stored and dataset.all_rows.get(k).ndim > 2 for k in student.encoder.in_keys)


def sample_episodes(dataset: TeacherDataset, most: int) -> TeacherDataset:
    """The dataset itself up to ``most`` rows, else its first whole episodes within ``most`` rows
    (at least one): the stability test compares consecutive steps, so episodes stay whole."""
    if len(dataset) <= most:
        return dataset
    episode = torch.cat([c.get(keys.EPISODE).reshape(-1) for _, c in dataset.iter_chunks(keys=[keys.EPISODE])])
    within = int((torch.bincount(episode).cumsum(0) <= most).sum())
    return dataset.first_episodes(min(max(within, 1), dataset.meta["episodes"]))


def deletion_ks(m: int) -> list[int]:
    """Numbers of prototypes to remove: 0, 1, 2, 4, … below M, and M itself."""
    ks, k = [0], 1
    while k < m:
        ks.append(k)
        k *= 2
    return [*ks, m]


def explanation_tests(
    student: StudentPolicy,
    dataset: TeacherDataset,
    env_factory: Callable[..., EnvBase],
    *,
    teacher: Teacher | None = None,
    ablation_episodes: int = 0,
    states: int = 5000,
    seed: int = 0,
) -> dict:
    """The four tests' results, JSON-able: ``deletion`` and ``stability`` on the first whole
    episodes of ``dataset`` within ``states`` rows (bounded time on any dataset; at most
    :data:`IMAGE_STATES` for image observations, which stability passes through the teacher's
    CNN four times), ``compactness`` on all of it, ``ablation`` over ``ablation_episodes`` paired
    episodes per prototype in the env (``None`` when 0: it costs M + 1 evaluations)."""
    if _image_observations(student, dataset):
        states = min(states, IMAGE_STATES)
    sample = sample_episodes(dataset, states)
    m = prototype_head(student).num_prototypes
    ablation = None
    if ablation_episodes > 0:
        ablation = ablation_returns(student, env_factory, ablation_episodes, seed, num_envs=min(8, ablation_episodes))
    return {
        "states": len(sample),
        "episodes": sample.meta["episodes"],
        "deletion": deletion_curve(student, sample, ks=deletion_ks(m), seed=seed),
        "stability": explanation_stability(student, sample, seed=seed),
        "compactness": compactness(student, dataset, teacher=teacher),
        "ablation": ablation,
    }


def _deletion_section(out: Path, curve: dict) -> list[str]:
    plot_deletion_curve(curve, out / "deletion")
    header = ["prototypes removed (k)", "explanation vs student", "random vs student"]
    header += ["explanation vs teacher", "random vs teacher"]
    targets = [("explanation", "student"), ("random", "student"), ("explanation", "teacher"), ("random", "teacher")]
    columns = [curve[w][g] or [None] * len(curve["ks"]) for w, g in targets]  # no teacher labels: None
    rows = [[k, *(fmt(c[i]) for c in columns)] for i, k in enumerate(curve["ks"])]
    rows.append(["area", *(fmt(curve["area"][w][g]) for w, g in targets)])
    accuracy = curve["metric"] == "accuracy"
    reading = "below 1 is faithful" if accuracy else "above 1 is faithful"
    measured = "the fraction of actions unchanged (accuracy)" if accuracy else "the squared error (MSE) of the actions"
    return [
        "<h3>Faithfulness: deletion</h3>",
        f"<p>Per state, the k prototypes its explanation names first are removed, against k random ones, and "
        f"the student decides again: {measured}, against its own action before removal and against the "
        "teacher's. Area ratio explanation / random: "
        f'<b id="deletion-ratio">{fmt(curve["ratio"]["student"])}</b> against the student\'s own action, '
        f"{fmt(curve['ratio']['teacher'])} against the teacher ({reading}).</p>",
        '<img src="deletion.png" alt="deletion curve">',
        table(header, rows, "deletion"),
    ]


def _ablation_section(out: Path, result: dict | None) -> list[str]:
    if result is None:
        return [
            "<h3>Ablation in the env</h3>",
            '<p id="ablation-off" class="note">Not measured: it plays M + 1 evaluations '
            "(write_report(..., ablation_episodes=10), or protopool explain --ablation-episodes 10).</p>",
        ]
    plot_ablation(result, out / "ablation")
    rows = [
        [f"p{a['prototype']}", fmt(a["return_mean"]), fmt(a["drop_mean"]), fmt(a["drop_se"])]
        for a in result["ablations"]
    ]
    base = result["baseline"]
    return [
        "<h3>Ablation in the env</h3>",
        f"<p>The student played {result['episodes']} episodes as it is (return {fmt(base['return_mean'])} "
        f"± {fmt(base['return_se'])}), then the same episodes without each prototype: the paired drop.</p>",
        '<img src="ablation.png" alt="return drop per ablated prototype">',
        table(["prototype removed", "return", "drop", "± SE"], rows, "ablation"),
    ]


def _stability_section(result: dict) -> list[str]:
    rows = [
        [
            f"{scale:g}",
            *(fmt(result[k][i]) for k in ("top_unchanged", "top3_unchanged", "decision_unchanged", "ris_median")),
        ]
        for i, scale in enumerate(result["noise_scales"])
    ]
    header = ["noise (× dimension std)", "top prototype unchanged", "top-3 unchanged", "decision unchanged"]
    consecutive = result["consecutive"]
    return [
        "<h3>Stability under noise</h3>",
        f"<p>Gaussian noise on the {html.escape(result['perturbed'])} of {result['states']} states; the fraction "
        f"whose explanation stayed the same. From one step of an episode to the next (no noise), the top "
        f"prototype stayed the same in a fraction {fmt(consecutive['top_unchanged'])} of "
        f"{consecutive['pairs']} pairs of steps.</p>",
        table([*header, "relative input stability (median)"], rows, "stability"),
    ]


def _compactness_section(result: dict, m: int) -> list[str]:
    readable = result["readable_parameters"]
    rows = [
        [f"prototypes deciding {float(level):.0%} of the decisions", f"{n} of {m}"]
        for level, n in result["prototypes_needed"].items()
    ]
    rows += [
        ["readable parameters: prototypes (M·D)", readable["prototypes"]],
        ["readable parameters: slots (N·K)", readable["slots"]],
        ["readable parameters: W (N·N·K)", readable["weight"]],
        ["readable parameters: total", readable["total"]],
        ["teacher parameters", fmt(result["teacher_parameters"])],
        ["readable / teacher", fmt(result["readable_over_teacher"])],
        ["projection φ (measures similarity, not read)", fmt(result["projection_parameters"])],
    ]
    return [
        "<h3>Compactness</h3>",
        f"<p>Over the {result['decisions']} decisions of the dataset: how few prototypes decide them, "
        "and how much a person reads to follow every one, against the teacher's network.</p>",
        table(["measure", "value"], rows, "compactness"),
    ]


def quality_sections(out: Path, tests: dict, m: int) -> list[str]:
    """The HTML of :func:`explanation_tests`' results, its figures written into ``out``."""
    return [
        '<h2 id="explanation-tests">Do the explanations hold?</h2>',
        f'<p class="note">The tests of docs/explanations.md ("Testing the explanations"), on {tests["states"]} '
        f"states of {tests['episodes']} dataset episodes (the data the student was distilled from).</p>",
        *_deletion_section(out, tests["deletion"]),
        *_ablation_section(out, tests["ablation"]),
        *_stability_section(tests["stability"]),
        *_compactness_section(tests["compactness"], m),
    ]
