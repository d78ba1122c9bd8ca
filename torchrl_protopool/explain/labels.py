"""Names of an env's actions and observation features, for figure labels: read from the
gymnasium env under a TorchRL env where it has them (MuJoCo actuators and joints, Atari's
action meanings, a few classic envs' documented features), else ``None``."""

from __future__ import annotations

from typing import Any

from torchrl.envs import EnvBase, TransformedEnv

__all__ = ["OBSERVATION_NAMES", "env_action_names", "env_observation_names", "gym_env"]

_LUNAR_OBS = [
    "x",
    "y",
    "x velocity",
    "y velocity",
    "angle",
    "angular velocity",
    "left leg contact",
    "right leg contact",
]
#: the documented observation features of classic gymnasium envs, by env id
OBSERVATION_NAMES: dict[str, list[str]] = {
    "LunarLander-v3": _LUNAR_OBS,
    "LunarLanderContinuous-v3": _LUNAR_OBS,
    "CartPole-v1": ["cart position", "cart velocity", "pole angle", "pole angular velocity"],
    "Pendulum-v1": ["cos θ", "sin θ", "angular velocity"],
    "Acrobot-v1": ["cos θ1", "sin θ1", "cos θ2", "sin θ2", "θ1 velocity", "θ2 velocity"],
    "MountainCar-v0": ["position", "velocity"],
    "MountainCarContinuous-v0": ["position", "velocity"],
}
#: MuJoCo joint types (mjtJoint: free, ball, slide, hinge) → suffixes of their qpos / qvel entries
_QPOS = {0: ["x", "y", "z", "qw", "qx", "qy", "qz"], 1: ["qw", "qx", "qy", "qz"], 2: [""], 3: [""]}
_QVEL = {0: ["vx", "vy", "vz", "wx", "wy", "wz"], 1: ["wx", "wy", "wz"], 2: ["vel"], 3: ["vel"]}


def gym_env(env: EnvBase) -> Any | None:
    """The gymnasium env (its wrapper) under a TorchRL ``GymEnv``, through its transforms; ``None``
    for an env of another kind."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    return getattr(base, "_env", None)


def _unwrapped(env: EnvBase) -> Any | None:
    inner = gym_env(env)
    return getattr(inner, "unwrapped", None)


def env_action_names(env: EnvBase, num_actions: int, discrete: bool) -> list[str] | None:
    """The env's names of its ``num_actions`` actions: Atari's action meanings (discrete), a
    MuJoCo model's actuator names (continuous, one per action dimension); ``None`` otherwise."""
    raw = _unwrapped(env)
    if discrete:
        meanings = getattr(raw, "get_action_meanings", None)
        names = list(meanings()) if callable(meanings) else None
    else:
        model = getattr(raw, "model", None)
        nu = getattr(model, "nu", None)
        names = [model.actuator(i).name or f"dim {i}" for i in range(nu)] if isinstance(nu, int) else None
    return names if names is not None and len(names) == num_actions else None


def _joint_entries(model: Any, table: dict[int, list[str]], address: Any, size: int) -> list[str]:
    """Per qpos (or qvel) entry of a MuJoCo model, ``<joint> <suffix>``."""
    names = [f"entry {i}" for i in range(size)]
    for j in range(model.njnt):
        joint = model.joint(j).name or f"joint {j}"
        for offset, suffix in enumerate(table[int(model.jnt_type[j])]):
            names[int(address[j]) + offset] = f"{joint} {suffix}".strip()
    return names


def _mujoco_names(raw: Any, dim: int) -> list[str] | None:
    """Gymnasium v5 MuJoCo observations, from ``observation_structure`` (skipped qpos, qpos,
    qvel, then blocks such as ``cinert`` named ``<block> i``); ``None`` when they do not add up."""
    structure, model = getattr(raw, "observation_structure", None), getattr(raw, "model", None)
    if not isinstance(structure, dict) or model is None:
        return None
    skipped = structure.get("skipped_qpos", 0)
    qpos = _joint_entries(model, _QPOS, model.jnt_qposadr, model.nq)
    qvel = _joint_entries(model, _QVEL, model.jnt_dofadr, model.nv)
    names = qpos[skipped : skipped + structure.get("qpos", 0)] + qvel[: structure.get("qvel", 0)]
    for block, size in structure.items():
        if block not in ("skipped_qpos", "qpos", "qvel"):
            names += [f"{block} {i}" for i in range(size)]
    return names if len(names) == dim else None


def env_observation_names(env: EnvBase, dim: int) -> list[str] | None:
    """The env's names of its ``dim`` observation features (:data:`OBSERVATION_NAMES` by env id,
    or a MuJoCo env's joints); ``None`` where it has none."""
    inner = gym_env(env)
    spec = getattr(inner, "spec", None)
    known = OBSERVATION_NAMES.get(getattr(spec, "id", None))
    if known is not None and len(known) == dim:
        return list(known)
    return _mujoco_names(_unwrapped(env), dim)
