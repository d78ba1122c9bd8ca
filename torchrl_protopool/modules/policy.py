"""The student policy skeleton shared by Shared-PW-Net and its baselines:
frozen encoder → trainable head → action in the env's encoding."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictSequential,
    dispatch,
    skip_existing,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec
from torchrl.envs import EnvBase, ExplorationType, exploration_type
from torchrl.modules.distributions import OneHotCategorical

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_protopool.modules.greedy import one_hot_mode
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import SpecMismatchError, Teacher
from torchrl_protopool.modules.tensor_out import TensorOutModule

__all__ = ["SpecMismatchError", "StudentPolicy", "check_action_spec", "default_activations", "module_device"]

#: what a :class:`PrototypeHead` writes besides its output, in the order it returns them
PROTOTYPE_OUT_KEYS = [keys.SIMILARITY, keys.SQ_DISTANCE, keys.SLOT_SIMILARITY, keys.ASSIGNMENT]


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (CPU for a module without any)."""
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


class _CategoricalAction(ProbabilisticTensorDictModule):
    """A categorical distribution over the logits (one-hot for a one-hot spec), whose greedy
    action is computed without building the distribution.

    Under ``DETERMINISTIC`` or ``MODE`` exploration (the acting default) it writes the mode
    the distribution would return, ties included, without its construction and argument
    checks: that was a third of a student's forward at batch 1 on the demo's teacher. Other
    exploration types (a sample under ``RANDOM``) go through the distribution as usual.
    """

    def __init__(self, logits_key: NestedKey, one_hot: bool) -> None:
        dist = OneHotCategorical if one_hot else torch.distributions.Categorical
        super().__init__(in_keys={"logits": logits_key}, out_keys=[keys.ACTION], distribution_class=dist)
        self.logits_key, self.one_hot = logits_key, one_hot

    @dispatch(auto_batch_size=False)  # called with tensors as keywords too, as the base class
    def forward(self, tensordict, tensordict_out=None, _requires_sample: bool = True, **kwargs):
        greedy = (exploration_type() or self.default_interaction_type) in _GREEDY
        plain = isinstance(tensordict, TensorDictBase) and tensordict_out is None and not kwargs
        logits = tensordict.get(self.logits_key, None) if plain else None
        if not (greedy and _requires_sample and logits is not None) or skip_existing():
            return super().forward(tensordict, tensordict_out, _requires_sample=_requires_sample, **kwargs)
        tensordict.set(keys.ACTION, self.mode(logits))
        return tensordict

    def mode(self, logits: torch.Tensor) -> torch.Tensor:
        """The distribution's mode on ``logits``: its arithmetic on the normalised logits."""
        if self.one_hot:  # torchrl's OneHotCategorical: every maximum set, as an int64 one-hot
            return one_hot_mode(logits)
        normalised = logits - logits.logsumexp(-1, keepdim=True)
        return normalised.softmax(-1).argmax(-1)  # torch's Categorical: argmax of its probs


_GREEDY = (ExplorationType.DETERMINISTIC, ExplorationType.MODE)


class _ClampToSpec(nn.Module):
    """Keep continuous actions inside the spec's bounds (the head's output is unclamped)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(x, self.high), self.low)


def default_activations(teacher: Teacher) -> str | list[str]:
    """Logits for discrete teachers; per continuous action dimension, from its bounds:
    ``tanh`` on [-1, 1], ``relu`` on [0, high] (an intensity, e.g. CarRacing's gas and brake,
    as the paper), a tanh scaled onto any other finite box (``"tanh:LOW:HIGH"``), identity
    only where unbounded."""
    if teacher.discrete:
        return "identity"
    low, high = teacher.action_spec.space.low, teacher.action_spec.space.high
    return [_activation_for(lo, hi) for lo, hi in zip(low.tolist(), high.tolist(), strict=True)]


#: a bound at least this large is no bound
UNBOUNDED = 1e30


def _activation_for(low: float, high: float) -> str:
    if (low, high) == (-1, 1):
        return "tanh"
    if low == 0:
        return "relu"
    # TorchRL spells an unbounded dimension with float32's extremes, ±3.4e38
    finite = abs(low) < UNBOUNDED and abs(high) < UNBOUNDED and low < high
    return f"tanh:{low!r}:{high!r}" if finite else "identity"


class StudentPolicy(TensorDictSequential):
    """``observation → latent`` (the teacher's frozen encoder) ``→`` head ``→ "action"``.

    Subclasses build the head and pass the JSON-able keyword arguments that rebuild them
    as ``config`` (used by :meth:`save` / :meth:`load`). A :class:`PrototypeHead` also writes
    its intermediates under :data:`keys.PROTOPOOL` (``"protopool"``).
    """

    registry: ClassVar[dict[str, type[StudentPolicy]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        StudentPolicy.registry[cls.__name__] = cls

    def __init__(self, teacher: Teacher, head: nn.Module, config: dict, logits_key: NestedKey = keys.LOGITS) -> None:
        output_key = logits_key if teacher.discrete else keys.OUTPUT
        extra = PROTOTYPE_OUT_KEYS if isinstance(head, PrototypeHead) else []
        head_module = TensorOutModule(head, in_keys=[teacher.latent_key], out_keys=[output_key, *extra])
        spec = teacher.action_spec
        if teacher.discrete:
            # a distribution over the logits, like a TorchRL ProbabilisticActor: argmax under
            # ExplorationType.DETERMINISTIC, a sample under RANDOM (a student distilled with
            # KL to a sampling teacher can act as it does)
            to_action = _CategoricalAction(output_key, one_hot=isinstance(spec, OneHot))
        else:
            to_action = TensorOutModule(
                _ClampToSpec(spec.space.low, spec.space.high), in_keys=[output_key], out_keys=[keys.ACTION]
            )
        super().__init__(teacher.encoder, head_module, to_action)
        key = list(logits_key) if isinstance(logits_key, tuple) else logits_key
        self._config = {**config, "logits_key": key}
        self.action_spec = spec
        self.latent_key = teacher.latent_key
        self.output_key = output_key
        self.discrete = teacher.discrete
        #: the fingerprint of the dataset it was distilled from (``None``: unknown)
        self.trained_on: str | None = None

    @property
    def encoder(self) -> TensorDictModule:
        return self.module[0]

    @property
    def prototype_module(self) -> TensorDictModule:
        """The trainable part as a TensorDictModule reading the latent key."""
        return self.module[1]

    @property
    def head(self) -> nn.Module:
        return self.module[1].module

    def act_from_latent(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run everything after the frozen encoder on a tensordict that holds the latent
        (e.g. a dataset chunk): the same action as on the observation, without re-encoding."""
        for module in self.module[1:]:
            tensordict = module(tensordict)
        return tensordict

    def plain_action(self) -> tuple[NestedKey, Callable[[torch.Tensor], torch.Tensor]] | None:
        """The deterministic action as a function of the one observation the encoder reads,
        on plain tensors (no TensorDict per call: stepping envs one batch at a time, that work
        costs as much as a small network), with that observation's key; ``None`` where the
        encoder is not one module from one observation to the latent."""
        encoder = self.encoder
        one = type(encoder) in (TensorDictModule, TensorOutModule) and len(encoder.in_keys) == 1
        if not one or list(encoder.out_keys) != [self.latent_key]:
            return None
        network, head, to_action = encoder.module, self.head, self.module[2]

        def act(observation: torch.Tensor) -> torch.Tensor:
            output = head(network(observation))
            output = output[0] if isinstance(output, tuple) else output  # the head's first output
            return to_action.mode(output) if self.discrete else to_action.module(output)

        return encoder.in_keys[0], act

    def student_config(self) -> dict:
        """The constructor arguments (besides the teacher) that rebuild this student."""
        return dict(self._config)

    def save(self, path: str | Path, trained_on: str | None = None) -> None:
        """Write the trainable head and its settings (not the teacher's encoder) as a
        ``"student"`` checkpoint (:mod:`torchrl_protopool.checkpoint`); ``trained_on``
        names its dataset (a fingerprint), so that tools given another one can say so."""
        trained_on = trained_on if trained_on is not None else self.trained_on
        config = {"class": type(self).__name__, **self.student_config(), "trained_on": trained_on}
        save_checkpoint(path, "student", config, {"head": self.head.state_dict()})

    @classmethod
    def load(cls, path: str | Path, teacher: Teacher, map_location: Any = "cpu", **kwargs: Any) -> StudentPolicy:
        """Rebuild a student saved by :meth:`save` on top of ``teacher`` (in eval mode).

        ``map_location`` is where its tensors are loaded (a GPU-trained student loads on a
        CPU); ``kwargs`` go to the constructor (e.g. a custom ``projection=``)."""
        ckpt = load_checkpoint(path, "student", required=("head",), map_location=map_location)
        cfg = dict(ckpt.config)
        name = cfg.pop("class", None)
        kind = StudentPolicy.registry.get(name)
        if kind is None or not issubclass(kind, cls):
            raise CheckpointError(f"{path} holds a {name}, not a {cls.__name__}.")
        key = cfg.pop("logits_key")
        trained_on = cfg.pop("trained_on", None)
        student = kind(teacher, **cfg, **kwargs, logits_key=tuple(key) if isinstance(key, list) else key)
        student.trained_on = trained_on
        try:
            student.head.load_state_dict(ckpt.state["head"])
        except RuntimeError as err:
            raise CheckpointError(
                f"{path} does not fit this teacher (latent {teacher.latent_dim}, {teacher.num_actions} actions): {err}"
            ) from err
        return student.eval()

    def train(self, mode: bool = True) -> StudentPolicy:
        super().train(mode)
        self.encoder.eval()  # frozen: BatchNorm/Dropout of the teacher never change mode
        return self

    @property
    def device(self) -> torch.device:
        """The device the policy runs on, or a clear error when its head and the teacher's
        encoder it reads from are apart (an opaque device error in the forward otherwise)."""
        head = module_device(self.head)
        encoder_tensors = (*self.encoder.parameters(), *self.encoder.buffers())
        if encoder_tensors and encoder_tensors[0].device != head:
            raise ValueError(
                f"the student's head is on {head} but its encoder (the teacher's) on {encoder_tensors[0].device}: "
                f"move the whole policy, e.g. student.to('{head}') (it moves the teacher's encoder too: they are "
                "one module), or the head back with student.head.to(...)."
            )
        return head

    def check_env(self, env: EnvBase) -> None:
        """Raise :class:`SpecMismatchError` if ``env``'s action spec is not the student's."""
        check_action_spec(self.action_spec, env.action_spec)


def check_action_spec(student: TensorSpec, env: TensorSpec) -> None:
    """Same class, shape and (for boxes) bounds, or a :class:`SpecMismatchError`.

    ``env`` may be the spec of a batched env: only its trailing dimensions are compared.
    """
    nd = len(student.shape)
    same = type(student) is type(env) and tuple(env.shape[len(env.shape) - nd :]) == tuple(student.shape)
    if same and isinstance(env, Bounded):
        same = bool((student.space.low == env.space.low).all() and (student.space.high == env.space.high).all())
    if same and isinstance(env, (OneHot, Categorical)):
        same = student.space.n == env.space.n
    if not same:
        raise SpecMismatchError(
            f"the student was built for action spec {student!r} but the env has {env!r}: "
            "distil a student from a teacher of this env (or build the env the teacher was trained on)."
        )
