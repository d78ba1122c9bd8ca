"""Teachers: the bundled demo agent, ``train-teacher`` checkpoints and third-party loaders,
all resolved by :func:`load_named_teacher` to a wrapped teacher and its env factory."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.envs import make_env
from torchrl_protopool.modules.teacher import OutOfBounds, Teacher, wrap_teacher
from torchrl_protopool.teachers.cleanrl import from_cleanrl
from torchrl_protopool.teachers.pong import load_pong_dqn
from torchrl_protopool.teachers.ppo import (
    PPOConfig,
    build_ppo_actor,
    carracing_config,
    load_ppo_teacher,
    ppo_teacher_encoder,
    train_ppo_teacher,
)
from torchrl_protopool.teachers.sb3 import from_sb3
from torchrl_protopool.teachers.third_party import load_lunarlander_ac, load_lunarlander_td3

__all__ = [
    "BUNDLED_TEACHERS",
    "CLEANRL_PREFIX",
    "DEMO_TEACHER_ENV",
    "SB3_PREFIX",
    "TEACHERS_DIR_ENV",
    "TEACHER_LOADERS",
    "WEIGHT_FILES",
    "PPOConfig",
    "build_ppo_actor",
    "carracing_config",
    "default_weights",
    "demo_teacher_path",
    "from_cleanrl",
    "from_sb3",
    "load_demo_teacher",
    "load_named_teacher",
    "load_ppo_teacher",
    "parse_checkpoint_spec",
    "train_ppo_teacher",
]

DEMO_TEACHER_ENV = "LunarLander-v3"
#: the environment variable naming a folder that holds the third-party teachers' weights
TEACHERS_DIR_ENV = "PROTOPOOL_TEACHERS_DIR"
#: each third-party teacher's weights file, relative to the folder of :data:`TEACHERS_DIR_ENV`
WEIGHT_FILES: dict[str, str] = {
    "lunarlander-ac": "lunarlander_ac/LunarLander_TWO.pth",
    "lunarlander-td3": "lunarlandercont_td3/TD3_LunarLanderContinuous-v2_0_solved_actor.pth",
    "pong-dqn": "pong_dqn/pong-cnn-900.pkl",
}
#: third-party teachers by name: ``loader(weights_path, out_of_bounds="clip") -> (Teacher, env_factory)``
TEACHER_LOADERS: dict[str, Callable[..., tuple[Teacher, Callable[..., EnvBase]]]] = {
    "lunarlander-ac": load_lunarlander_ac,
    "lunarlander-td3": load_lunarlander_td3,
    "pong-dqn": load_pong_dqn,
}
#: ``train-teacher`` checkpoints shipped in ``teachers/assets``, by name
BUNDLED_TEACHERS = {
    "demo": "lunarlander_ppo.pt",
    "carracing-ppo": "carracing_ppo.pt",
    # MuJoCo HalfCheetah-v5 (6-d actions, needs gymnasium[mujoco]): halfcheetah_config(), seed 0
    # (its return: the benchmarks page)
    "halfcheetah-ppo": "halfcheetah_ppo.pt",
}


def bundled_teacher_path(name: str) -> Path:
    """The shipped ``train-teacher`` checkpoint of :data:`BUNDLED_TEACHERS` ``name``."""
    return Path(str(resources.files("torchrl_protopool.teachers") / "assets" / BUNDLED_TEACHERS[name]))


def demo_teacher_path() -> Path:
    """The bundled LunarLander-v3 PPO teacher (trained by ``protopool train-teacher``)."""
    return bundled_teacher_path("demo")


def load_demo_teacher(env: EnvBase | None = None) -> ProbabilisticActor:
    """The bundled teacher as a TorchRL ``ProbabilisticActor`` for ``LunarLander-v3``."""
    return load_ppo_teacher(demo_teacher_path(), env)


def default_weights(name: str) -> Path | None:
    """Where third-party teacher ``name``'s weights lie under ``$PROTOPOOL_TEACHERS_DIR``
    (:data:`WEIGHT_FILES`), or ``None`` when the variable is unset; the file may be absent.

    Examples:
        >>> import os
        >>> from unittest import mock
        >>> from torchrl_protopool.teachers import default_weights
        >>> with mock.patch.dict(os.environ, {"PROTOPOOL_TEACHERS_DIR": "/data/teachers"}):
        ...     print(default_weights("pong-dqn").as_posix())
        /data/teachers/pong_dqn/pong-cnn-900.pkl
    """
    if name not in WEIGHT_FILES:
        raise ValueError(f"no third-party teacher named {name!r}: one of {sorted(WEIGHT_FILES)}.")
    root = os.environ.get(TEACHERS_DIR_ENV)
    return Path(root).expanduser() / WEIGHT_FILES[name] if root else None


def _third_party_weights(name: str, weights: str | Path | None) -> Path:
    """The weights file of third-party teacher ``name``: ``weights``, else its default."""
    path = Path(weights) if weights is not None else default_weights(name)
    if path is not None and path.is_file():
        return path
    if path is None:
        where = f"no weights were given and {TEACHERS_DIR_ENV} is unset"
    else:
        where = f"{path}{f' (from {TEACHERS_DIR_ENV})' if weights is None else ''} does not exist"
    raise FileNotFoundError(
        f"cannot load the {name!r} teacher: {where}. Its weights ({Path(WEIGHT_FILES[name]).name}) are not shipped: "
        f"pass their path as weights (--weights PATH), or set {TEACHERS_DIR_ENV} to a folder holding "
        f"{WEIGHT_FILES[name]}."
    )


#: how a teacher spec names a Stable-Baselines3 agent: ``sb3:ENV_ID:PATH``
SB3_PREFIX = "sb3:"
#: how a teacher spec names a CleanRL checkpoint: ``cleanrl:ENV_ID:PATH``
CLEANRL_PREFIX = "cleanrl:"
#: each ``PREFIX:ENV_ID:PATH`` spec's agent and an example file, for the parser's message
_SPEC_KINDS = {SB3_PREFIX: ("an SB3", "dqn.zip"), CLEANRL_PREFIX: ("a CleanRL", "dqn.cleanrl_model")}


def parse_checkpoint_spec(spec: str, prefix: str = SB3_PREFIX) -> tuple[str, str]:
    """``(env id, path)`` of an ``sb3:ENV_ID:PATH`` teacher spec, or of the same spec under
    another ``prefix`` (:data:`CLEANRL_PREFIX`).

    Examples:
        >>> parse_checkpoint_spec("sb3:CartPole-v1:runs/dqn.zip")
        ('CartPole-v1', 'runs/dqn.zip')
        >>> parse_checkpoint_spec("cleanrl:CartPole-v1:runs/dqn.cleanrl_model", CLEANRL_PREFIX)
        ('CartPole-v1', 'runs/dqn.cleanrl_model')
    """
    env_id, sep, path = spec.removeprefix(prefix).partition(":")
    if not spec.startswith(prefix) or not sep or not env_id or not path:
        agent, example = _SPEC_KINDS[prefix]
        raise ValueError(
            f"{agent} teacher is named {prefix}ENV_ID:PATH (e.g. {prefix}CartPole-v1:{example}), got {spec!r}."
        )
    return env_id, path


def _sb3_teacher(
    spec: str, vec_normalize: str | Path | None, out_of_bounds: OutOfBounds
) -> tuple[Teacher, Callable[..., EnvBase]]:
    env_id, path = parse_checkpoint_spec(spec)
    env_factory = functools.partial(make_env, env_id)
    return from_sb3(path, env_factory(), vec_normalize=vec_normalize, out_of_bounds=out_of_bounds), env_factory


def _cleanrl_teacher(
    spec: str, weights: str | Path | None, out_of_bounds: OutOfBounds
) -> tuple[Teacher, Callable[..., EnvBase]]:
    if weights is not None:  # the checkpoint is the spec's PATH: a second file would be ignored
        raise ValueError(f"a {CLEANRL_PREFIX} teacher takes no weights (--weights): its checkpoint is the spec's PATH.")
    env_id, path = parse_checkpoint_spec(spec, CLEANRL_PREFIX)
    env_factory = functools.partial(make_env, env_id)
    return from_cleanrl(path, env_factory(), out_of_bounds=out_of_bounds), env_factory


def _known_names() -> str:
    return ", ".join(sorted([*TEACHER_LOADERS, *BUNDLED_TEACHERS]))


def load_named_teacher(
    spec: str | Path, weights: str | Path | None = None, *, out_of_bounds: OutOfBounds = "clip"
) -> tuple[Teacher, Callable[..., EnvBase]]:
    """Resolve a teacher by name: a third-party loader name (``lunarlander-ac``,
    ``lunarlander-td3``, ``pong-dqn``; ``weights`` defaults to :func:`default_weights`, under
    ``$PROTOPOOL_TEACHERS_DIR``), a project-trained one (``demo``, ``carracing-ppo``, ``halfcheetah-ppo``:
    :data:`BUNDLED_TEACHERS`, or the ``train-teacher`` checkpoint ``weights``), the path
    of a ``train-teacher`` checkpoint (``teacher.pt``), a Stable-Baselines3 agent,
    ``sb3:ENV_ID:PATH`` (its ``.zip``, on the gymnasium env ``ENV_ID``; ``weights``: its
    ``VecNormalize`` statistics, if any; see :func:`~torchrl_protopool.teachers.sb3.from_sb3`),
    or a CleanRL checkpoint, ``cleanrl:ENV_ID:PATH`` (its ``.cleanrl_model``; no ``weights``;
    see :func:`~torchrl_protopool.teachers.cleanrl.from_cleanrl`).

    Returns the wrapped teacher and a factory of its env (keyword arguments such as
    ``from_pixels=True`` or CarRacing's ``protocol="paper"`` go to the env). ``out_of_bounds``
    is :func:`~torchrl_protopool.wrap_teacher`'s: what a continuous actor whose actions leave
    the env's box gets (``"clip"``: distilled as the env executes it; ``"error"``: refused).

    Raises:
        FileNotFoundError: a teacher's weights are neither given nor found.
        ValueError: ``spec`` is neither a known name nor an existing file.
    """
    name = str(spec)
    if name.startswith(SB3_PREFIX):
        return _sb3_teacher(name, weights, out_of_bounds)
    if name.startswith(CLEANRL_PREFIX):
        return _cleanrl_teacher(name, weights, out_of_bounds)
    if name in TEACHER_LOADERS:
        return TEACHER_LOADERS[name](_third_party_weights(name, weights), out_of_bounds=out_of_bounds)
    if name in BUNDLED_TEACHERS:
        path = Path(weights) if weights is not None else bundled_teacher_path(name)
        if not path.exists():
            raise FileNotFoundError(
                f"{path} does not exist: pass the teacher.pt that `protopool train-teacher ... --out DIR` wrote "
                f"(DIR/teacher.pt) as the weights (--weights), or leave them out for the shipped {name!r} teacher."
            )
    elif Path(name).is_file():
        path = Path(name)
    else:
        raise ValueError(
            f"unknown teacher {name!r}, and no file of that name exists: use one of {_known_names()}, the path "
            "of a teacher.pt written by `protopool train-teacher`, sb3:ENV_ID:PATH for a Stable-Baselines3 .zip, or "
            "cleanrl:ENV_ID:PATH for a CleanRL .cleanrl_model."
        )
    cfg = PPOConfig(**load_checkpoint(path, ("teacher", "ppo_trainer"), required=("actor",), what="PPO teacher").config)
    env_factory = functools.partial(make_env, cfg.env_name, **cfg.env_kwargs())
    env = env_factory()
    actor = load_ppo_teacher(path, env)
    return wrap_teacher(actor, ppo_teacher_encoder(actor, cfg), env=env, out_of_bounds=out_of_bounds), env_factory
