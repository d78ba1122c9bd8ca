"""Episodes of a policy on batched envs, optionally labelled by the teacher as they are played.

This is collection (it drives a :class:`~torchrl.collectors.Collector`), used both by the
evaluation and by online distillation, which is why it sits with the data layer.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.data.vector_envs import DirectCollector, direct_collector, serial_seeded_env
from torchrl_protopool.envs import keep_num_threads, with_counters
from torchrl_protopool.modules.policy import check_action_spec, module_device
from torchrl_protopool.modules.teacher import Teacher, action_index
from torchrl_protopool.seeding import isolated_rng

__all__ = [
    "EpsilonRandomAction",
    "agreement",
    "fidelity_summary",
    "mean_se",
    "merge_episodes",
    "run_episodes",
    "run_seeded_episodes",
]

#: steps each env takes per batch of episodes
_BATCH_STEPS = 250


def mean_se(values: list[float]) -> tuple[float, float | None]:
    """Mean and standard error (sample std / sqrt(n)); the error is ``None`` for n < 2."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def merge_episodes(first: dict, more: dict) -> dict:
    """One :func:`run_episodes` result of two of the same policy: the returns in order, their
    mean and standard error, the episodes and steps summed, the fidelity on its own states
    weighted by their states (``first``'s other fidelity, on the teacher's dataset, kept)."""
    returns = first["returns"] + more["returns"]
    mean, se = mean_se(returns)
    out = first | {"returns": returns, "return_mean": mean, "return_se": se}
    out |= {k: first[k] + more[k] for k in ("episodes", "steps")}
    if "fidelity" in first:
        a, b = first["fidelity"], more["fidelity"]
        states = a["states"] + b["states"]
        own = {k: (a[k] * a["states"] + b[k] * b["states"]) / max(states, 1) for k in ("accuracy", "mse") if k in a}
        out["fidelity"] = a | own | {"states": states}
    return out


def agreement(discrete: bool, target: torch.Tensor, actions: torch.Tensor) -> tuple[float, int]:
    """Sum of per-state agreement (discrete: equal actions, one-hot, indices or logits;
    continuous: squared error averaged over action dimensions) and the number of states."""
    if discrete:
        return (action_index(target) == action_index(actions)).float().sum().item(), len(actions)
    return (target - actions).pow(2).mean(-1).sum().item(), len(actions)


def fidelity_summary(teacher: Teacher, total: float, count: int, prefix: str = "") -> dict[str, float]:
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
        action_key: NestedKey = keys.ACTION,
        greedy_key: NestedKey = keys.GREEDY_ACTION,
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
        random = self.spec.rand(batch).to(device=action.device, dtype=action.dtype)
        pick = (torch.rand(batch, device=action.device) < self.epsilon).reshape(*batch, *([1] * len(self.spec.shape)))
        tensordict.set(self.greedy_key, action)
        tensordict.set(self.action_key, torch.where(pick, random, action))
        return tensordict


@torch.no_grad()
def counted_env(env_factory: Callable[[], EnvBase]) -> EnvBase:
    """``env_factory()`` with the step counter and return sum the library reads, added where
    a user's env lacks them (:func:`~torchrl_protopool.envs.with_counters`)."""
    return with_counters(env_factory())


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
    device: torch.device | str | None = None,
) -> dict:
    """Run ``episodes`` complete episodes of ``policy`` on ``num_envs`` envs stepping together.

    Env ``i`` plays episodes ``i, i + num_envs, …``; the kept episodes are fixed in advance
    (not the first to end, which would favour short ones), so two policies evaluated with
    the same seed start from the same states. With ``teacher``, the teacher labels every
    state the policy visits in the kept episodes (fidelity on the policy's own states).
    ``epsilon`` > 0 replaces that fraction of the actions by random ones
    (:class:`EpsilonRandomAction`); fidelity is then measured on the policy's own choices.
    The envs run on the CPU and the policy on ``device`` (default: where its parameters
    are); the teacher labels on its own device. They step in gymnasium's ``SyncVectorEnv``
    where it can rebuild the factory's env, seeded as TorchRL's ``SerialEnv`` seeds its envs
    (:func:`~torchrl_protopool.data.vector_envs.serial_seeded_env`: the same episodes; each
    env idles once it played its episodes), else in that ``SerialEnv``.

    Returns:
        ``{"returns": [...], "return_mean", "return_se", "episodes", "steps"}`` plus
        ``"fidelity"`` when ``teacher`` is given.
    """
    n = min(num_envs, episodes)
    quotas = [len(range(i, episodes, n)) for i in range(n)]  # env i plays episodes i, i + n, …
    env = serial_seeded_env(functools.partial(counted_env, env_factory), seed, quotas)
    for spec in (teacher.action_spec if teacher is not None else None, getattr(policy, "action_spec", None)):
        if spec is not None:
            check_action_spec(spec, env.action_spec)
    was_training = getattr(policy, "training", False)
    policy.eval()
    acting = policy
    if epsilon > 0:
        spec = teacher.action_spec if teacher is not None else env.action_spec[0]
        acting = TensorDictSequential(policy, EpsilonRandomAction(spec, epsilon))
    tally = _EpisodeTally(n, episodes, teacher, keys.GREEDY_ACTION if epsilon > 0 else keys.ACTION)
    bar = tqdm(total=episodes, desc=desc, unit="ep", disable=not progress)
    device = device if device is not None else _policy_device(policy)
    with isolated_rng(seed):  # sampling policies and epsilon draw from it: the caller's stream stays
        collector = _episode_collector(env, acting, exploration_type, epsilon, device)
        for batch in collector:
            bar.n = tally.add(batch)
            bar.refresh()
            if tally.complete:
                break
    with keep_num_threads():
        collector.shutdown()
    bar.close()
    policy.train(was_training)
    return tally.summary()


def _episode_collector(
    env: EnvBase, policy: TensorDictModuleBase, exploration_type: ExplorationType, epsilon: float, device: torch.device
) -> Collector | DirectCollector:
    """What plays the episodes, in ``[n, T]`` batches: a
    :class:`~torchrl_protopool.data.vector_envs.DirectCollector` where it applies (deterministic
    acting without random actions: the same batches, faster), else TorchRL's ``Collector``."""
    if exploration_type is ExplorationType.DETERMINISTIC and epsilon == 0:
        direct = direct_collector(env, policy, _BATCH_STEPS, None, device)
        if direct is not None:
            return direct
    return Collector(
        env,
        policy,
        frames_per_batch=env.batch_size.numel() * _BATCH_STEPS,
        total_frames=-1,
        exploration_type=exploration_type,
        auto_register_policy_transforms=False,
        policy_device=device,
        env_device="cpu",
        storing_device="cpu",
    )


def _policy_device(policy: TensorDictModuleBase) -> torch.device:
    """Where ``policy`` runs: a student checks its head and encoder are together."""
    student_device = getattr(policy, "device", None)
    return student_device if isinstance(student_device, torch.device) else module_device(policy)


class _EpisodeTally:
    """Returns per env of the episodes fixed in advance (env ``i`` plays ``i, i + n, …``)
    and, with a teacher, its agreement with the policy's choices (under ``chosen_key``)
    on the states of those episodes."""

    def __init__(self, n: int, episodes: int, teacher: Teacher | None, chosen_key: NestedKey) -> None:
        self.n, self.episodes, self.teacher, self.chosen_key = n, episodes, teacher, chosen_key
        self.returns: list[list[float]] = [[] for _ in range(n)]
        self.agree, self.count, self.steps = 0.0, 0, 0
        self.env_id = torch.arange(n).unsqueeze(-1)

    @property
    def complete(self) -> bool:
        return all(len(r) * self.n + i >= self.episodes for i, r in enumerate(self.returns))

    def add(self, batch: TensorDictBase) -> int:
        """Take a [n, T] collector batch; returns the episodes ended so far."""
        done = batch["next", "done"][..., 0]
        before = torch.tensor([len(r) for r in self.returns]).unsqueeze(-1)
        episode = before + torch.cumsum(done.long(), -1) - done.long()
        kept = episode * self.n + self.env_id < self.episodes
        self.steps += int(kept.sum())
        if self.teacher is not None and kept.any():
            rows = batch[kept]
            labels = self.teacher.label(rows).get(self.teacher.teacher_action_key)  # rows: a copy (mask)
            a, c = agreement(self.teacher.discrete, labels, rows.get(self.chosen_key))
            self.agree, self.count = self.agree + a, self.count + c
        ends = batch["next", keys.EPISODE_REWARD][..., 0]
        for i in range(self.n):
            self.returns[i] += ends[i][done[i] & kept[i]].tolist()
        return sum(len(r) for r in self.returns)

    def summary(self) -> dict:
        n, per_env = self.n, math.ceil(self.episodes / self.n)
        ordered = [self.returns[i][j] for j in range(per_env) for i in range(n) if j * n + i < self.episodes]
        mean, se = mean_se(ordered)
        out = {"returns": ordered, "return_mean": mean, "return_se": se, "episodes": len(ordered), "steps": self.steps}
        if self.teacher is not None:
            out["fidelity"] = fidelity_summary(self.teacher, self.agree, self.count)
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
