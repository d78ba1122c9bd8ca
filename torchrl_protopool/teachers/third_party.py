"""Loaders for pre-trained teachers nobody here wrote.

Each architecture is re-declared here with the layer names of its state dict; the weights
are read from a path the user passes, never shipped (:func:`~torchrl_protopool.teachers.load_named_teacher`
finds them by name under ``$PROTOPOOL_TEACHERS_DIR``).
Each loader returns a :class:`~torchrl_protopool.Teacher` (actor, frozen encoder to the
latent the paper wraps, action spec) and the env factory the teacher was trained for.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import OneHotCategorical

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import CheckpointError
from torchrl_protopool.envs import make_lunarlander
from torchrl_protopool.modules.teacher import OutOfBounds, Teacher, wrap_teacher

__all__ = ["load_lunarlander_ac", "load_lunarlander_td3", "load_state_dict_checked"]


def load_state_dict_checked(module: nn.Module, path: str | Path, what: str) -> None:
    """Load a plain state dict into ``module``, naming every missing, unexpected or
    mis-shaped entry instead of PyTorch's first error."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} weights not found at {path}: pass the path of the state-dict file.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt file: several unrelated exception types
        raise CheckpointError(f"{what} weights at {path} are not a readable torch file ({err}).") from err
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{what} weights at {path} hold a {type(state).__name__}, expected a state dict.")
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"{path} does not match the {what} architecture: missing {missing}, unexpected {unexpected}, "
            f"wrong shapes {shapes}. Is it the right file for this teacher?"
        )
    module.load_state_dict(state)


def _named_linears(**shapes: tuple[int, int]) -> nn.ModuleDict:
    """Linear layers under the names a state dict uses (``name.weight``, ``name.bias``)."""
    return nn.ModuleDict({name: nn.Linear(i, o) for name, (i, o) in shapes.items()})


def load_lunarlander_ac(
    path: str | Path, out_of_bounds: OutOfBounds = "clip"
) -> tuple[Teacher, Callable[..., EnvBase]]:
    """Discrete LunarLander-v3 actor-critic: ``softmax(action_layer(relu(affine(obs))))``,
    sampled from a categorical; the latent is ``relu(affine(obs))`` (128-d). (``out_of_bounds``:
    as :func:`~torchrl_protopool.wrap_teacher`'s, which a discrete teacher ignores.)"""
    # nikhilbarhate99/Actor-Critic-PyTorch
    net = _named_linears(affine=(8, 128), action_layer=(128, 4), value_layer=(128, 1))
    load_state_dict_checked(net, path, "lunarlander-ac")
    encoder = TensorDictModule(nn.Sequential(net["affine"], nn.ReLU()), ["observation"], [keys.LATENT])
    head = TensorDictModule(net["action_layer"], [keys.LATENT], [keys.LOGITS])
    env = make_lunarlander()
    actor = ProbabilisticActor(
        TensorDictSequential(encoder, head),
        in_keys=[keys.LOGITS],
        spec=env.action_spec,
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )
    return wrap_teacher(actor, encoder, env=env, out_of_bounds=out_of_bounds), make_lunarlander


def load_lunarlander_td3(
    path: str | Path, out_of_bounds: OutOfBounds = "clip"
) -> tuple[Teacher, Callable[..., EnvBase]]:
    """Continuous LunarLander-v3 TD3 actor: ``tanh(l3(relu(l2(relu(l1(obs))))))``; the
    latent is ``relu(l2(relu(l1(obs))))`` (300-d). (``out_of_bounds``: as
    :func:`~torchrl_protopool.wrap_teacher`'s.)"""
    # nikhilbarhate99/TD3-PyTorch-BipedalWalker-v2 actor
    net = _named_linears(l1=(8, 400), l2=(400, 300), l3=(300, 2))
    load_state_dict_checked(net, path, "lunarlander-td3")
    layers = [net["l1"], nn.ReLU(), net["l2"], nn.ReLU()]
    encoder = TensorDictModule(nn.Sequential(*layers), ["observation"], [keys.LATENT])
    head = TensorDictModule(nn.Sequential(net["l3"], nn.Tanh()), [keys.LATENT], [keys.ACTION])
    env_factory = functools.partial(make_lunarlander, continuous=True)
    env = env_factory()
    actor = TensorDictSequential(encoder, head)
    return wrap_teacher(actor, encoder, env=env, out_of_bounds=out_of_bounds), env_factory
