"""Environment factories shared by teachers, datasets, students and evaluation.

Every factory returns a TorchRL env with a :class:`~torchrl.envs.transforms.RewardSum`
(``episode_reward``) and a :class:`~torchrl.envs.transforms.StepCounter` so that
collection and evaluation read episode returns and step indices the same way.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, TransformedEnv

from torchrl_protopool.envs.carracing import make_carracing
from torchrl_protopool.envs.counters import has_counters, keep_num_threads, with_counters
from torchrl_protopool.envs.rendering import RenderingError, opengl_failure, prepare_rendering

__all__ = [
    "ENV_FACTORIES",
    "RenderingError",
    "has_counters",
    "keep_num_threads",
    "make_carracing",
    "make_env",
    "make_lunarlander",
    "with_counters",
]


def make_lunarlander(continuous: bool = False, from_pixels: bool = False, **kwargs) -> TransformedEnv:
    """``LunarLander-v3`` (gymnasium 1.4, Box2D), discrete by default.

    Args:
        continuous: the continuous-action variant (2 actions in [-1, 1]).
        from_pixels: also return rendered frames under ``"pixels"``.
        **kwargs: forwarded to :class:`~torchrl.envs.GymEnv`.
    """
    env = GymEnv(
        "LunarLander-v3",
        continuous=continuous,
        from_pixels=from_pixels,
        pixels_only=False,
        **kwargs,
    )
    return with_counters(env)


ENV_FACTORIES: dict[str, Callable[..., EnvBase]] = {
    "CarRacing-v3": make_carracing,
    "LunarLander-v3": make_lunarlander,
    "LunarLanderContinuous-v3": lambda **kw: make_lunarlander(continuous=True, **kw),
}


def make_env(name: str, **kwargs) -> EnvBase:
    """Build a registered env by name, or any gymnasium id wrapped the same way.

    Float64 observations (MuJoCo's) are cast to float32, the dtype of every torch policy.
    With ``from_pixels=True`` the env keeps its state observation beside ``"pixels"``
    (``pixels_only=False`` unless given: a policy acts on the state while frames are drawn),
    and a MuJoCo env on a machine without a display renders with ``MUJOCO_GL=egl``
    (:func:`~torchrl_protopool.envs.rendering.headless_mujoco_gl`).

    Raises:
        RenderingError: the env cannot render here; the message says which ``MUJOCO_GL`` to set.
    """
    if name in ENV_FACTORIES:
        return ENV_FACTORIES[name](**kwargs)
    kwargs = prepare_rendering(name, kwargs)
    try:
        env = GymEnv(name, **kwargs)
    except Exception as err:
        failure = opengl_failure(name, err)
        if failure is None:
            raise
        raise failure from err
    if any(spec.dtype == torch.float64 for spec in env.observation_spec.values(True, True)):
        env = TransformedEnv(env, DoubleToFloat())
    return with_counters(env)
