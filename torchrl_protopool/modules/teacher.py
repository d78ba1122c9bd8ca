"""Wrap any TorchRL actor as a black-box *teacher* with a frozen encoder.

The prototype students never touch the teacher's head: they read the latent the encoder
writes (``"latent"`` by default) and learn their own, interpretable head on top of it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Binary, Bounded, Categorical, MultiCategorical, MultiOneHot, OneHot, TensorSpec
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import GRUModule, LSTMModule, QValueModule

from torchrl_protopool import keys
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.modules.tensor_out import TensorOutModule

__all__ = [
    "ActionClip",
    "OutOfBounds",
    "SpecMismatchError",
    "Teacher",
    "TeacherSplitError",
    "action_index",
    "wrap_teacher",
]

#: what :func:`wrap_teacher` does with a continuous actor whose actions leave the env's box
OutOfBounds = Literal["clip", "error"]

_OPTIONS = (
    "pass encoder=<a TensorDictModule writing the latent key, or an nn.Module applied to the "
    "actor's in_keys>, or encoder='identity' to distil from the raw observation"
)


class SpecMismatchError(ProtopoolError, ValueError):
    """A policy's actions, or a student's action spec, do not fit the env's action spec."""


class TeacherSplitError(ProtopoolError, ValueError):
    """The teacher actor cannot be split into an encoder and a head automatically."""


class ActionClip(TensorDictModuleBase):
    """Clamp a continuous actor's ``"action"`` into the box ``[low, high]`` the env executes
    (most PPO code leaves a Gaussian mean unbounded and lets the env clip), counting the
    action entries it moved: ``clipped`` of ``seen``."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [keys.ACTION], [keys.ACTION]
        self.register_buffer("low", torch.as_tensor(low).clone())
        self.register_buffer("high", torch.as_tensor(high).clone())
        self.clipped, self.seen = 0, 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        inside = torch.maximum(torch.minimum(action, self.high), self.low)
        self.clipped += int((inside != action).sum())
        self.seen += action.numel()
        return tensordict.set(keys.ACTION, inside)


def _box_clip(spec: TensorSpec, device: torch.device) -> ActionClip | None:
    """An :class:`ActionClip` to ``spec``'s box, where it is a finite continuous box."""
    if not isinstance(spec, Bounded) or not spec.dtype.is_floating_point:
        return None
    low, high = spec.space.low, spec.space.high
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        return None
    return ActionClip(low, high).to(device)


def _freeze(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        p.requires_grad_(False)
    return module.eval()


@dataclass
class Teacher:
    """A black-box teacher: the actor as it acts, and a frozen encoder to its latent.

    Attributes:
        actor: the teacher as a TorchRL policy (writes ``"action"``).
        encoder: frozen module from the actor's observation keys to ``latent_key``.
        action_spec: the teacher's action spec.
        latent_key: where the encoder writes the latent.
        latent_dim: size of the latent's last dimension.
        logits_key: for discrete teachers, where the actor writes logits / Q-values
            (``None`` if it writes none, e.g. continuous teachers).
        teacher_action_key: where :meth:`label` writes the teacher's answer (the label the
            loss reads as ``teacher_action``). Defaults to :data:`keys.TEACHER_ACTION`.
        teacher_logits_key: where :meth:`label` writes its logits (the loss's
            ``teacher_logits``). Defaults to :data:`keys.TEACHER_LOGITS`.
        action_clip: the :class:`ActionClip` :meth:`label` puts the actor's action through
            (continuous teachers wrapped with ``out_of_bounds="clip"``: the label is the action
            the env executes), or ``None``; its counts say how often it clipped.
    """

    actor: TensorDictModuleBase
    encoder: TensorDictModuleBase
    action_spec: TensorSpec
    latent_key: NestedKey
    latent_dim: int
    logits_key: NestedKey | None
    teacher_action_key: NestedKey = keys.TEACHER_ACTION
    teacher_logits_key: NestedKey = keys.TEACHER_LOGITS
    action_clip: ActionClip | None = None

    @property
    def discrete(self) -> bool:
        return isinstance(self.action_spec, (OneHot, Categorical))

    @property
    def num_actions(self) -> int:
        """Number of discrete actions, or of continuous action dimensions."""
        return self.action_spec.space.n if self.discrete else self.action_spec.shape[-1]

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(self.encoder.in_keys)

    @property
    def device(self) -> torch.device:
        """Where the actor's parameters are (CPU for an actor without any)."""
        for tensor in (*self.actor.parameters(), *self.actor.buffers()):
            return tensor.device
        return torch.device("cpu")

    def to(self, device: torch.device | str) -> Teacher:
        """Move the actor and its encoder (a separate module when one was given) to ``device``."""
        self.actor.to(device)
        self.encoder.to(device)
        if self.action_clip is not None:
            self.action_clip.to(device)
        return self

    @torch.no_grad()
    def label(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the teacher's deterministic answer on each state of ``tensordict``:
        ``teacher_action_key`` (and ``teacher_logits_key`` for discrete teachers) plus
        ``latent_key``. The input's own ``"action"`` (what was executed) is kept. Only the
        actor's inputs go to the teacher's device; its answers come back to the input's."""
        td = tensordict.select(*self.actor.in_keys, strict=False).copy()
        home = next(iter(td.values(True, True))).device
        td = td.to(self.device)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            self.actor(td)
            self.encoder(td)
        if self.action_clip is not None:
            self.action_clip(td)
        tensordict.set(self.teacher_action_key, td.get(keys.ACTION).to(home))
        if self.logits_key is not None:
            tensordict.set(self.teacher_logits_key, td.get(self.logits_key).to(home))
        tensordict.set(self.latent_key, td.get(self.latent_key).to(home))
        return tensordict


def action_index(action: torch.Tensor) -> torch.Tensor:
    """Discrete actions as class indices, whether one-hot [.., n] or categorical."""
    if action.ndim >= 2 and action.shape[-1] > 1:
        return action.argmax(-1)
    return action.reshape(action.shape[0]).long()


def _head_network(actor: TensorDictModuleBase) -> TensorDictModuleBase:
    """Strip what follows the deterministic network: a distribution, a QValueModule."""
    if isinstance(actor, ProbabilisticTensorDictSequential):
        mods = list(actor.module[:-1])
        return mods[0] if len(mods) == 1 else TensorDictSequential(*mods)
    if isinstance(actor, TensorDictSequential):
        mods = [m for m in actor.module if not isinstance(m, QValueModule)]
        return mods[0] if len(mods) == 1 else TensorDictSequential(*mods)
    return actor


def _logits_key(actor: TensorDictModuleBase) -> NestedKey | None:
    for m in actor.modules():
        if isinstance(m, QValueModule):
            return m.action_value_key
    if isinstance(actor, ProbabilisticTensorDictSequential):
        dist_keys = actor.module[-1].in_keys
        return dist_keys[0] if list(dist_keys) in (["logits"], ["probs"]) else None
    return None


def _split_sequential(seq: nn.Sequential) -> tuple[nn.Module, nn.Module]:
    """Encoder = every layer before the last one with parameters (trailing parameter-free
    layers, e.g. an activation or NormalParamExtractor, go with the head)."""
    layers = list(seq)
    last = max((i for i, m in enumerate(layers) if any(True for _ in m.parameters())), default=-1)
    if last < 1:
        raise TeacherSplitError(f"the actor's nn.Sequential has no layer with parameters before its head: {_OPTIONS}.")
    return nn.Sequential(*layers[:last]), nn.Sequential(*layers[last:])


def _inner_sequential(module: nn.Module) -> nn.Sequential | None:
    """The ``nn.Sequential`` inside ``module`` through containers of one child each (a
    hand-written Q-net or SB3's ``QNetwork`` holding its ``nn.Sequential``), or ``None``."""
    while not isinstance(module, nn.Sequential):
        children = list(module.children())
        if len(children) != 1:
            return None
        module = children[0]
    return module


@torch.no_grad()
def _same_split(net: nn.Module, encoder: nn.Module, head: nn.Module, probe: tuple[torch.Tensor, ...] | None) -> bool:
    """Whether ``head(encoder(*x))`` equals ``net(*x)`` on a random input (``TeacherSplitError``
    when its shape is unknown)."""
    if probe is None:
        raise TeacherSplitError(
            f"{type(net).__name__} was split, but its input shape is unknown to check that the split computes what its "
            f"forward does: pass env= to wrap_teacher, or {_OPTIONS}."
        )
    was_training = net.training
    net.eval()
    same = torch.allclose(head(encoder(*probe)), net(*probe), atol=1e-5, rtol=1e-4)
    net.train(was_training)
    return same


def _probe_input(net: nn.Module, in_keys: list[NestedKey], env: EnvBase | None) -> tuple[torch.Tensor, ...] | None:
    """A random input for ``net``, one tensor per in_key: from the env's observation spec,
    else (one in_key) from its first ``nn.Linear``; ``None`` when neither tells the shapes."""
    observed = env.observation_spec.keys(True, True) if env is not None else ()
    if in_keys and all(k in observed for k in in_keys):  # shaped as the env's (its bounds may be ±3e38)
        return tuple(torch.randn(2, *env.observation_spec[k].shape) for k in in_keys)
    features = _first_in_features(net) if len(in_keys) == 1 else None
    return (torch.randn(2, features),) if features is not None else None


def _traced_split(net: nn.Module) -> tuple[nn.Module, nn.Module] | None:
    """``(encoder, head)`` of a custom module whose forward ends in an ``nn.Linear``, found by
    tracing it (``torch.fx``): the encoder is the traced forward up to that layer's input.
    ``None`` when the forward cannot be traced (e.g. it branches on values) or ends otherwise."""
    try:
        traced = torch.fx.symbolic_trace(net)
    except Exception:  # fx raises many kinds on untraceable code: then no split
        return None
    nodes = list(traced.graph.nodes)
    last = nodes[-1].args[0]  # what the output node returns
    if not (isinstance(last, torch.fx.Node) and last.op == "call_module" and len(last.args) == 1):
        return None
    head = traced.get_submodule(last.target)
    if not isinstance(head, nn.Linear):
        return None
    graph, copied = torch.fx.Graph(), {}
    for node in nodes[: nodes.index(last)]:
        copied[node] = graph.node_copy(node, lambda n: copied[n])
    graph.output(copied[last.args[0]])
    encoder = torch.fx.GraphModule(traced, graph)
    encoder.graph.eliminate_dead_code()
    encoder.recompile()
    return encoder, head


def _auto_encoder(
    actor: TensorDictModuleBase, latent_key: NestedKey, env: EnvBase | None = None
) -> tuple[TensorDictModuleBase, nn.Module]:
    net = _head_network(actor)
    if isinstance(net, TensorDictSequential) and len(net.module) >= 2:
        body, head = list(net.module[:-1]), net.module[-1]
        enc = TensorDictSequential(*body)
        if len(head.in_keys) != 1:
            raise TeacherSplitError(
                f"the actor's last module reads {head.in_keys}; an automatic split needs one latent key: {_OPTIONS}."
            )
        return _rename_out(enc, head.in_keys[0], latent_key), head
    inner = getattr(net, "module", None)
    if isinstance(net, TensorDictModule) and isinstance(inner, nn.Module):
        split = _module_split(inner, list(net.in_keys), env)
        if split is not None:
            return TensorOutModule(split[0], in_keys=list(net.in_keys), out_keys=[latent_key]), split[1]
    raise TeacherSplitError(
        f"cannot split {type(actor).__name__} (network {type(inner or net).__name__}) into encoder and head: "
        f"{_OPTIONS}."
    )


def _module_split(net: nn.Module, in_keys: list[NestedKey], env: EnvBase | None) -> tuple[nn.Module, nn.Module] | None:
    """``net`` as ``(encoder, head)``: an ``nn.Sequential`` split before its last layer with
    parameters (``net`` itself, or one it holds through single-child containers), else its
    traced forward split before its last ``nn.Linear``. A split of a custom module must compute
    what its forward does (checked on a random input); ``None`` when no split does."""
    seq = _inner_sequential(net)
    if seq is net:
        return _split_sequential(seq)
    probe = None
    for split in (_split_sequential(seq) if seq is not None else None, _traced_split(net)):
        if split is not None:
            probe = probe or _probe_input(net, in_keys, env)
            if _same_split(net, *split, probe):
                return split
    return None


def _rename_out(enc: TensorDictSequential, key: NestedKey, latent_key: NestedKey) -> TensorDictModuleBase:
    if key == latent_key:
        return enc
    copy = TensorOutModule(nn.Identity(), in_keys=[key], out_keys=[latent_key])
    return TensorDictSequential(enc, copy, selected_out_keys=None)


def _first_in_features(module: nn.Module) -> int | None:
    for m in module.modules():
        if isinstance(m, nn.Linear) and not isinstance(m, nn.LazyLinear):
            return m.in_features
    return None


def _find_spec(actor: TensorDictModuleBase) -> TensorSpec | None:
    for m in [actor, *actor.modules()]:
        spec = getattr(m, "spec", None)
        if isinstance(spec, TensorSpec):
            return spec.get("action") if hasattr(spec, "keys") and "action" in spec.keys() else spec
    return None


def _encoder(
    actor: TensorDictModuleBase,
    encoder: TensorDictModuleBase | nn.Module | str | None,
    latent_key: NestedKey,
    env: EnvBase | None = None,
) -> tuple[TensorDictModuleBase, nn.Module | None]:
    """The encoder :func:`wrap_teacher` describes, and the head it split off (if it split)."""
    in_keys = list(_head_network(actor).in_keys)
    if encoder is None:
        return _auto_encoder(actor, latent_key, env)
    if isinstance(encoder, str):
        if encoder != "identity":
            raise TeacherSplitError(f"unknown encoder {encoder!r}: {_OPTIONS}.")
        if len(in_keys) != 1:
            raise TeacherSplitError(f"encoder='identity' needs an actor with one in_key, got {in_keys}.")
        return TensorOutModule(nn.Identity(), in_keys=in_keys, out_keys=[latent_key]), None
    if isinstance(encoder, TensorDictModuleBase):
        if latent_key not in encoder.out_keys:
            raise TeacherSplitError(
                f"the encoder writes {encoder.out_keys}, not latent_key={latent_key!r}: pass latent_key= to match it."
            )
        return encoder, None
    if isinstance(encoder, nn.Module):
        return TensorOutModule(encoder, in_keys=in_keys, out_keys=[latent_key]), None
    raise TeacherSplitError(f"encoder of type {type(encoder).__name__} is not supported: {_OPTIONS}.")


def _check_action_space(spec: TensorSpec) -> None:
    """Refuse, with what to do, actions a prototype student cannot represent yet: several
    discrete choices at once, binary vectors."""
    if isinstance(spec, (MultiOneHot, MultiCategorical, Binary)):
        raise SpecMismatchError(
            f"the teacher's action spec is {type(spec).__name__}{tuple(spec.shape)}: a student has one discrete choice "
            "or a continuous box per action. Flatten the choices into one Categorical / OneHot action (e.g. a "
            "product space), or distil one sub-action per student."
        )


def _check_feed_forward(actor: TensorDictModuleBase) -> None:
    """Refuse a recurrent actor split automatically: its decision reads a memory, not a state."""
    recurrent = [type(m).__name__ for m in actor.modules() if isinstance(m, (LSTMModule, GRUModule))]
    if recurrent:
        raise TeacherSplitError(
            f"the teacher is recurrent ({recurrent[0]}): a prototype student's decision reads one state, not a "
            "memory. Pass encoder= a module whose latent carries the memory (e.g. the recurrent module's output "
            "read from the tensordict its rollout wrote), or distil a feed-forward teacher."
        )


@torch.no_grad()
def _probe_actions(actor: TensorDictModuleBase, env: EnvBase, clip: ActionClip | None = None) -> None:
    """Run the actor once on a reset of ``env`` and refuse actions the env's spec does not
    hold: TorchRL envs accept, say, integer actions where they expect one-hot ones, and then
    play garbage (measured: a CartPole teacher scoring 9 instead of 500)."""
    spec = env.action_spec
    device = next(iter((*actor.parameters(), *actor.buffers())), torch.empty(0)).device
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(env.reset().to(device))
        action = (clip(td) if clip is not None else td).get(keys.ACTION).cpu()
    if spec.is_in(action):
        return
    fix = ""
    if isinstance(spec, OneHot):
        fix = (
            " The env expects one-hot actions: build the actor with "
            "distribution_class=torchrl.modules.distributions.OneHotCategorical, or the env with "
            "categorical_action_encoding=True."
        )
    elif isinstance(spec, Categorical):
        fix = " The env expects an action index: use distribution_class=torch.distributions.Categorical."
    elif action.is_floating_point():
        fix = (
            " A continuous actor must keep its actions within the spec's bounds (e.g. a TanhNormal, or a clamp): "
            "wrap it with out_of_bounds='clip' to distil the clipped action the env executes."
        )
    raise SpecMismatchError(
        f"the teacher's action {tuple(action.shape)} {action.dtype} (e.g. {action.reshape(-1)[:4].tolist()}) is not "
        f"in the env's action spec {type(spec).__name__}{tuple(spec.shape)} {spec.dtype}.{fix}"
    )


def wrap_teacher(
    actor: TensorDictModuleBase,
    encoder: TensorDictModuleBase | nn.Module | str | None = None,
    *,
    env: EnvBase | None = None,
    action_spec: TensorSpec | None = None,
    latent_key: NestedKey = keys.LATENT,
    latent_dim: int | None = None,
    teacher_action_key: NestedKey = keys.TEACHER_ACTION,
    teacher_logits_key: NestedKey = keys.TEACHER_LOGITS,
    out_of_bounds: OutOfBounds = "clip",
) -> Teacher:
    """Wrap a TorchRL actor as a :class:`Teacher` with a frozen encoder.

    The encoder is found, in this order: given explicitly (a TensorDictModule writing
    ``latent_key``, or a plain ``nn.Module`` applied to the actor's ``in_keys``); the string
    ``"identity"`` (distil from the observation itself); or split automatically: in a
    TensorDictSequential network everything before its last module, in a TensorDictModule
    around an ``nn.Sequential`` everything before its last layer with parameters (also when
    the ``nn.Sequential`` sits inside a custom module of one child, e.g. a hand-written Q-net
    or SB3's ``QNetwork``: then the split is checked to compute what the module does, on a
    random input shaped by ``env``'s observation spec or the first ``nn.Linear``). Works on
    ``Actor``, ``ProbabilisticActor``, ``QValueActor`` and plain TensorDict modules.

    Args:
        actor: the teacher policy. It is frozen (``requires_grad=False``, eval mode).
        encoder: see above; ``None`` splits automatically.

    Keyword Args:
        env: an env of the teacher; gives the action spec and the latent size.
        action_spec: the teacher's action spec, if neither ``env`` nor the actor has one.
        latent_key: where the encoder writes the latent. Defaults to ``"latent"``.
        latent_dim: the latent's size, if it cannot be inferred.
        teacher_action_key: where :meth:`Teacher.label` writes the label; set the loss's
            ``teacher_action`` key to the same (``loss.set_keys(teacher_action=...)``).
        teacher_logits_key: where it writes a discrete teacher's logits.
        out_of_bounds: for a continuous teacher with a finite box: ``"clip"`` (default) labels
            its actions clipped into the box (:class:`ActionClip`), the action the env executes
            (a warning says so when the actor's action on a reset state left it; the actor
            itself is left as it is); ``"error"`` refuses an actor whose action there leaves it.

    Raises:
        TeacherSplitError: the actor cannot be split (or is not a tensordict module); the
            message names the options.
        SpecMismatchError: with ``env``, the actor's action on a reset state is not in the
            env's action spec (e.g. integer actions for a one-hot spec); the message says the fix.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_protopool import wrap_teacher
        >>> from torchrl_protopool.teachers import load_demo_teacher
        >>> env = GymEnv("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> teacher.latent_dim, teacher.num_actions
        (64, 4)
    """
    if not isinstance(actor, TensorDictModuleBase):
        raise TeacherSplitError(
            f"the teacher must be a TorchRL / tensordict module (e.g. torchrl.modules.Actor, ProbabilisticActor, "
            f"QValueActor or a TensorDictModule reading the observation), got a {type(actor).__name__}: wrap it, "
            "e.g. TensorDictModule(net, in_keys=['observation'], out_keys=['action'])."
        )
    _freeze(actor)
    if encoder is None:
        _check_feed_forward(actor)
    enc, head = _encoder(actor, encoder, latent_key, env)
    _freeze(enc)

    spec = action_spec or (env.action_spec if env is not None else None) or _find_spec(actor)
    if spec is None:
        raise ValueError("the teacher's action spec is unknown: pass env= or action_spec= to wrap_teacher.")
    if latent_dim is None and env is not None:
        with torch.no_grad():
            latent_dim = enc(env.fake_tensordict()).get(latent_key).shape[-1]
    if latent_dim is None and head is not None:
        latent_dim = _first_in_features(head)
    if latent_dim is None:
        raise ValueError("the latent size is unknown: pass env= or latent_dim= to wrap_teacher.")
    _check_action_space(spec)
    if out_of_bounds not in ("clip", "error"):
        raise ValueError(f"out_of_bounds must be 'clip' or 'error', got {out_of_bounds!r}.")
    device = next(iter((*actor.parameters(), *actor.buffers())), torch.empty(0)).device
    clip = _box_clip(spec, device) if out_of_bounds == "clip" else None
    if env is not None:
        _probe_actions(actor, env, clip)
    if clip is not None and clip.clipped:
        warnings.warn(
            f"the teacher's actions leave the env's action box (on a reset state, {clip.clipped} of {clip.seen} "
            "entries): it is distilled as the env executes it, clipped into the box (out_of_bounds='error' refuses "
            "such an actor instead).",
            stacklevel=2,
        )
    return Teacher(
        actor=actor,
        encoder=enc,
        action_spec=spec,
        latent_key=latent_key,
        latent_dim=int(latent_dim),
        logits_key=_logits_key(actor),
        teacher_action_key=teacher_action_key,
        teacher_logits_key=teacher_logits_key,
        action_clip=clip,
    )
