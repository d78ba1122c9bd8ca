"""Evaluate students against their teacher: return, and fidelity to the teacher."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase, ExplorationType, SerialEnv, set_exploration_type
from tqdm.auto import tqdm

from torchrl_protopool.data.teacher_dataset import LABEL_KEY, TeacherDataset, action_index
from torchrl_protopool.envs import keep_num_threads
from torchrl_protopool.modules.policy import StudentPolicy, check_action_spec
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["EpsilonRandomAction", "dataset_fidelity", "evaluate", "mean_se", "run_episodes", "run_seeded_episodes"]


def mean_se(values: list[float]) -> tuple[float, float | None]:
    """Mean and standard error (sample std / sqrt(n)); the error is ``None`` for n < 2."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def _agreement(teacher: Teacher, target: torch.Tensor, actions: torch.Tensor) -> tuple[float, int]:
    """Sum of per-state agreement (discrete: equal actions; continuous: squared error
    averaged over action dimensions) and the number of states."""
    if teacher.discrete:
        return (action_index(target) == action_index(actions)).float().sum().item(), len(actions)
    return (target - actions).pow(2).mean(-1).sum().item(), len(actions)


def _fidelity(teacher: Teacher, total: float, count: int, prefix: str = "") -> dict[str, float]:
    name = "accuracy" if teacher.discrete else "mse"
    return {f"{prefix}{name}": total / max(count, 1), f"{prefix}states": count}


class EpsilonRandomAction(TensorDictModuleBase):
    """With probability ``epsilon`` per step, replace the policy's action by a uniformly
    random one, whatever the exploration type: an evaluation protocol's noise (the paper's
    Pong students act greedily with 2.5% random actions), not the policy's exploration.
    The policy's own action is kept under ``greedy_key``, so fidelity measures its decisions.

    Args:
        spec: the (unbatched) action spec to draw random actions from.
        epsilon: the probability of a random action.
    """

    def __init__(
        self,
        spec: TensorSpec,
        epsilon: float,
        action_key: NestedKey = "action",
        greedy_key: NestedKey = "greedy_action",
    ) -> None:
        super().__init__()
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}.")
        self.spec, self.epsilon = spec, epsilon
        self.action_key, self.greedy_key = action_key, greedy_key
        self.in_keys, self.out_keys = [action_key], [action_key, greedy_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch = action.shape[: action.ndim - len(self.spec.shape)]
        random = self.spec.rand(batch).to(action.dtype)
        pick = (torch.rand(batch) < self.epsilon).reshape(*batch, *([1] * len(self.spec.shape)))
        tensordict.set(self.greedy_key, action)
        tensordict.set(self.action_key, torch.where(pick, random, action))
        return tensordict


@torch.no_grad()
def run_episodes(
    env_factory: Callable[[], EnvBase],
    policy: TensorDictModuleBase,
    episodes: int,
    seed: int = 0,
    *,
    teacher: Teacher | None = None,
    num_envs: int = 8,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    epsilon: float = 0.0,
    progress: bool = False,
    desc: str = "eval",
) -> dict:
    """Run ``episodes`` complete episodes of ``policy`` on ``num_envs`` envs stepping together.

    Env ``i`` plays episodes ``i, i + num_envs, …``; the kept episodes are fixed in advance
    (not the first to end, which would favour short ones), so two policies evaluated with
    the same seed start from the same states. With ``teacher``, the teacher labels every
    state the policy visits in the kept episodes (fidelity on the policy's own states).
    ``epsilon`` > 0 replaces that fraction of the actions by random ones
    (:class:`EpsilonRandomAction`); fidelity is then measured on the policy's own choices.

    Returns:
        ``{"returns": [...], "return_mean", "return_se", "episodes", "steps"}`` plus
        ``"fidelity"`` when ``teacher`` is given.
    """
    n = min(num_envs, episodes)
    per_env = math.ceil(episodes / n)
    env = SerialEnv(n, env_factory)
    env.set_seed(seed)
    torch.manual_seed(seed)
    for spec in (teacher.action_spec if teacher is not None else None, getattr(policy, "action_spec", None)):
        if spec is not None:
            check_action_spec(spec, env.action_spec)
    was_training = getattr(policy, "training", False)
    policy.eval()
    acting = policy
    if epsilon > 0:
        spec = teacher.action_spec if teacher is not None else env.action_spec[0]
        acting = TensorDictSequential(policy, EpsilonRandomAction(spec, epsilon))
    collector = Collector(
        env,
        acting,
        frames_per_batch=n * 250,
        total_frames=-1,
        exploration_type=exploration_type,
        auto_register_policy_transforms=False,
    )
    returns: list[list[float]] = [[] for _ in range(n)]
    agree, count, steps = 0.0, 0, 0
    env_id = torch.arange(n).unsqueeze(-1)
    bar = tqdm(total=episodes, desc=desc, unit="ep", disable=not progress)
    for batch in collector:
        done = batch["next", "done"][..., 0]
        before = torch.tensor([len(r) for r in returns]).unsqueeze(-1)
        episode = before + torch.cumsum(done.long(), -1) - done.long()
        kept = episode * n + env_id < episodes
        steps += int(kept.sum())
        if teacher is not None and kept.any():
            rows = batch[kept]
            chosen = rows.get("greedy_action") if epsilon > 0 else rows.get("action")
            a, c = _agreement(teacher, teacher.label(rows.copy()).get(LABEL_KEY), chosen)
            agree, count = agree + a, count + c
        ends = batch["next", "episode_reward"][..., 0]
        for i in range(n):
            returns[i] += ends[i][done[i] & kept[i]].tolist()
        bar.n = sum(len(r) for r in returns)
        bar.refresh()
        if all(len(r) * n + i >= episodes for i, r in enumerate(returns)):
            break
    with keep_num_threads():
        collector.shutdown()
    bar.close()
    policy.train(was_training)
    ordered = [returns[i][j] for j in range(per_env) for i in range(n) if j * n + i < episodes]
    mean, se = mean_se(ordered)
    out = {"returns": ordered, "return_mean": mean, "return_se": se, "episodes": len(ordered), "steps": steps}
    if teacher is not None:
        out["fidelity"] = _fidelity(teacher, agree, count)
    return out


@torch.no_grad()
def run_seeded_episodes(
    env_factory: Callable[[], EnvBase],
    policy: TensorDictModuleBase,
    seeds: list[int],
    *,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    max_steps: int = 100_000,
) -> list[float]:
    """Returns of one episode per seed, each started with ``env.reset(seed=s)``: the same
    episodes as a plain gymnasium loop calling ``reset(seed=s)`` (tested), to compare with
    returns measured outside TorchRL. Sequential, on one env."""
    env = env_factory()
    policy.eval()
    returns = []
    with set_exploration_type(exploration_type):
        for seed in seeds:
            start = env.reset(seed=seed)
            rollout = env.rollout(max_steps, policy, auto_reset=False, tensordict=start, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
    env.close()
    return returns


@torch.no_grad()
def dataset_fidelity(policy: TensorDictModuleBase, teacher: Teacher, dataset: TeacherDataset) -> dict[str, float]:
    """Fidelity of ``policy`` (acting deterministically) to the teacher's labels on the
    teacher's own states; where the teacher explored while collecting (sampling,
    epsilon-greedy), also to the actions it actually took (``dataset_executed_*``)."""
    was_training = getattr(policy, "training", False)
    policy.eval()
    explored = dataset.meta.get("exploration", "deterministic") != "deterministic"
    agree, executed, count = 0.0, 0.0, 0
    # students act from the stored latents (their encoder is the teacher's, frozen); any
    # other policy from the stored observations
    from_latent = isinstance(policy, StudentPolicy)
    inputs = [dataset.latent_key] if from_latent else list(teacher.in_keys)
    keys = [*inputs, LABEL_KEY] + (["action"] if explored else [])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _, chunk in dataset.iter_chunks(4096, keys=keys):
            state = chunk.select(*inputs).copy()
            actions = (policy.act_from_latent(state) if from_latent else policy(state)).get("action")
            a, c = _agreement(teacher, chunk.get(LABEL_KEY), actions)
            agree, count = agree + a, count + c
            if explored:
                executed += _agreement(teacher, chunk.get("action"), actions)[0]
    policy.train(was_training)
    out = _fidelity(teacher, agree, count, prefix="dataset_")
    if explored:  # what the paper measures: agreement with the action the exploring teacher took
        out.update(_fidelity(teacher, executed, count, prefix="dataset_executed_"))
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
        ...                    episodes=30, teacher=teacher, dataset=dataset)
        >>> results["student"]["fidelity"]["accuracy"]  # doctest: +SKIP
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
        base = results["teacher"]["return_mean"]
        for name, res in results.items():
            if name != "teacher":
                res["return_ratio"] = res["return_mean"] / base if base else None
    return results
