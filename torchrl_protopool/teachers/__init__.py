"""Teachers: the bundled demo agent and loaders for trained checkpoints."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from torchrl_protopool.teachers.ppo import PPOConfig, build_ppo_actor, load_ppo_teacher, train_ppo_teacher

__all__ = [
    "DEMO_TEACHER_ENV",
    "PPOConfig",
    "build_ppo_actor",
    "demo_teacher_path",
    "load_demo_teacher",
    "load_ppo_teacher",
    "load_teacher",
    "train_ppo_teacher",
]

DEMO_TEACHER_ENV = "LunarLander-v3"


def demo_teacher_path() -> Path:
    """The bundled LunarLander-v3 PPO teacher (trained by ``protopool train-teacher``)."""
    return Path(str(resources.files("torchrl_protopool.teachers") / "assets" / "lunarlander_ppo.pt"))


def load_demo_teacher(env: EnvBase | None = None) -> ProbabilisticActor:
    """The bundled teacher as a TorchRL ``ProbabilisticActor`` for ``LunarLander-v3``."""
    return load_ppo_teacher(demo_teacher_path(), env)


def load_teacher(spec: str | Path, env: EnvBase | None = None) -> ProbabilisticActor:
    """``"demo"`` for the bundled teacher, or the path of a ``train-teacher`` checkpoint."""
    return load_demo_teacher(env) if str(spec) == "demo" else load_ppo_teacher(spec, env)
