"""Shared-PW-Net as a TorchRL policy: frozen encoder → prototype head → action."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import QValueModule

from torchrl_protopool.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["PROTOPOOL_KEY", "SharedPWNet", "SpecMismatchError"]

PROTOPOOL_KEY = "protopool"


class SpecMismatchError(ValueError):
    """The student's action spec is not the env's."""


class _ClampToSpec(nn.Module):
    """Keep continuous actions inside the spec's bounds (the head's output is unclamped)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(x, self.high), self.low)


def _default_activations(teacher: Teacher) -> str | list[str]:
    if teacher.discrete:
        return "identity"
    low, high = teacher.action_spec.space.low, teacher.action_spec.space.high
    bounds = zip(low.tolist(), high.tolist(), strict=True)
    return ["tanh" if (lo == -1 and hi == 1) else "identity" for lo, hi in bounds]


class SharedPWNet(TensorDictSequential):
    """Shared-PW-Net: a self-interpretable student policy distilled from ``teacher``.

    ``observation → latent`` (the teacher's frozen encoder) ``→ φ`` (projection) ``→``
    similarity to a shared pool of ``num_prototypes`` prototypes ``→`` per-action slots
    (``num_slots`` each, assigned by Gumbel-softmax while training, hard argmax in eval
    mode) ``→`` linear layer ``W`` ``→`` per-dimension activation (continuous) or logits
    (discrete) ``→ "action"`` in the env's own encoding.

    It is a :class:`~tensordict.nn.TensorDictSequential`, so it is a policy for
    :class:`~torchrl.collectors.Collector` and ``env.rollout`` as it is. Interpretable
    intermediates are written under ``("protopool", ...)``: ``similarity`` [M],
    ``distance`` [M] (squared, φ space), ``slot_similarity`` [N, K], ``assignment`` [N, M, K].

    Args:
        teacher: the wrapped teacher (:func:`~torchrl_protopool.wrap_teacher`).
        num_prototypes: M, size of the shared prototype pool. Defaults to 8.
        num_slots: K, slots per action. Defaults to 2.

    Keyword Args:
        projection: φ; defaults to Linear(D, 50) → LayerNorm → ReLU → Linear(50, 50).
        activations: per action dimension, among ``tanh``, ``relu``, ``sigmoid``,
            ``identity`` (continuous teachers; default ``tanh`` on [-1, 1] dimensions,
            ``identity`` elsewhere). Discrete students output logits.
        logits_key: discrete students write their logits here. Defaults to ``"logits"``.

    Examples:
        >>> from torchrl_protopool import SharedPWNet, make_env, wrap_teacher
        >>> from torchrl_protopool.teachers import load_demo_teacher
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> student = SharedPWNet(teacher, num_prototypes=8, num_slots=2)
        >>> rollout = env.rollout(5, student)
        >>> rollout["protopool", "similarity"].shape
        torch.Size([5, 8])
    """

    def __init__(
        self,
        teacher: Teacher,
        num_prototypes: int = 8,
        num_slots: int = 2,
        *,
        projection: nn.Module | None = None,
        activations: str | Sequence[str] | None = None,
        logits_key: NestedKey = "logits",
    ) -> None:
        head = PrototypeHead(
            teacher.latent_dim,
            teacher.num_actions,
            num_prototypes,
            num_slots,
            projection=projection,
            activations=activations if activations is not None else _default_activations(teacher),
        )
        output_key = logits_key if teacher.discrete else (PROTOPOOL_KEY, "output")
        head_module = TensorDictModule(
            head,
            in_keys=[teacher.latent_key],
            out_keys=[
                output_key,
                (PROTOPOOL_KEY, "similarity"),
                (PROTOPOOL_KEY, "distance"),
                (PROTOPOOL_KEY, "slot_similarity"),
                (PROTOPOOL_KEY, "assignment"),
            ],
        )
        spec = teacher.action_spec
        if teacher.discrete:
            to_action: TensorDictModule = QValueModule(
                action_value_key=output_key,
                out_keys=["action", output_key, (PROTOPOOL_KEY, "chosen_logit")],
                spec=spec,
            )
        else:
            to_action = TensorDictModule(
                _ClampToSpec(spec.space.low, spec.space.high), in_keys=[output_key], out_keys=["action"]
            )
        super().__init__(teacher.encoder, head_module, to_action)
        self._config = {
            "num_prototypes": num_prototypes,
            "num_slots": num_slots,
            "activations": head.activations,
            "logits_key": list(logits_key) if isinstance(logits_key, tuple) else logits_key,
            "default_projection": projection is None,
        }
        self.action_spec = spec
        self.latent_key = teacher.latent_key
        self.output_key = output_key
        self.discrete = teacher.discrete

    @property
    def encoder(self) -> TensorDictModule:
        return self.module[0]

    @property
    def prototype_module(self) -> TensorDictModule:
        """The trainable part as a TensorDictModule reading the latent key."""
        return self.module[1]

    @property
    def head(self) -> PrototypeHead:
        return self.module[1].module

    def student_config(self) -> dict:
        """The constructor arguments (besides the teacher) that rebuild this student."""
        return dict(self._config)

    def save(self, path: str | Path) -> None:
        """Write the trainable head and its settings (not the teacher's encoder)."""
        save_checkpoint(
            {"kind": type(self).__name__, "config": self.student_config(), "head": self.head.state_dict()}, path
        )

    @classmethod
    def load(cls, path: str | Path, teacher: Teacher, projection: nn.Module | None = None) -> SharedPWNet:
        """Rebuild a student saved by :meth:`save` on top of ``teacher`` (in eval mode).

        A student trained with a custom φ needs the same ``projection`` module passed again.
        """
        ckpt = load_checkpoint(path, required=("kind", "config", "head"), what="student checkpoint")
        if ckpt["kind"] != cls.__name__:
            raise CheckpointError(f"{path} holds a {ckpt['kind']}, not a {cls.__name__}.")
        cfg = dict(ckpt["config"])
        if not cfg.pop("default_projection") and projection is None:
            raise CheckpointError(f"{path} was trained with a custom projection: pass projection= to load it.")
        key = cfg.pop("logits_key")
        student = cls(teacher, **cfg, projection=projection, logits_key=tuple(key) if isinstance(key, list) else key)
        try:
            student.head.load_state_dict(ckpt["head"])
        except RuntimeError as err:
            raise CheckpointError(
                f"{path} does not fit this teacher (latent {teacher.latent_dim}, {teacher.num_actions} actions): {err}"
            ) from err
        return student.eval()

    def train(self, mode: bool = True) -> SharedPWNet:
        super().train(mode)
        self.encoder.eval()  # frozen: BatchNorm/Dropout of the teacher never change mode
        return self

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
