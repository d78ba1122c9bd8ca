"""Envs stepping together in this process: for a collection, beginning only the episodes it
keeps, and for an evaluation, seeded as TorchRL's ``SerialEnv`` seeds its envs.

:func:`batched_env` makes ``n`` of a factory's envs with batch size ``[n]``: gymnasium's
``SyncVectorEnv`` under TorchRL's ``GymWrapper`` where :func:`gym_vector_env` can rebuild the
factory's env from its spec, each sub-env :class:`Budgeted` by one shared
:class:`EpisodeBudget` (together they begin exactly the episodes kept, then idle), else
TorchRL's ``SerialEnv``. :func:`serial_seeded_env` makes them for an evaluation, which plays
SerialEnv's episodes, each env its own quota (:class:`EnvQuotas`). :class:`DirectCollector`
steps such a vector env's gymnasium envs directly, for the rows TorchRL's ``Collector`` would
give, without its per-step TensorDict work.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Iterator, Mapping

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl._utils import seed_generator
from torchrl.envs import (
    Compose,
    EnvBase,
    ExplorationType,
    GymEnv,
    GymWrapper,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)

from torchrl_protopool import keys
from torchrl_protopool.data.frames import PIXELS, GymShrinkPixels, framed
from torchrl_protopool.modules.greedy import greedy_actor

__all__ = [
    "Budgeted",
    "DirectCollector",
    "EnvQuotas",
    "EpisodeBudget",
    "batched_env",
    "direct_collector",
    "gym_vector_env",
    "serial_seeded_env",
    "serial_seeds",
]

#: the reward and end-of-episode keys of TorchRL's gym wrappers
_REWARD, _DONE = "reward", "done"
#: the counters a :class:`DirectCollector` advances
_COUNTERS = (keys.STEP_COUNT, keys.EPISODE_REWARD)


class EpisodeBudget:
    """The episodes the envs of one vector env may still begin, shared by their
    :class:`Budgeted` wrappers, and the envs that may begin no more (idle).

    Args:
        episodes: the episodes the collection keeps.
    """

    def __init__(self, episodes: int) -> None:
        self.left = episodes
        self.idle: set[int] = set()

    def begin(self, index: int) -> bool:
        """Whether env ``index`` may begin an episode (counted if so); if not, it turns idle."""
        if self.left == 0:
            self.idle.add(index)
            return False
        self.left -= 1
        return True


class EnvQuotas(EpisodeBudget):
    """An :class:`EpisodeBudget` of each env's own episodes: an evaluation's env ``i`` plays
    ``quotas[i]`` of them, fixed in advance, then idles rather than play episodes not kept.

    Args:
        quotas: the episodes of each env.
    """

    def __init__(self, quotas: list[int]) -> None:
        super().__init__(sum(quotas))
        self.quotas = list(quotas)

    def begin(self, index: int) -> bool:
        if self.quotas[index] == 0:
            self.idle.add(index)
            return False
        self.quotas[index] -= 1
        self.left -= 1
        return True


class Budgeted(gymnasium.Wrapper):
    """Sub-env ``index`` of a vector env that plays exactly the ``budget``'s episodes: a reset
    after its episode ended begins a new one while the budget lasts; otherwise the env turns
    idle, and its steps neither step nor render it, return its last observation and never
    end. Every episode begun then ends and is kept: none is played (and rendered) only to be
    dropped, and long episodes are not under-represented, as they are when the episodes kept
    are the first to end (those still running when the last kept one ends are the longer ones).
    A reset before the episode took a step (TorchRL seeds, then the collector resets) begins
    none."""

    def __init__(self, env: gymnasium.Env, budget: EpisodeBudget, index: int) -> None:
        super().__init__(env)
        self.budget, self.index = budget, index
        self.running = False  # an episode begun that has not ended
        self.obs = None

    @classmethod
    def make(
        cls,
        spec: gymnasium.envs.registration.EnvSpec,
        budget: EpisodeBudget,
        index: int,
        frame_size: tuple[int, int] | None = None,
    ) -> Budgeted:
        """The env of ``spec``, storing small frames with ``frame_size`` (:class:`GymShrinkPixels`)."""
        env = gymnasium.make(spec)
        return cls(env if frame_size is None else GymShrinkPixels(env, frame_size), budget, index)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple:
        if not self.running:
            if not self.budget.begin(self.index):
                return self.obs, {}
            self.running = True
        self.obs, info = self.env.reset(seed=seed, options=options)
        return self.obs, info

    def step(self, action: object) -> tuple:
        if self.index in self.budget.idle:
            return self.obs, 0.0, False, False, {}
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.running = not (terminated or truncated)
        return self.obs, reward, terminated, truncated, info


def batched_env(
    factory: Callable[[], EnvBase],
    probe: EnvBase,
    n: int,
    budget: EpisodeBudget,
    frame_size: tuple[int, int] | None = None,
) -> EnvBase:
    """``n`` of the factory's envs stepping together in this process (batch size ``[n]``),
    storing small frames with ``frame_size``: gymnasium's ``SyncVectorEnv`` where
    :func:`gym_vector_env` can build it (its envs begin no more episodes than ``budget``
    allows), else TorchRL's ``SerialEnv`` (every env kind; each sub-env keeps its TorchRL
    wrapper's per-step cost, so it gains less; it has no budget: its envs play on until the
    collection stops) with :class:`~torchrl_protopool.data.frames.ShrinkPixels` around it."""
    vector = gym_vector_env(probe, n, budget, frame_size)
    probe.close()  # only looked at
    return vector if vector is not None else framed(SerialEnv(n, factory), frame_size)


def gym_vector_env(
    probe: EnvBase, n: int, budget: EpisodeBudget, frame_size: tuple[int, int] | None = None
) -> EnvBase | None:
    """``n`` copies of the probe's gymnasium env in one in-process ``SyncVectorEnv``, under a
    TorchRL ``GymWrapper`` and a copy of the probe's transforms, each copy :class:`Budgeted`
    by ``budget``; with ``frame_size``, each shrinks its rendered pixels to the stored frame
    (:class:`~torchrl_protopool.data.frames.GymShrinkPixels`: the specs of ``framed(probe)``).
    ``None`` where the copies might differ from the probe: the env is not a plain
    ``GymEnv``/``GymWrapper`` of a gymnasium env, repeats actions in the wrapper, holds a gym
    wrapper that ``gymnasium.make(spec)`` cannot rebuild or would drop, renders its pixels
    elsewhere than in a dict observation, or the vector env's specs differ."""
    base = probe.base_env if isinstance(probe, TransformedEnv) else probe
    if type(base) not in (GymEnv, GymWrapper) or base.wrapper_frame_skip != 1:
        return None
    # GymWrapper keeps its gymnasium env and action encoding private, with no public accessor
    # (pinned by tests/test_dataset_storage.py::test_the_private_fields_of_torchrl_gym_wrapper_that_collection_reads)
    made = base._env
    if not isinstance(made, gymnasium.Env) or made.spec is None:
        return None
    spec = made.spec
    try:
        remade = gymnasium.make(spec)
    except (ValueError, TypeError, gymnasium.error.Error):  # e.g. a wrapper without its constructor arguments
        return None
    same_wrappers = _wrapper_types(remade) == _wrapper_types(made)
    remade.close()
    rendered = isinstance(made.observation_space, gymnasium.spaces.Dict) and PIXELS in made.observation_space.spaces
    if not same_wrappers or (frame_size is not None and not rendered):
        return None
    # DISABLED: TorchRL resets the envs that ended, as it does its own batched envs (NEXT_STEP it refuses)
    makers = [functools.partial(Budgeted.make, spec, budget, i, frame_size) for i in range(n)]
    vector = gymnasium.vector.SyncVectorEnv(makers, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    env = GymWrapper(vector, categorical_action_encoding=base._categorical_action_encoding, device=base.device)
    if isinstance(probe, TransformedEnv):
        env = TransformedEnv(env, probe.transform.clone())
    expected = framed(probe, frame_size)
    per_env = (expected.output_spec.expand(n), expected.input_spec.expand(n))
    if (env.output_spec, env.input_spec) != per_env:
        env.close()
        return None
    return env


def _wrapper_types(env: gymnasium.Env) -> list[type]:
    """The classes of a gymnasium env's wrappers, outermost first, and of the env."""
    types = [type(env)]
    while isinstance(env, gymnasium.Wrapper):
        env = env.env
        types.append(type(env))
    return types


def serial_seeds(seed: int, n: int) -> list[int]:
    """The seeds TorchRL's ``SerialEnv.set_seed(seed)`` gives its ``n`` envs: ``seed``, then
    each the next of TorchRL's seed chain after the one before."""
    seeds = [seed]
    while len(seeds) < n:
        seeds.append(seed_generator(seeds[-1]))
    return seeds


def serial_seeded_env(factory: Callable[[], EnvBase], seed: int, quotas: list[int]) -> EnvBase:
    """``len(quotas)`` of the factory's envs stepping together, seeded as
    ``SerialEnv(n, factory).set_seed(seed)`` seeds them, so that they play that SerialEnv's
    episodes: gymnasium's ``SyncVectorEnv`` where :func:`gym_vector_env` can build it, each
    sub-env reset with its :func:`serial_seeds` seed (as each ``GymEnv.set_seed`` resets its
    env) and idle once it played its quota of episodes (:class:`EnvQuotas`), else the
    ``SerialEnv`` itself (whose envs play on)."""
    n = len(quotas)
    probe = factory()
    vector = gym_vector_env(probe, n, EnvQuotas(quotas))
    probe.close()  # only looked at
    if vector is None:
        serial = SerialEnv(n, factory)
        serial.set_seed(seed)
        return serial
    vector.reset(seed=serial_seeds(seed, n))
    return vector


def direct_collector(
    env: EnvBase, policy: TensorDictModuleBase, steps: int, batches: int | None, device: torch.device
) -> DirectCollector | None:
    """A :class:`DirectCollector` of ``policy`` on ``env``, or ``None`` where its rows might
    differ from TorchRL's ``Collector``'s: ``env`` is not a :func:`gym_vector_env` whose only
    transforms are the counters every env of the library carries, its wrapper reads infos or
    renames the action or reward, or ``policy`` reads more than the observations."""
    is_counted = isinstance(env, TransformedEnv) and type(env.base_env) is GymWrapper
    if not is_counted or not _counters_only(env):
        return None
    wrapper = env.base_env
    vector = wrapper._env
    ours = isinstance(vector, gymnasium.vector.SyncVectorEnv) and all(type(e) is Budgeted for e in vector.envs)
    if not ours or wrapper.info_dict_reader:
        return None
    if wrapper.action_keys != [keys.ACTION] or wrapper.reward_keys != [_REWARD]:
        return None
    if not set(policy.in_keys) <= set(wrapper.observation_spec.keys(True, True)):
        return None
    return DirectCollector(env, policy, steps, batches, device)


def _counters_only(env: TransformedEnv) -> bool:
    """Whether ``env``'s transforms are exactly those :func:`~torchrl_protopool.envs.with_counters`
    adds: a ``StepCounter`` without a step limit, then a ``RewardSum``, on the default keys."""
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if [type(t) for t in transforms] != [StepCounter, RewardSum]:
        return False
    counter, rewards = transforms
    return (
        counter.max_steps is None
        and counter.step_count_keys == [keys.STEP_COUNT]
        and rewards.in_keys == [_REWARD]
        and rewards.out_keys == [keys.EPISODE_REWARD]
    )


class DirectCollector:
    """The ``[n, T]`` batches TorchRL's ``Collector`` gives of a deterministic ``policy`` on
    ``env``, made by stepping the gymnasium envs of the ``SyncVectorEnv`` under it directly
    (:class:`_SubEnvs`: idle envs are not called): the same rows for what a collection or an
    evaluation reads, without the Collector's and the env's per-step TensorDict work. Build it
    with :func:`direct_collector`, which checks that it applies.

    Each row holds the observations, the step count, the action, and the next reward, end of
    episode and return (the policy's other outputs are not kept). The actions, observations
    and rewards are converted as the env's ``GymWrapper`` converts them; the step count and the
    return advance as the env's ``StepCounter`` and ``RewardSum`` advance them (in numpy, one
    batch made into tensors at once), and the envs whose episode ended are reset as TorchRL
    resets them (``reset_mask``). A greedy teacher or a student that reads one observation acts
    on its tensor, with no TensorDict per step (:meth:`_fast_action`). The first batch starts
    from a reset of ``env``, as the Collector's does.

    Args:
        env: a :func:`gym_vector_env`, seeded.
        policy: runs under ``ExplorationType.DETERMINISTIC`` and draws no random numbers
            (the Collector would run it once more, on its first reset, before the first step).
        steps: steps per batch.
        batches: batches to give (``None``: as many as the caller takes).
        device: where the policy runs; the rows are kept on the CPU.
    """

    def __init__(
        self, env: TransformedEnv, policy: TensorDictModuleBase, steps: int, batches: int | None, device: torch.device
    ) -> None:
        self.env, self.policy, self.steps, self.batches, self.device = env, policy, steps, batches, torch.device(device)
        self.wrapper: GymWrapper = env.base_env
        self.envs = _SubEnvs(self.wrapper._env)  # GymWrapper's private field, as above
        self.reads = _GymReads(self.wrapper)
        # the policy's action with less work per call, trusted once it gave the policy's own on a first batch
        self.fast, self.fast_checked = self._fast_action(), False

    def __iter__(self) -> Iterator[TensorDictBase]:
        state = self._reset()
        for _ in range(self.batches) if self.batches is not None else itertools.count():
            rows, state = self._steps(state)
            yield self._batch(rows)

    @torch.no_grad()
    def _reset(self) -> tuple[dict, np.ndarray, np.ndarray]:
        """Reset every env (as ``env.reset()`` resets them): the observations, step counts and
        returns so far."""
        counters = (self.env.full_observation_spec[key].zero().numpy() for key in _COUNTERS)
        return self.reads.obs(self.envs.reset()), *counters

    @torch.no_grad()
    def _steps(self, state: tuple) -> tuple[list[tuple], tuple]:
        """A batch's steps from ``state``: their rows, and the state after them (the grad mode
        and exploration type are set here, never across a ``yield``)."""
        rows: list[tuple] = []
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(self.steps):
                state = self._step(*state, rows)
        return rows, state

    def _step(
        self, observed: dict, count: np.ndarray, total: np.ndarray, rows: list[tuple]
    ) -> tuple[dict, np.ndarray, np.ndarray]:
        """One step of every env: its row appended to ``rows``; the next observations, step
        counts and returns so far (the counters in numpy: a torch op per small tensor costs
        more than the env's step)."""
        action = self._act(observed).to("cpu")
        obs, reward, terminated, truncated = self.envs.step(self.reads.action(action))
        reward = self.reads.reward(reward)
        done = (terminated | truncated)[:, None]
        total = total + reward  # in the return's dtype, as RewardSum adds
        rows.append((observed, count, action, reward, done, total))
        count = count + 1
        if done.any():
            obs = self.envs.reset(done[:, 0])
            count, total = np.where(done, 0, count), np.where(done, total.dtype.type(0), total)
        return self.reads.obs(obs), count, total

    def _act(self, observed: dict) -> torch.Tensor:
        """The policy's action on ``observed`` (through its fast form where it has one)."""
        if self.fast is not None and self.fast_checked:
            return self.fast(observed)
        action = self.policy(self._tensordict(observed)).get(keys.ACTION)
        if self.fast is not None:
            fast = self.fast(observed)
            same = fast.dtype == action.dtype and torch.equal(fast, action)
            self.fast, self.fast_checked = (self.fast if same else None), True
        return action

    def _fast_action(self) -> Callable[[dict], torch.Tensor] | None:
        """The policy's deterministic action from a row's observations with less work per call:
        a discrete actor's greedy form (:func:`~torchrl_protopool.modules.greedy.greedy_actor`),
        on the observation's tensor where it is one plain module of one observation, or a
        student's :meth:`~torchrl_protopool.modules.policy.StudentPolicy.plain_action`; ``None``
        for any other policy."""
        greedy, device = greedy_actor(self.policy), self.device
        if greedy is not None and greedy.plain is not None and greedy.in_keys[0] in self.reads.keys:
            key = greedy.in_keys[0]
            return lambda observed: greedy.pick(greedy.plain(observed[key].to(device)))
        if greedy is not None:
            return lambda observed: greedy(self._tensordict(observed)).get(keys.ACTION)
        plain = getattr(self.policy, "plain_action", lambda: None)()  # a student's
        if plain is not None and plain[0] in self.reads.keys:
            key, act = plain
            return lambda observed: act(observed[key].to(device))
        return None

    def _tensordict(self, observed: dict) -> TensorDictBase:
        """A fresh TensorDict of a row's observations, on the policy's device (the policy writes on it)."""
        return TensorDict(observed, [len(self.envs.envs)], device=self.device)

    def _batch(self, rows: list[tuple]) -> TensorDictBase:
        """``[n, T]`` rows from T steps' ``(observations, step count, action, reward, done, return)``."""
        observed, count, action, reward, done, total = zip(*rows, strict=True)
        stacked = {key: torch.stack([o[key] for o in observed], 1) for key in observed[0]}
        batch = TensorDict(stacked, (len(count[0]), len(rows)))
        batch.update({keys.STEP_COUNT: _stacked(count), keys.ACTION: torch.stack(action, 1)})
        after = {_REWARD: _stacked(reward), _DONE: _stacked(done), keys.EPISODE_REWARD: _stacked(total)}
        return batch.set("next", TensorDict(after, batch.batch_size))

    def shutdown(self) -> None:
        """Close the env (as the Collector's ``shutdown`` does)."""
        self.env.close()


class _SubEnvs:
    """What a ``SyncVectorEnv`` of :class:`Budgeted` envs (autoreset disabled) gives when it
    steps or resets them, stepping only the envs not idle: an idle env's step repeats its last
    observation, with no reward and no end, so it is not called. No infos are gathered (a
    :class:`DirectCollector` reads none)."""

    def __init__(self, vector: gymnasium.vector.SyncVectorEnv) -> None:
        self.envs, self.space, n = vector.envs, vector.single_observation_space, vector.num_envs
        self.budget: EpisodeBudget = self.envs[0].budget  # shared by every env's Budgeted wrapper
        self.obs: list = [None] * n
        self.rewards, self.terminated, self.truncated = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)

    def reset(self, mask: np.ndarray | None = None) -> np.ndarray | dict:
        """Reset every env, or those of ``mask``: the observations of all."""
        for i in range(len(self.envs)) if mask is None else np.flatnonzero(mask):
            self.obs[i], _ = self.envs[i].reset()
            self.rewards[i], self.terminated[i], self.truncated[i] = 0.0, False, False
        return self._stacked()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray | dict, np.ndarray, np.ndarray, np.ndarray]:
        """Step the envs not idle by their ``actions``: every env's observation, reward,
        termination and truncation."""
        idle = self.budget.idle
        for i, env in enumerate(self.envs):
            if i not in idle:
                self.obs[i], self.rewards[i], self.terminated[i], self.truncated[i], _ = env.step(actions[i])
        return self._stacked(), self.rewards.copy(), self.terminated.copy(), self.truncated.copy()

    def _stacked(self) -> np.ndarray | dict:
        return gymnasium.vector.utils.concatenate(
            self.space, self.obs, gymnasium.vector.utils.create_empty_array(self.space, len(self.obs))
        )


class _GymReads:
    """What the ``GymWrapper``'s ``read_action`` / ``read_reward`` / ``read_obs`` do to a vector
    env's arrays, with the specs looked up once (their per-call lookups cost more than the
    conversions); rewards stay numpy arrays, in the reward spec's dtype and shape. Observations
    that are not one array (a dict space) go through the wrapper."""

    def __init__(self, wrapper: GymWrapper) -> None:
        self.wrapper, self.action_spec, self.reward_spec = wrapper, wrapper.action_spec, wrapper.reward_spec
        self.reward_dtype = torch.empty((), dtype=self.reward_spec.dtype).numpy().dtype
        self.obs_key, self.obs_spec = next(iter(wrapper.observation_spec.items(True, True)))
        #: the observations of a row
        self.keys = list(wrapper.observation_spec.keys())

    def action(self, action: torch.Tensor) -> np.ndarray:
        return self.action_spec.to_numpy(action, safe=False)

    def reward(self, reward: np.ndarray) -> np.ndarray:
        return np.asarray(reward, dtype=self.reward_dtype).reshape(self.reward_spec.shape)

    def obs(self, obs: np.ndarray | dict) -> dict:
        if not isinstance(obs, Mapping):
            return {self.obs_key: self.obs_spec.encode(obs, ignore_device=True)}
        return dict(TensorDict(self.wrapper.read_obs(obs), self.wrapper.batch_size).items())


def _stacked(arrays: tuple[np.ndarray, ...]) -> torch.Tensor:
    """``[n, ...]`` arrays of T steps as one ``[n, T, ...]`` tensor."""
    return torch.from_numpy(np.stack(arrays, 1))
