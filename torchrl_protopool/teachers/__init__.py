"""Teachers: the bundled demo agent, ``train-teacher`` checkpoints and third-party loaders,
all resolved by :func:`load_named_teacher` to a wrapped teacher and its env factory."""

from __future__ import annotations

import functools
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.envs import make_env
from torchrl_protopool.modules.teacher import Teacher, wrap_teacher
from torchrl_protopool.teachers.pong import load_pong_dqn
from torchrl_protopool.teachers.ppo import (
    PPOConfig,
    build_ppo_actor,
    carracing_config,
    load_ppo_teacher,
    ppo_teacher_encoder,
    train_ppo_teacher,
)
from torchrl_protopool.teachers.third_party import load_lunarlander_ac, load_lunarlander_td3

__all__ = [
    "BUNDLED_TEACHERS",
    "DEFAULT_WEIGHTS",
    "DEMO_TEACHER_ENV",
    "TEACHER_LOADERS",
    "PPOConfig",
    "build_ppo_actor",
    "carracing_config",
    "demo_teacher_path",
    "load_demo_teacher",
    "load_named_teacher",
    "load_ppo_teacher",
    "train_ppo_teacher",
]

DEMO_TEACHER_ENV = "LunarLander-v3"
_SHARED = Path(__file__).resolve().parents[3] / "shared" / "teachers"
#: where the third-party weights lie in this project's layout (``../shared/teachers``)
DEFAULT_WEIGHTS = {
    "lunarlander-ac": _SHARED / "lunarlander_ac" / "LunarLander_TWO.pth",
    "lunarlander-td3": _SHARED / "lunarlandercont_td3" / "TD3_LunarLanderContinuous-v2_0_solved_actor.pth",
    "pong-dqn": _SHARED / "pong_dqn" / "pong-cnn-900.pkl",
}
#: third-party teachers by name: ``loader(weights_path) -> (Teacher, env_factory)``
TEACHER_LOADERS: dict[str, Callable[[str | Path], tuple[Teacher, Callable[..., EnvBase]]]] = {
    "lunarlander-ac": load_lunarlander_ac,
    "lunarlander-td3": load_lunarlander_td3,
    "pong-dqn": load_pong_dqn,
}
#: ``train-teacher`` checkpoints shipped in ``teachers/assets``, by name
BUNDLED_TEACHERS = {"demo": "lunarlander_ppo.pt", "carracing-ppo": "carracing_ppo.pt"}


def bundled_teacher_path(name: str) -> Path:
    """The shipped ``train-teacher`` checkpoint of :data:`BUNDLED_TEACHERS` ``name``."""
    return Path(str(resources.files("torchrl_protopool.teachers") / "assets" / BUNDLED_TEACHERS[name]))


def demo_teacher_path() -> Path:
    """The bundled LunarLander-v3 PPO teacher (trained by ``protopool train-teacher``)."""
    return bundled_teacher_path("demo")


def load_demo_teacher(env: EnvBase | None = None) -> ProbabilisticActor:
    """The bundled teacher as a TorchRL ``ProbabilisticActor`` for ``LunarLander-v3``."""
    return load_ppo_teacher(demo_teacher_path(), env)


def load_named_teacher(spec: str | Path, weights: str | Path | None = None) -> tuple[Teacher, Callable[..., EnvBase]]:
    """Resolve a teacher by name: a third-party loader name (``lunarlander-ac``,
    ``lunarlander-td3``, ``pong-dqn``; ``weights`` defaults to :data:`DEFAULT_WEIGHTS`), a
    project-trained one (``demo``, ``carracing-ppo``: :data:`BUNDLED_TEACHERS`, or the
    ``train-teacher`` checkpoint ``weights``), or the path of a ``train-teacher`` checkpoint.

    Returns the wrapped teacher and a factory of its env (keyword arguments such as
    ``from_pixels=True`` or CarRacing's ``protocol="paper"`` go to the env)."""
    name = str(spec)
    if name in TEACHER_LOADERS:
        return TEACHER_LOADERS[name](weights or DEFAULT_WEIGHTS[name])
    if name in BUNDLED_TEACHERS:
        path = Path(weights) if weights is not None else bundled_teacher_path(name)
        if not path.exists():
            raise FileNotFoundError(
                f"{path} does not exist: pass the teacher.pt that `protopool train-teacher ... --out DIR` wrote "
                f"(DIR/teacher.pt) as the weights (--weights), or leave them out for the shipped {name!r} teacher."
            )
    else:
        path = Path(name)
    cfg = PPOConfig(**load_checkpoint(path, ("teacher", "ppo_trainer"), required=("actor",), what="PPO teacher").config)
    env_factory = functools.partial(make_env, cfg.env_name, **cfg.env_kwargs())
    env = env_factory()
    actor = load_ppo_teacher(path, env)
    return wrap_teacher(actor, ppo_teacher_encoder(actor, cfg), env=env), env_factory
