"""Whether a prototype student's explanations are true and small: deletion faithfulness on
held-out states, the return lost without each prototype in the env, and compactness.

Stability under noise and the agreement of two runs' prototypes are in
:mod:`torchrl_protopool.explain.consistency`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import agreement
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.evaluation import mean_se, run_episodes
from torchrl_protopool.explain.explanation import explain_decisions, prototype_head
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["ExplanationInputError", "ablation_returns", "compactness", "deletion_curve"]

#: rows per pass through the student (bounded memory however large the dataset)
CHUNK = 4096


class ExplanationInputError(ProtopoolError, ValueError):
    """Input an explanation metric cannot measure (a k above the pool's size, a dataset without
    the observations a metric perturbs, students of different teachers); the message names the fix."""


def student_latent(student: StudentPolicy, td: TensorDictBase) -> torch.Tensor:
    """The latents of ``td``'s states on the student's device: the stored ones where ``td``
    holds the latent key, else its observations through the student's (the teacher's) encoder."""
    td = td.copy().to(student.device)
    if student.latent_key not in td.keys(include_nested=True):
        missing = [k for k in student.encoder.in_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise ExplanationInputError(
                f"the states hold neither the latent {student.latent_key!r} nor the observation {missing}: "
                "pass dataset rows (dataset.rows(index)) or states from the student's env."
            )
        with torch.no_grad():
            td = student.encoder(td)
    return td.get(student.latent_key).float()


def decision_ranking(student: StudentPolicy, td: TensorDictBase, top: int) -> TensorDictBase:
    """:func:`~torchrl_protopool.explain_decisions`' ``states`` for a [B] batch, the ``top`` prototypes ranked."""
    return explain_decisions(student, td, top=top)["states"]


def _chunks(
    student: StudentPolicy, states: TensorDictBase | TeacherDataset, labels: torch.Tensor | None
) -> Iterator[tuple[torch.Tensor, torch.Tensor | None]]:
    """``(latent [B, D] on the student's device, teacher labels [B, ..] or None)`` per chunk."""
    if isinstance(states, TeacherDataset):
        read = [states.latent_key] + ([states.label_key] if labels is None else [])
        for start, chunk in states.iter_chunks(CHUNK, keys=read):
            own = chunk.get(states.label_key) if labels is None else labels[start : start + len(chunk)]
            yield chunk.get(states.latent_key).float().to(student.device), own
        return
    flat = states.reshape(-1)
    if labels is None and keys.TEACHER_ACTION in flat.keys(include_nested=True):
        labels = flat.get(keys.TEACHER_ACTION)
    for start in range(0, len(flat), CHUNK):
        chunk = flat[start : start + CHUNK]
        yield student_latent(student, chunk), None if labels is None else labels[start : start + CHUNK]


def _count(states: TensorDictBase | TeacherDataset) -> int:
    return len(states) if isinstance(states, TeacherDataset) else states.reshape(-1).shape[0]


def _act(
    student: StudentPolicy, head: PrototypeHead, latent: torch.Tensor, removed: torch.Tensor | None
) -> torch.Tensor:
    """The student's greedy action on ``latent`` with ``removed`` [B, k] prototypes ablated per state."""
    td = TensorDict({student.latent_key: latent}, [latent.shape[0]], device=latent.device)
    ablation = head.ablated(removed) if removed is not None else contextlib.nullcontext()
    with set_exploration_type(ExplorationType.DETERMINISTIC), ablation:
        return student.act_from_latent(td).get(keys.ACTION).cpu()


def _area(ks: list[int], values: list[float]) -> float:
    """The curve's mean height: the trapezoid area over k, divided by the range of k."""
    if len(ks) == 1:
        return values[0]
    x, y = torch.tensor(ks, dtype=torch.float64), torch.tensor(values, dtype=torch.float64)
    return float(torch.trapezoid(y, x) / (x[-1] - x[0]))


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


@torch.no_grad()
def deletion_curve(
    student: StudentPolicy,
    states: TensorDictBase | TeacherDataset,
    ks: Sequence[int] = (0, 1, 2, 4, 8),
    teacher_actions: torch.Tensor | None = None,
    random_repeats: int = 5,
    seed: int = 0,
) -> dict:
    """Deletion faithfulness: does removing the prototypes an explanation names change the decision?

    Per state, the k prototypes :func:`~torchrl_protopool.explain_decisions` names first in
    ``decision_prototypes`` (the largest absolute contributions to the chosen action;
    continuous: to the output of largest absolute value) are removed from the slot sums
    (:meth:`~torchrl_protopool.modules.PrototypeHead.ablated`), and separately k prototypes
    drawn at random (``random_repeats`` draws, averaged); the student's greedy action is then
    compared with its unablated action and with the teacher's label, for each k.

    How to read it: discrete students report ``"accuracy"`` (the fraction of states whose
    action is unchanged, or equal to the teacher's), continuous ones ``"mse"`` (the squared
    error to the unablated action, or to the teacher's, averaged over action dimensions). A
    faithful explanation loses agreement faster than random deletion: the ``explanation``
    curve falls below the ``random`` one (accuracy), or rises above it (MSE). ``area`` holds
    each curve's mean height over k (trapezoids), and ``ratio`` is explanation-area /
    random-area: below 1 is faithful for accuracy, above 1 for MSE (``None`` where the
    random area is 0). At k = M both curves meet: with every prototype removed a discrete
    student's logits are all 0 and it takes its first action. Measure it on held-out states
    (e.g. the validation rows of :func:`~torchrl_protopool.data.episode_split`) to say
    something beyond the training set.

    Args:
        student: a prototype student (SharedPWNet, PWNet, PWNetStar).
        states: states with the latent or the observation, batch ``[B]`` (e.g.
            ``dataset.rows(index)``), or a whole :class:`TeacherDataset`.
        ks: numbers of prototypes removed, each in [0, M]; sorted, 0 gives the unablated point.
        teacher_actions: the teacher's labels for ``states`` ([B] indices, [B, N] one-hot or
            actions); by default the dataset's labels, or ``("teacher", "action")`` in the
            states when present, else no teacher curve (``None``).
        random_repeats: random draws per state and k.
        seed: seeds the random draws (a ``torch.Generator``: the global stream is untouched).

    Returns:
        ``{"metric", "ks", "states", "random_repeats", "seed", "explanation": {"student",
        "teacher"}, "random": {"student", "teacher"}, "area": {"explanation": {...},
        "random": {...}}, "ratio": {"student", "teacher"}}``, the curves as lists over ``ks``.

    Examples:
        >>> from torchrl_protopool.data import episode_split
        >>> from torchrl_protopool.explain import deletion_curve
        >>> _, held_out, _ = episode_split(dataset, 0.5, seed=0)
        >>> curve = deletion_curve(student, dataset.rows(held_out), ks=(0, 1, 2, 4))
        >>> curve["metric"], curve["ks"], curve["explanation"]["student"][0]  # k = 0: the student itself
        ('accuracy', [0, 1, 2, 4], 1.0)
        >>> curve["ratio"]["student"]  # < 1: the named prototypes matter more than random ones  # doctest: +SKIP
        0.42
    """
    head = prototype_head(student)
    m = head.num_prototypes
    ks = sorted({int(k) for k in ks})
    if not ks or ks[0] < 0 or ks[-1] > m:
        raise ExplanationInputError(
            f"ks must be numbers of prototypes in [0, {m}] (this student has M={m}), got {ks}: "
            f"pass e.g. ks=(0, 1, 2, {m})."
        )
    if random_repeats < 1:
        raise ExplanationInputError(f"random_repeats must be at least 1, got {random_repeats}.")
    n = _count(states)
    if teacher_actions is not None and len(teacher_actions) != n:
        raise ExplanationInputError(
            f"teacher_actions has {len(teacher_actions)} rows for {n} states: pass one label per state."
        )
    generator = torch.Generator().manual_seed(seed)
    was_training = student.training
    student.eval()
    curves, targets = ("explanation", "random"), ("student", "teacher")
    sums = {(which, target): [0.0] * len(ks) for which in curves for target in targets}
    count, labelled = 0, True
    for latent, labels in _chunks(student, states, teacher_actions):
        b = latent.shape[0]
        labelled = labelled and labels is not None
        ranking = decision_ranking(student, TensorDict({student.latent_key: latent}, [b]), top=m)["decision_prototypes"]
        full = _act(student, head, latent, None)
        draws = [torch.rand(b, m, generator=generator).argsort(-1) for _ in range(random_repeats)]
        for i, k in enumerate(ks):
            for which, removed in [("explanation", [ranking[:, :k]]), ("random", [d[:, :k] for d in draws])]:
                for index in removed:
                    actions = _act(student, head, latent, index)
                    sums[which, "student"][i] += agreement(student.discrete, full, actions)[0] / len(removed)
                    if labels is not None:
                        sums[which, "teacher"][i] += agreement(student.discrete, labels, actions)[0] / len(removed)
        count += b
    student.train(was_training)
    if count == 0:
        raise ExplanationInputError("no states to measure: pass at least one state.")
    measured = [t for t in targets if t == "student" or labelled]
    curve = {w: {t: [v / count for v in sums[w, t]] if t in measured else None for t in targets} for w in curves}
    area = {w: {t: None if c is None else _area(ks, c) for t, c in curve[w].items()} for w in curves}
    return {
        "metric": "accuracy" if student.discrete else "mse",
        "ks": ks,
        "states": count,
        "random_repeats": random_repeats,
        "seed": seed,
        **curve,
        "area": area,
        "ratio": {t: _ratio(area["explanation"][t], area["random"][t]) for t in targets},
    }


@torch.no_grad()
def ablation_returns(
    student: StudentPolicy,
    env_factory: Callable[[], EnvBase],
    episodes: int = 10,
    seed: int = 0,
    prototypes: Sequence[int] | None = None,
    *,
    num_envs: int = 8,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    epsilon: float = 0.0,
) -> dict:
    """In-env ablation: the return lost when one prototype is removed for whole episodes.

    The student plays ``episodes`` episodes as it is, then again with each prototype of
    ``prototypes`` ablated in turn (:meth:`~torchrl_protopool.modules.PrototypeHead.ablated`), on the same env seeds
    (:func:`~torchrl_protopool.evaluation.run_episodes`: the same start states), so the
    episodes are paired: the drop of episode i is its unablated return minus its ablated one.

    How to read it: ``"without prototype 3 the return falls by drop_mean ± drop_se"`` (mean
    and standard error of the paired drops). A drop near 0 means the policy does not need
    that prototype in the env (a prototype with no weight in W has a drop of exactly 0);
    a negative drop means it did better without it.

    Args:
        student: a prototype student.
        env_factory: builds one env (e.g. ``lambda: make_env("LunarLander-v3")``).
        episodes: episodes per run (the unablated one and each ablation).
        seed: the env seed every run shares.
        prototypes: the prototypes to ablate (default: all M, one after another: M + 1 runs).

    Keyword Args:
        num_envs, exploration_type, epsilon: as :func:`~torchrl_protopool.evaluate`.

    Returns:
        ``{"episodes", "seed", "baseline": {"returns", "return_mean", "return_se"},
        "ablations": [{"prototype", "returns", "return_mean", "drop_mean", "drop_se"}, ...]}``,
        in the order of ``prototypes``.

    Examples:
        >>> from torchrl_protopool.explain import ablation_returns
        >>> result = ablation_returns(student, lambda: make_env("LunarLander-v3", max_episode_steps=60),
        ...                           episodes=2, prototypes=[0], num_envs=1)
        >>> [a["prototype"] for a in result["ablations"]], len(result["baseline"]["returns"])
        ([0], 2)
        >>> result["ablations"][0]["drop_mean"]  # the untrained student's: varies  # doctest: +SKIP
        3.1
    """
    head = prototype_head(student)
    m = head.num_prototypes
    chosen = list(range(m)) if prototypes is None else [int(p) for p in prototypes]
    if any(not 0 <= p < m for p in chosen):
        raise ExplanationInputError(f"prototypes must be indices in [0, {m}) (this student has M={m}), got {chosen}.")

    def returns() -> list[float]:
        run = run_episodes(
            env_factory, student, episodes, seed, num_envs=num_envs, exploration_type=exploration_type, epsilon=epsilon
        )
        return run["returns"]

    base = returns()
    mean, se = mean_se(base)
    ablations = []
    for p in chosen:
        with head.ablated([p]):
            ablated = returns()
        drop_mean, drop_se = mean_se([b - a for b, a in zip(base, ablated, strict=True)])
        ablations.append(
            {
                "prototype": p,
                "returns": ablated,
                "return_mean": mean_se(ablated)[0],
                "drop_mean": drop_mean,
                "drop_se": drop_se,
            }
        )
    return {
        "episodes": len(base),
        "seed": seed,
        "baseline": {"returns": base, "return_mean": mean, "return_se": se},
        "ablations": ablations,
    }


def _parameters(module: torch.nn.Module | None) -> int | None:
    return None if module is None else sum(p.numel() for p in module.parameters())


@torch.no_grad()
def compactness(
    student: StudentPolicy,
    dataset: TeacherDataset,
    teacher: Teacher | None = None,
    levels: Sequence[float] = (0.9, 0.99),
) -> dict:
    """How few prototypes cover the decisions, and how much a person reads against the teacher.

    Every dataset state's decision has a top prototype (the first of
    :func:`~torchrl_protopool.explain_decisions`' ``decision_prototypes``); the prototypes sorted by how many
    decisions they top, ``prototypes_needed[level]`` is the fewest that top ``level`` of
    them. The parameters a person must read to follow every decision are the prototypes
    (M·D: each a real state), the slots (N·K: which prototype each holds, the hard
    assignment) and W (N·N·K); the projection φ is not read (it only measures similarity).

    How to read it: ``prototypes_needed["0.9"] == 1`` means one prototype decides 90% of
    the states; ``readable_over_teacher`` well below 1 means the explanation is much smaller
    than the network it replaces.

    Args:
        student: a prototype student.
        dataset: the teacher dataset to count decisions on.
        teacher: the wrapped teacher, for its parameter count (a student holds only its
            encoder); without it ``teacher_parameters`` and the ratio are ``None``.
        levels: the coverage levels, in (0, 1].

    Returns:
        ``{"decisions", "usage" (per prototype, the fraction of decisions it tops),
        "order" (prototypes by that, most first), "prototypes_needed" {str(level): count},
        "readable_parameters" {"prototypes", "slots", "weight", "total"},
        "projection_parameters", "encoder_parameters", "teacher_parameters",
        "readable_over_teacher"}``.

    Examples:
        >>> from torchrl_protopool.explain import compactness
        >>> c = compactness(student, dataset, teacher=teacher)
        >>> c["readable_parameters"], c["teacher_parameters"]  # 8 prototypes of 64, 4 × 2 slots, W 4 × 8
        ({'prototypes': 512, 'slots': 8, 'weight': 32, 'total': 552}, 4996)
        >>> 1 <= c["prototypes_needed"]["0.9"] <= c["prototypes_needed"]["0.99"] <= 8
        True
    """
    head = prototype_head(student)
    if any(not 0 < level <= 1 for level in levels):
        raise ExplanationInputError(f"coverage levels must be in (0, 1], got {list(levels)}.")
    m = head.num_prototypes
    counts = torch.zeros(m, dtype=torch.long)
    for _, chunk in dataset.iter_chunks(CHUNK, keys=[dataset.latent_key]):
        top = decision_ranking(student, chunk, top=1)["decision_prototypes"][:, 0]
        counts += torch.bincount(top, minlength=m)
    total = int(counts.sum())
    if total == 0:
        raise ExplanationInputError("the dataset is empty: collect some states first.")
    ordered, order = counts.sort(descending=True, stable=True)
    covered = ordered.cumsum(0).double() / total
    needed = {str(level): int((covered < level - 1e-12).sum()) + 1 for level in levels}
    n, k = head.num_actions, head.num_slots
    readable = {"prototypes": m * head.latent_dim, "slots": n * k, "weight": head.weight.numel()}
    readable["total"] = sum(readable.values())
    teacher_params = _parameters(teacher.actor) if teacher is not None else None
    return {
        "decisions": total,
        "usage": (counts.double() / total).tolist(),
        "order": order.tolist(),
        "prototypes_needed": needed,
        "readable_parameters": readable,
        "projection_parameters": _parameters(head.projection),
        "encoder_parameters": _parameters(student.encoder),
        "teacher_parameters": teacher_params,
        "readable_over_teacher": _ratio(readable["total"], teacher_params),
    }
