"""Stable-Baselines3 agents as teachers: a saved ``.zip`` (or a loaded model) rebuilt as a
TorchRL actor that acts as SB3's ``predict(obs, deterministic=True)`` does, with its encoder
split at the policy's latent (the layer before the action head).

Supported: ``DQN`` (its Q-network), ``PPO`` / ``A2C`` (the actor of the actor-critic), ``SAC``
and ``TD3`` (their actors, tanh-squashed then scaled onto the env's box, as SB3 does), on Box
or Discrete actions and single-tensor observations (any features extractor: SB3's own
preprocessing, e.g. image scaling, is kept). ``VecNormalize`` statistics are applied when
given. Needs ``stable-baselines3`` (``pip install torchrl-protopool[sb3]``).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import Actor, QValueActor

from torchrl_protopool import keys
from torchrl_protopool.modules.teacher import OutOfBounds, Teacher, TeacherSplitError, wrap_teacher

__all__ = ["SB3_ALGORITHMS", "from_sb3"]

#: the SB3 package of a policy class → its algorithm (actor-critic policies live in ``common``)
SB3_ALGORITHMS = {"dqn": "DQN", "ppo": "PPO", "a2c": "A2C", "sac": "SAC", "td3": "TD3"}


class _Preprocess(nn.Module):
    """SB3's observation preprocessing (``preprocess_obs``) and its features extractor."""

    def __init__(self, extractor: nn.Module, observation_space: Any, normalize_images: bool) -> None:
        super().__init__()
        self.extractor, self.space, self.normalize_images = extractor, observation_space, normalize_images

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        from stable_baselines3.common.preprocessing import preprocess_obs

        # SB3's extractors take one batch dimension: any leading ones (none, or a rollout's
        # [T, B]) are flattened into it and restored after
        lead = obs.shape[: obs.ndim - len(self.space.shape)]
        flat = obs.reshape(-1, *self.space.shape)
        features = self.extractor(preprocess_obs(flat, self.space, normalize_images=self.normalize_images))
        return features.reshape(*lead, features.shape[-1])


class _Normalize(nn.Module):
    """``VecNormalize``'s observation normalisation: ``clip((obs - mean) / sqrt(var + eps))``."""

    def __init__(self, mean: Any, var: Any, clip: float, epsilon: float) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(var, dtype=torch.float32).add(epsilon).sqrt())
        self.clip = float(clip)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return ((obs - self.mean) / self.std).clamp(-self.clip, self.clip)


class _Unscale(nn.Module):
    """SB3's ``unscale_action``: a [-1, 1] action onto the box [low, high]."""

    def __init__(self, low: Any, high: Any) -> None:
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return self.low + 0.5 * (action + 1.0) * (self.high - self.low)


def _policy(model_or_path: Any) -> nn.Module:
    """The SB3 policy of a model, or of the one a saved ``.zip`` holds (loaded by the
    algorithm its policy class belongs to)."""
    if hasattr(model_or_path, "policy"):
        return model_or_path.policy
    import stable_baselines3 as sb3
    from stable_baselines3.common.save_util import load_from_zip_file

    path = Path(model_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: pass the .zip that SB3's model.save() wrote.")
    data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
    package = data["policy_class"].__module__.split(".")[1]  # stable_baselines3.<algo>.policies
    algo = SB3_ALGORITHMS.get(package)
    if algo is None:  # an actor-critic policy (common.policies): PPO's and A2C's are the same
        algo = "PPO"
    return getattr(sb3, algo).load(path, device="cpu").policy


def _features(policy: nn.Module, extractor: nn.Module) -> nn.Module:
    return _Preprocess(extractor, policy.observation_space, getattr(policy, "normalize_images", True))


def _split(policy: nn.Module) -> tuple[nn.Module, nn.Module]:
    """``(encoder, head)`` of an SB3 policy: the encoder ends at the latent the action head reads."""
    name = type(policy).__name__
    if hasattr(policy, "q_net"):  # DQN
        q = policy.q_net
        return nn.Sequential(_features(policy, q.features_extractor), *q.q_net[:-1]), q.q_net[-1]
    if hasattr(policy, "mlp_extractor"):  # ActorCriticPolicy: PPO, A2C
        if getattr(policy, "squash_output", False):
            raise TeacherSplitError("an SB3 policy with squash_output=True (gSDE squashing) is not supported.")
        extractor = policy.features_extractor if policy.share_features_extractor else policy.pi_features_extractor
        return nn.Sequential(_features(policy, extractor), policy.mlp_extractor.policy_net), policy.action_net
    actor = getattr(policy, "actor", None)
    space = policy.action_space
    if actor is not None and hasattr(actor, "latent_pi"):  # SAC
        head = nn.Sequential(actor.mu, nn.Tanh(), _Unscale(space.low, space.high))
        return nn.Sequential(_features(policy, actor.features_extractor), actor.latent_pi), head
    if actor is not None and isinstance(getattr(actor, "mu", None), nn.Sequential):  # TD3 (its mu ends with a tanh)
        head = nn.Sequential(*actor.mu[-2:], _Unscale(space.low, space.high))
        return nn.Sequential(_features(policy, actor.features_extractor), *actor.mu[:-2]), head
    raise TeacherSplitError(
        f"{name} is not an SB3 policy from_sb3 knows (DQN, PPO, A2C, SAC, TD3): rebuild it as a TorchRL actor and "
        "use wrap_teacher."
    )


def _vec_normalize(path: str | Path) -> _Normalize:
    """The observation statistics of a ``VecNormalize`` saved with ``vec_env.save(path)``."""
    with open(path, "rb") as file:
        stats = pickle.load(file)  # the user's own file, as SB3's VecNormalize.load reads it
    return _Normalize(stats.obs_rms.mean, stats.obs_rms.var, stats.clip_obs, stats.epsilon)


@torch.no_grad()
def from_sb3(
    model_or_path: Any, env: EnvBase, *, vec_normalize: str | Path | None = None, out_of_bounds: OutOfBounds = "clip"
) -> Teacher:
    """A Stable-Baselines3 agent as a :class:`~torchrl_protopool.Teacher` for ``env``.

    Args:
        model_or_path: a loaded SB3 model, or the ``.zip`` its ``save()`` wrote.
        env: a TorchRL env of the agent's task (e.g. ``make_env("CartPole-v1")``): its
            action spec says how actions are encoded, and the latent size is read on it.

    Keyword Args:
        vec_normalize: the file ``VecNormalize.save()`` wrote, for an agent trained on
            normalised observations (the normalisation becomes the encoder's first step).
        out_of_bounds: as :func:`~torchrl_protopool.wrap_teacher`'s: a PPO / A2C Gaussian mean
            beyond the box is distilled clipped, as SB3's ``predict`` and the env execute it
            (``"error"`` refuses it).

    Returns:
        The wrapped teacher: its ``actor`` acts as ``predict(obs, deterministic=True)``
        (greedy Q-values, the policy's mode, SAC/TD3's squashed and scaled action), its
        encoder writes the latent the policy's action head reads.

    Raises:
        TeacherSplitError: a policy or an observation this loader does not support (a dict
            observation, gSDE squashing), with what to do instead.

    Examples:
        >>> from stable_baselines3 import DQN
        >>> model = DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [32, 32]})  # or DQN.load(path)
        >>> teacher = from_sb3(model, make_env("CartPole-v1"))  # or from_sb3("dqn_cartpole.zip", ...)
        >>> teacher.latent_dim, teacher.num_actions
        (32, 2)
    """
    try:
        import stable_baselines3  # noqa: F401
    except ImportError as err:
        raise ImportError("from_sb3 needs stable-baselines3: pip install 'torchrl-protopool[sb3]'.") from err
    policy = _policy(model_or_path)
    if not (hasattr(policy, "observation_space") and hasattr(policy, "action_space")):
        raise TeacherSplitError(
            f"{type(policy).__name__} is not an SB3 policy from_sb3 knows (DQN, PPO, A2C, SAC, TD3): rebuild it as a "
            "TorchRL actor and use wrap_teacher."
        )
    policy = policy.to("cpu").eval()
    if type(policy.observation_space).__name__ == "Dict":
        raise TeacherSplitError(
            "dict observations are not supported by from_sb3: flatten them into one observation (a TorchRL "
            "CatTensors transform and a matching SB3 policy), or wrap the policy yourself with wrap_teacher."
        )
    encoder, head = _split(policy)
    if vec_normalize is not None:
        encoder = nn.Sequential(_vec_normalize(vec_normalize), *encoder)
    net = nn.Sequential(encoder, head)
    in_keys = [keys.OBSERVATION]
    if type(policy.action_space).__name__ == "Discrete":
        actor = QValueActor(net, in_keys=in_keys, spec=env.action_spec)
    else:
        actor = Actor(net, in_keys=in_keys, spec=env.action_spec)
    return wrap_teacher(actor, encoder, env=env, out_of_bounds=out_of_bounds)
