"""Envs stepping together for a collection, in this process, beginning only the episodes it keeps.

:func:`batched_env` makes ``n`` of a factory's envs with batch size ``[n]``: gymnasium's
``SyncVectorEnv`` under TorchRL's ``GymWrapper`` where :func:`gym_vector_env` can rebuild the
factory's env from its spec, each sub-env :class:`Budgeted` by one shared
:class:`EpisodeBudget` (together they begin exactly the episodes kept, then idle), else
TorchRL's ``SerialEnv``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import gymnasium
from torchrl.envs import EnvBase, GymEnv, GymWrapper, SerialEnv, TransformedEnv

__all__ = ["Budgeted", "EpisodeBudget", "batched_env", "gym_vector_env"]


class EpisodeBudget:
    """The episodes the envs of one vector env may still begin, shared by their
    :class:`Budgeted` wrappers, and the envs that may begin no more (idle).

    Args:
        episodes: the episodes the collection keeps.
    """

    def __init__(self, episodes: int) -> None:
        self.left = episodes
        self.idle: set[int] = set()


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
    def make(cls, spec: gymnasium.envs.registration.EnvSpec, budget: EpisodeBudget, index: int) -> Budgeted:
        return cls(gymnasium.make(spec), budget, index)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple:
        if not self.running:
            if self.budget.left == 0:
                self.budget.idle.add(self.index)
                return self.obs, {}
            self.budget.left -= 1
            self.running = True
        self.obs, info = self.env.reset(seed=seed, options=options)
        return self.obs, info

    def step(self, action: object) -> tuple:
        if self.index in self.budget.idle:
            return self.obs, 0.0, False, False, {}
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.running = not (terminated or truncated)
        return self.obs, reward, terminated, truncated, info


def batched_env(factory: Callable[[], EnvBase], probe: EnvBase, n: int, budget: EpisodeBudget) -> EnvBase:
    """``n`` of the factory's envs stepping together in this process (batch size ``[n]``):
    gymnasium's ``SyncVectorEnv`` where :func:`gym_vector_env` can build it (its envs
    begin no more episodes than ``budget`` allows), else TorchRL's ``SerialEnv`` (every env
    kind; each sub-env keeps its TorchRL wrapper's per-step cost, so it gains less; it has
    no budget: its envs play on until the collection stops)."""
    vector = gym_vector_env(probe, n, budget)
    probe.close()  # only looked at
    return vector if vector is not None else SerialEnv(n, factory)


def gym_vector_env(probe: EnvBase, n: int, budget: EpisodeBudget) -> EnvBase | None:
    """``n`` copies of the probe's gymnasium env in one in-process ``SyncVectorEnv``, under a
    TorchRL ``GymWrapper`` and a copy of the probe's transforms, each copy
    :class:`Budgeted` by ``budget``. ``None`` where the copies might differ from the probe: the env is
    not a plain ``GymEnv``/``GymWrapper`` of a gymnasium env, repeats actions in the
    wrapper, holds a gym wrapper that ``gymnasium.make(spec)`` cannot rebuild or would drop,
    or the vector env's specs differ."""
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
    if not same_wrappers:
        return None
    # DISABLED: TorchRL resets the envs that ended, as it does its own batched envs (NEXT_STEP it refuses)
    makers = [functools.partial(Budgeted.make, spec, budget, i) for i in range(n)]
    vector = gymnasium.vector.SyncVectorEnv(makers, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    env = GymWrapper(vector, categorical_action_encoding=base._categorical_action_encoding, device=base.device)
    if isinstance(probe, TransformedEnv):
        env = TransformedEnv(env, probe.transform.clone())
    per_env = (probe.output_spec.expand(n), probe.input_spec.expand(n))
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
