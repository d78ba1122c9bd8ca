"""CleanRL agents as teachers: a checkpoint CleanRL saved with
``torch.save(agent.state_dict(), "x.cleanrl_model")`` rebuilt as a TorchRL actor that acts as
the agent's greedy / deterministic action, with its encoder split at the latent the action head
reads (everything before the last linear layer).

Supported, the layer sizes read from the state dict: ``dqn`` (``dqn.py``'s Q-network), ``ppo``
(``ppo.py``'s discrete actor: the argmax of its logits), ``ppo_continuous``
(``ppo_continuous_action.py``'s Gaussian mean, which the env clips), ``td3`` / ``ddpg`` and
``sac`` (their actors, tanh-squashed and scaled by the checkpoint's ``action_scale`` /
``action_bias``), on flat observations. The family is read from the state dict's keys.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torch.nn.utils import skip_init
from torchrl.data import Categorical, OneHot
from torchrl.envs import EnvBase
from torchrl.modules import Actor, ProbabilisticActor, QValueActor
from torchrl.modules.distributions import OneHotCategorical

from torchrl_protopool import keys
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.modules.teacher import OutOfBounds, SpecMismatchError, Teacher, wrap_teacher

__all__ = ["CLEANRL_FAMILIES", "CleanRLCheckpointError", "CleanRLFamily", "from_cleanrl"]

CleanRLFamily = Literal["dqn", "ppo", "ppo_continuous", "td3", "ddpg", "sac"]

#: each CleanRL agent from_cleanrl rebuilds → the state-dict keys that identify it
#: (``ddpg``'s actor is ``td3``'s: the keys cannot tell them apart, nor need to)
CLEANRL_FAMILIES: dict[str, tuple[str, ...]] = {
    "dqn": ("network.0.weight",),
    "ppo": ("actor.0.weight",),
    "ppo_continuous": ("actor_mean.0.weight", "actor_logstd"),
    "td3": ("fc1.weight", "fc2.weight", "fc_mu.weight", "action_scale", "action_bias"),
    "sac": ("fc1.weight", "fc2.weight", "fc_mean.weight", "fc_logstd.weight", "action_scale", "action_bias"),
}
_ALIASES = {"ddpg": "td3"}
#: the families whose actor is one ``nn.Sequential``: its attribute and its activation
_SEQUENTIALS: dict[str, tuple[str, type[nn.Module]]] = {
    "dqn": ("network", nn.ReLU),
    "ppo": ("actor", nn.Tanh),
    "ppo_continuous": ("actor_mean", nn.Tanh),
}
_DISCRETE = ("dqn", "ppo")
_SAVE = "torch.save(agent.state_dict(), path) as CleanRL does"


class CleanRLCheckpointError(ProtopoolError, ValueError):
    """A file or state dict that is not one of the CleanRL agents :func:`from_cleanrl` rebuilds."""


class _Squash(nn.Module):
    """The DDPG / TD3 / SAC actors' last step: ``tanh(x) * action_scale + action_bias``."""

    def __init__(self, scale: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("scale", scale.detach().float().reshape(-1).clone())
        self.register_buffer("bias", bias.detach().float().reshape(-1).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) * self.scale + self.bias


def _state_dict(state_dict_or_path: Any) -> Mapping[str, torch.Tensor]:
    """The agent's state dict: given, or read from the file; of a ``(actor, qf1, ...)``
    tuple (as DDPG / TD3 / SAC save theirs), the actor's."""
    loaded = state_dict_or_path
    if isinstance(loaded, (str, Path)):
        path = Path(loaded)
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist: pass the .cleanrl_model file that {_SAVE} wrote (runs/RUN_NAME/…)."
            )
        try:  # weights only: a state dict needs no unpickling of code
            loaded = torch.load(path, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
            raise CleanRLCheckpointError(
                f"{path} is not a saved state dict ({type(err).__name__}): save the agent with {_SAVE} "
                "(a pickled module is not loaded: save its state_dict())."
            ) from err
    if isinstance(loaded, (tuple, list)) and loaded:
        loaded = loaded[0]
    if not (isinstance(loaded, Mapping) and loaded and all(isinstance(v, torch.Tensor) for v in loaded.values())):
        raise CleanRLCheckpointError(
            f"expected a CleanRL agent's state dict (or a tuple of state dicts, the actor's first), got a "
            f"{type(loaded).__name__}: save the agent with {_SAVE}."
        )
    return loaded


def _family(state_dict: Mapping[str, torch.Tensor], algo: str | None) -> str:
    """The family the keys say (or ``algo``, checked against them)."""
    found = list(state_dict)
    shown = ", ".join(found[:8]) + (f", … ({len(found)} keys)" if len(found) > 8 else "")
    known = ", ".join([*CLEANRL_FAMILIES, *_ALIASES])
    if algo is not None:
        family = _ALIASES.get(algo, algo)
        if family not in CLEANRL_FAMILIES:
            raise CleanRLCheckpointError(f"unknown CleanRL algo {algo!r}: pass algo= one of {known}.")
        missing = [k for k in CLEANRL_FAMILIES[family] if k not in state_dict]
        if missing:
            raise CleanRLCheckpointError(
                f"the state dict lacks {', '.join(missing)}, which a CleanRL {algo} agent has (it holds {shown}): "
                f"pass the algo= the agent was trained with ({known})."
            )
        return family
    matches = [f for f, need in CLEANRL_FAMILIES.items() if all(k in state_dict for k in need)]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise CleanRLCheckpointError(
            f"the state dict's keys fit several CleanRL agents ({', '.join(matches)}): pass algo= the one it is."
        )
    families = "; ".join(f"{f}: {', '.join(need)}" for f, need in CLEANRL_FAMILIES.items())
    raise CleanRLCheckpointError(
        f"the state dict's keys ({shown}) are of no CleanRL agent from_cleanrl knows ({families}): pass algo= "
        f"({known}) if it is one of them, else rebuild the network and wrap it with wrap_teacher."
    )


def _tensor(state_dict: Mapping[str, torch.Tensor], key: str) -> torch.Tensor:
    if key not in state_dict:
        raise CleanRLCheckpointError(f"the state dict lacks {key}: save the whole agent with {_SAVE}.")
    return state_dict[key]


def _linear(state_dict: Mapping[str, torch.Tensor], name: str) -> nn.Linear:
    """The ``nn.Linear`` ``name`` of the state dict, its size read from its weight."""
    weight, bias = _tensor(state_dict, f"{name}.weight"), _tensor(state_dict, f"{name}.bias")
    if weight.ndim != 2:
        raise CleanRLCheckpointError(
            f"{name}.weight has shape {tuple(weight.shape)}, not a linear layer's: from_cleanrl rebuilds CleanRL's "
            "MLP agents; build this network yourself, load the state dict and wrap it with wrap_teacher."
        )
    layer = skip_init(nn.Linear, weight.shape[1], weight.shape[0])  # no random init: the caller's stream is left alone
    layer.load_state_dict({"weight": weight, "bias": bias})
    return layer


def _sequential(state_dict: Mapping[str, torch.Tensor], prefix: str, activation: type[nn.Module]) -> nn.Sequential:
    """CleanRL's ``nn.Sequential`` ``prefix`` of linear layers (at 0, 2, 4, …) and activations."""
    names = {k.split(".")[1] for k in state_dict if k.startswith(f"{prefix}.") and k.endswith(".weight")}
    indices = sorted(int(n) for n in names if n.isdigit())
    if len(indices) < 2 or indices != list(range(0, 2 * len(indices), 2)):
        raise CleanRLCheckpointError(
            f"{prefix} is not an MLP of linear layers at {prefix}.0, {prefix}.2, … (found {sorted(names)}): build "
            "this network yourself, load the state dict and wrap it with wrap_teacher."
        )
    layers = [_linear(state_dict, f"{prefix}.{i}") for i in indices]
    return nn.Sequential(*(m for layer in layers[:-1] for m in (layer, activation())), layers[-1])


def _split(state_dict: Mapping[str, torch.Tensor], family: str) -> tuple[nn.Sequential, nn.Sequential]:
    """``(encoder, head)`` of the family's actor: the encoder ends at the latent the last linear layer reads."""
    if family in _SEQUENTIALS:
        net = _sequential(state_dict, *_SEQUENTIALS[family])
        return net[:-1], net[-1:]
    encoder = nn.Sequential(_linear(state_dict, "fc1"), nn.ReLU(), _linear(state_dict, "fc2"), nn.ReLU())
    out = _linear(state_dict, "fc_mu" if family == "td3" else "fc_mean")  # SAC's deterministic action: its mean
    return encoder, nn.Sequential(out, _Squash(state_dict["action_scale"], state_dict["action_bias"]))


def _check_env(family: str, encoder: nn.Sequential, head: nn.Sequential, env: EnvBase) -> None:
    """The agent's observation and action sizes must be the env's."""
    obs, spec = env.observation_spec[keys.OBSERVATION].shape[-1], env.action_spec
    reads = encoder[0].in_features
    if reads != obs:
        raise SpecMismatchError(
            f"the CleanRL {family} agent reads {reads} observation features, the env's observation has {obs}: "
            "load it on the env it was trained on (cleanrl:ENV_ID:PATH names it)."
        )
    discrete = isinstance(spec, (OneHot, Categorical))
    if discrete != (family in _DISCRETE):
        kind = "discrete" if family in _DISCRETE else "continuous"
        raise SpecMismatchError(
            f"the CleanRL {family} agent has {kind} actions, the env's action spec is {type(spec).__name__}: load it "
            "on the env it was trained on, or pass the algo= it was trained with."
        )
    n_env = spec.space.n if discrete else spec.shape[-1]
    squash = head[-1] if isinstance(head[-1], _Squash) else None
    sizes = {head[0].out_features} | ({squash.scale.numel(), squash.bias.numel()} if squash is not None else set())
    if sizes != {n_env}:
        raise SpecMismatchError(
            f"the CleanRL {family} agent has {head[0].out_features} actions, the env has {n_env}: load it on the env "
            "it was trained on (cleanrl:ENV_ID:PATH names it)."
        )


@torch.no_grad()
def from_cleanrl(
    state_dict_or_path: Mapping[str, torch.Tensor] | tuple | list | str | Path,
    env: EnvBase,
    *,
    algo: CleanRLFamily | None = None,
    out_of_bounds: OutOfBounds = "clip",
) -> Teacher:
    """A CleanRL agent as a :class:`~torchrl_protopool.Teacher` for ``env``.

    Args:
        state_dict_or_path: the ``.cleanrl_model`` file CleanRL's
            ``torch.save(agent.state_dict(), path)`` wrote, or that state dict; for DDPG / TD3 /
            SAC also the tuple they save, ``(actor.state_dict(), qf1.state_dict(), ...)``.
        env: a TorchRL env of the agent's task (e.g. ``make_env("CartPole-v1")``): its
            action spec says how actions are encoded; the agent's sizes are checked against it.

    Keyword Args:
        algo: the agent's family (``"dqn"``, ``"ppo"``, ``"ppo_continuous"``, ``"td3"``,
            ``"ddpg"``, ``"sac"``) when its keys do not tell (:data:`CLEANRL_FAMILIES`).
        out_of_bounds: as :func:`~torchrl_protopool.wrap_teacher`'s: PPO's Gaussian mean
            beyond the box is distilled clipped, as the env executes it (``"error"`` refuses it).

    Returns:
        The wrapped teacher: its ``actor`` acts as CleanRL's greedy / deterministic action
        (DQN's argmax Q-value, PPO's argmax logit or Gaussian mean, DDPG / TD3's action, SAC's
        squashed mean), its encoder writes the latent the last linear layer reads.

    Raises:
        FileNotFoundError: the file does not exist.
        CleanRLCheckpointError: not a state dict, or one of no family from_cleanrl knows.
        SpecMismatchError: the agent's observation or action sizes are not the env's.

    Examples:
        >>> from torch import nn
        >>> q_network = nn.Sequential(nn.Linear(4, 120), nn.ReLU(), nn.Linear(120, 84), nn.ReLU(), nn.Linear(84, 2))
        >>> # dqn.py's QNetwork holds that nn.Sequential as `network`, and saves its state dict:
        >>> torch.save({f"network.{k}": v for k, v in q_network.state_dict().items()}, "dqn.cleanrl_model")
        >>> teacher = from_cleanrl("dqn.cleanrl_model", make_env("CartPole-v1"))
        >>> teacher.latent_dim, teacher.num_actions
        (84, 2)
    """
    state_dict = _state_dict(state_dict_or_path)
    family = _family(state_dict, algo)
    encoder, head = _split(state_dict, family)
    _check_env(family, encoder, head, env)
    net, in_keys, spec = nn.Sequential(encoder, head), [keys.OBSERVATION], env.action_spec
    if family == "dqn":
        actor = QValueActor(net, in_keys=in_keys, spec=spec)
    elif family == "ppo":  # a categorical over the logits: the deterministic action is their argmax
        logits = TensorDictModule(net, in_keys=in_keys, out_keys=[keys.LOGITS])
        dist = OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist
        actor = ProbabilisticActor(logits, in_keys=[keys.LOGITS], spec=spec, distribution_class=dist)
    else:
        actor = Actor(net, in_keys=in_keys, spec=spec)
    return wrap_teacher(actor, encoder, env=env, out_of_bounds=out_of_bounds)
