"""Evaluate students against their teacher: return, and fidelity to the teacher."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_protopool import keys
from torchrl_protopool.data import TeacherDataset
from torchrl_protopool.data.episodes import (  # re-exported: part of the evaluation's API
    EpsilonRandomAction,
    agreement,
    fidelity_summary,
    mean_se,
    run_episodes,
    run_seeded_episodes,
)
from torchrl_protopool.modules.policy import StudentPolicy, module_device
from torchrl_protopool.modules.teacher import Teacher

__all__ = [
    "EpsilonRandomAction",
    "compare_edit",
    "dataset_fidelity",
    "evaluate",
    "format_table",
    "mean_se",
    "return_ratio",
    "run_episodes",
    "run_seeded_episodes",
]


@torch.no_grad()
def dataset_fidelity(policy: TensorDictModuleBase, teacher: Teacher, dataset: TeacherDataset) -> dict[str, float]:
    """Fidelity of ``policy`` (acting deterministically) to the teacher's labels on the
    teacher's own states; where the teacher explored while collecting (sampling,
    epsilon-greedy), also to the actions it actually took (``dataset_executed_*``)."""
    was_training = getattr(policy, "training", False)
    policy.eval()
    explored = dataset.explored
    agree, executed, count = 0.0, 0.0, 0
    # students act from the stored latents (their encoder is the teacher's, frozen); any
    # other policy from the stored observations
    from_latent = isinstance(policy, StudentPolicy)
    inputs = [dataset.latent_key] if from_latent else list(teacher.in_keys)
    label = dataset.label_key
    read = [*inputs, label] + ([keys.ACTION] if explored else [])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        device = module_device(policy)
        for _, chunk in dataset.iter_chunks(4096, keys=read):
            state = chunk.select(*inputs).copy().to(device)
            actions = (policy.act_from_latent(state) if from_latent else policy(state)).get(keys.ACTION).cpu()
            a, c = agreement(teacher.discrete, chunk.get(label), actions)
            agree, count = agree + a, count + c
            if explored:
                executed += agreement(teacher.discrete, chunk.get(keys.ACTION), actions)[0]
    policy.train(was_training)
    out = fidelity_summary(teacher, agree, count, prefix="dataset_")
    if explored:  # what the paper measures: agreement with the action the exploring teacher took
        out.update(fidelity_summary(teacher, executed, count, prefix="dataset_executed_"))
    return out


def evaluate(
    env_factory: Callable[[], EnvBase],
    policies: Mapping[str, TensorDictModuleBase],
    episodes: int = 30,
    seed: int = 0,
    *,
    teacher: Teacher | None = None,
    dataset: TeacherDataset | None = None,
    num_envs: int = 8,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    epsilon: float = 0.0,
    progress: bool = True,
) -> dict[str, dict]:
    """Evaluate several policies on the same episodes (same seed, same start states).

    Args:
        env_factory: builds one env (e.g. ``lambda: make_env("LunarLander-v3")``).
        policies: name → policy; name a policy ``"teacher"`` to get return ratios.
        episodes: episodes per policy.
        seed: env seed shared by all policies.

    Keyword Args:
        teacher: the wrapped teacher; enables fidelity on each student's own states.
        dataset: the teacher dataset; enables fidelity on the teacher's states.
        num_envs: envs stepping together (one batched policy call per step).
        exploration_type: how every policy acts: ``DETERMINISTIC`` (mode / argmax, the
            default) or ``RANDOM`` (sampling, for teachers that act best that way).
        epsilon: every policy's actions are replaced by random ones with this probability
            (:class:`EpsilonRandomAction`; the paper's Pong protocol: 0.025).

    Returns:
        name → :func:`run_episodes` result; students also get ``return_ratio`` (their mean
        return over the teacher's) and ``fidelity`` with ``accuracy`` / ``mse`` on their
        own states and ``dataset_accuracy`` / ``dataset_mse`` on the teacher dataset.

    Examples:
        >>> results = evaluate(lambda: make_env("LunarLander-v3"),
        ...                    {"teacher": teacher.actor, "student": student},
        ...                    episodes=2, teacher=teacher, dataset=dataset, progress=False)
        >>> sorted(results["student"]["fidelity"])
        ['accuracy', 'dataset_accuracy', 'dataset_states', 'states']
        >>> results["student"]["return_ratio"]  # an untrained student's, from 2 episodes: varies  # doctest: +SKIP
        -0.61
    """
    results: dict[str, dict] = {}
    for name, policy in policies.items():
        is_teacher = teacher is not None and policy is teacher.actor
        res = run_episodes(
            env_factory,
            policy,
            episodes,
            seed,
            teacher=None if is_teacher else teacher,
            num_envs=num_envs,
            exploration_type=exploration_type,
            epsilon=epsilon,
            progress=progress,
            desc=f"eval {name}",
        )
        if dataset is not None and teacher is not None and not is_teacher:
            res["fidelity"].update(dataset_fidelity(policy, teacher, dataset))
        results[name] = res
    if "teacher" in results:
        for name, res in results.items():
            if name != "teacher":
                res["return_ratio"] = return_ratio(res, results["teacher"])
    return results


def return_ratio(student: dict, teacher: dict) -> float | None:
    """The student's mean return over the teacher's, for a teacher of any sign: ``1 + (student −
    teacher) / |teacher|``, which is ``student / teacher`` for a positive teacher and stays below
    1 for a student worse than a teacher whose returns are negative (Acrobot's −500 against −95
    is −3.2, where a plain quotient gives 5.2); ``None`` where the teacher's is 0."""
    base = teacher["return_mean"]
    return 1 + (student["return_mean"] - base) / abs(base) if base else None


def compare_edit(
    original: StudentPolicy,
    edited: StudentPolicy,
    env_factory: Callable[[], EnvBase] | None,
    dataset: TeacherDataset,
    episodes: int = 10,
    seed: int = 0,
    *,
    teacher: Teacher,
    progress: bool = False,
) -> dict:
    """A student before and after an edit (:func:`~torchrl_protopool.training.edit_student`):
    its return on the same episodes and its fidelity to the teacher.

    Args:
        original: the student as it was.
        edited: the edited one.
        env_factory: builds one env of the teacher (``None`` with ``episodes=0``).
        dataset: the teacher dataset, for the fidelity on the teacher's states.
        episodes: episodes each (0: fidelity only).
        seed: the episodes' seed, shared by both: the episodes are paired.

    Keyword Args:
        teacher: the wrapped teacher.
        progress: progress bars.

    Returns:
        A dict: ``episodes`` and ``seed``; ``return``, with ``original``, ``edited`` and their
        paired ``difference`` (edited − original, episode by episode), each a ``mean`` and
        ``se`` (``None`` without episodes); ``fidelity``, with ``original`` and ``edited`` as
        :func:`evaluate` gives them (``dataset_accuracy`` / ``dataset_mse``, and with episodes
        ``accuracy`` / ``mse`` on each student's own states).

    Examples:
        >>> same = compare_edit(student, student, None, dataset, episodes=0, teacher=teacher)
        >>> same["return"], same["fidelity"]["original"] == same["fidelity"]["edited"]
        (None, True)
    """
    policies = {"original": original, "edited": edited}
    if episodes <= 0:
        fidelity = {name: dataset_fidelity(policy, teacher, dataset) for name, policy in policies.items()}
        return {"episodes": 0, "seed": seed, "return": None, "fidelity": fidelity}
    if env_factory is None:
        raise ValueError("the returns are measured in the env: pass env_factory, or episodes=0.")
    results = evaluate(env_factory, policies, episodes, seed, teacher=teacher, dataset=dataset, progress=progress)
    returns = {name: results[name]["returns"] for name in policies}
    paired = [e - o for o, e in zip(returns["original"], returns["edited"], strict=True)]
    summary = {name: dict(zip(("mean", "se"), mean_se(r), strict=True)) for name, r in returns.items()}
    summary["difference"] = dict(zip(("mean", "se"), mean_se(paired), strict=True))
    fidelity = {name: results[name]["fidelity"] for name in policies}
    return {"episodes": episodes, "seed": seed, "return": summary, "fidelity": fidelity}


def format_table(results: dict[str, dict]) -> str:
    """A plain-text table of :func:`evaluate`'s results: return ± SE, the ratio to the
    teacher's return and the fidelity, one row per policy.

    Examples:
        >>> row = {"return_mean": 200.0, "return_se": 5.0, "return_ratio": 1.0, "fidelity": {"accuracy": 0.9}}
        >>> print(format_table({"student": row}).splitlines()[1])
        student     200.00 ±   5.00     1.000    accuracy 0.9000 / nan
    """
    rows = ["policy    return (mean ± SE)    ratio    fidelity (own states / teacher dataset)"]
    for name, res in results.items():
        se = res["return_se"]
        ret = f"{res['return_mean']:8.2f} ± {se:6.2f}" if se is not None else f"{res['return_mean']:8.2f}"
        ratio = f"{res['return_ratio']:.3f}" if res.get("return_ratio") is not None else "  -  "
        fid = res.get("fidelity")
        if fid:
            kind = "accuracy" if "accuracy" in fid else "mse"
            fid_txt = f"{kind} {fid[kind]:.4f} / {fid.get('dataset_' + kind, float('nan')):.4f}"
        else:
            fid_txt = "-"
        rows.append(f"{name:<9} {ret:<21} {ratio:<8} {fid_txt}")
    return "\n".join(rows)
