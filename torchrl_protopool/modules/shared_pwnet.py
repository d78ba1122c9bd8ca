"""Shared-PW-Net as a TorchRL policy: frozen encoder → shared prototype pool → action."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import CheckpointError
from torchrl_protopool.modules.policy import StudentPolicy, default_activations
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["SharedPWNet", "default_size"]


def default_size(num_actions: int) -> tuple[int, int]:
    """The pool a Shared-PW-Net gets when none is given: ``P = max(8, 2·N)`` prototypes (two
    per action or action dimension, at least 8) and ``S = 2`` slots per action.

    Examples:
        >>> default_size(4), default_size(17)
        ((8, 2), (34, 2))
    """
    return max(8, 2 * num_actions), 2


class SharedPWNet(StudentPolicy):
    """Shared-PW-Net: a self-interpretable student policy distilled from ``teacher``.

    ``observation → latent`` (the teacher's frozen encoder) ``→ φ`` (projection) ``→``
    similarity to a shared pool of ``num_prototypes`` prototypes ``→`` per-action slots
    (``num_slots`` each, assigned by Gumbel-softmax while training, hard argmax in eval
    mode) ``→`` linear layer ``W`` ``→`` per-dimension activation (continuous) or logits
    (discrete) ``→ "action"`` in the env's own encoding.

    It is a :class:`~tensordict.nn.TensorDictSequential`, so it is a policy for
    :class:`~torchrl.collectors.Collector` and ``env.rollout`` as it is. Interpretable
    intermediates are written under ``("protopool", ...)``: ``similarity`` [M],
    ``sq_distance`` [M] (squared distances in φ space), ``slot_similarity`` [N, K], ``assignment`` [N, M, K].

    Args:
        teacher: the wrapped teacher (:func:`~torchrl_protopool.wrap_teacher`).
        num_prototypes: M, size of the shared prototype pool. Defaults to
            :func:`default_size`'s: ``max(8, 2·N)`` for N actions or action dimensions.
        num_slots: K, slots per action. Defaults to 2.

    Keyword Args:
        projection: φ; defaults to Linear(D, 50) → LayerNorm → ReLU → Linear(50, 50).
        activations: per action dimension, among ``tanh``, ``relu``, ``sigmoid``,
            ``identity`` (continuous teachers; default ``tanh`` on [-1, 1] dimensions,
            ``identity`` elsewhere). Discrete students output logits.
        logits_key: discrete students write their logits here. Defaults to ``"logits"``.
        train_prototypes: ``False`` keeps the prototypes where they are set (no training, no
            push): :meth:`from_latents` builds such a student on states a person chose.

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
        num_prototypes: int | None = None,
        num_slots: int | None = None,
        *,
        projection: nn.Module | None = None,
        activations: str | Sequence[str] | None = None,
        logits_key: NestedKey = keys.LOGITS,
        default_projection: bool = True,
        train_prototypes: bool = True,
    ) -> None:
        default_p, default_s = default_size(teacher.num_actions)
        num_prototypes = default_p if num_prototypes is None else num_prototypes
        num_slots = default_s if num_slots is None else num_slots
        if not default_projection and projection is None:
            raise CheckpointError("this student was trained with a custom projection: pass projection= to load it.")
        head = PrototypeHead(
            teacher.latent_dim,
            teacher.num_actions,
            num_prototypes,
            num_slots,
            projection=projection,
            activations=activations if activations is not None else default_activations(teacher),
            train_prototypes=train_prototypes,
        )
        config = {
            "num_prototypes": num_prototypes,
            "num_slots": num_slots,
            "activations": head.activations,
            "default_projection": projection is None,
        }
        if not train_prototypes:  # recorded only when set: the settings of earlier runs stay as they were
            config["train_prototypes"] = False
        super().__init__(teacher, head, config, logits_key)

    @classmethod
    def from_latents(
        cls,
        teacher: Teacher,
        latents: torch.Tensor,
        indices: Sequence[int] | None = None,
        num_slots: int | None = None,
        **kwargs: Any,
    ) -> SharedPWNet:
        """A Shared-PW-Net whose prototypes are the given states' latents, pinned
        (:meth:`~torchrl_protopool.modules.PrototypeHead.pin`; PW-Net's premise: a person
        chooses the prototypes). A :class:`~torchrl_protopool.Distiller` then trains the rest,
        φ, the assignment and W, and never moves the prototypes (no k-means, no push):
        ``DistillConfig(freeze_last=epochs)`` trains the assignment and W alone.
        :func:`~torchrl_protopool.training.from_states` takes dataset rows instead.

        Args:
            teacher: the wrapped teacher.
            latents: [M, D], one latent per prototype (the teacher's encoder's, for states it visited).
            indices: the dataset rows of those states (kept in ``head.prototype_index``), or ``None``.
            num_slots: K, slots per action (default 2).
            kwargs: as :class:`SharedPWNet`'s (``projection``, ``activations``, ...).

        Examples:
            >>> rows = [0, 40, 80, 120]
            >>> chosen = SharedPWNet.from_latents(teacher, dataset.latents(rows), rows, num_slots=2)
            >>> torch.equal(chosen.head.prototypes, dataset.latents(rows)), chosen.head.edits()["pinned"]
            (True, {0: 0, 1: 40, 2: 80, 3: 120})
        """
        latents = torch.as_tensor(latents, dtype=torch.float32)
        if latents.ndim != 2 or len(latents) < 1:
            raise ValueError(f"latents must be [M, D] with at least one row, got shape {tuple(latents.shape)}.")
        rows = [-1] * len(latents) if indices is None else [int(i) for i in indices]
        if len(rows) != len(latents):
            raise ValueError(f"{len(rows)} indices for {len(latents)} latents: give one dataset row per latent.")
        student = cls(teacher, len(latents), num_slots, train_prototypes=False, **kwargs)
        for m, (latent, row) in enumerate(zip(latents, rows, strict=True)):
            student.head.pin(m, latent, row)
        return student
