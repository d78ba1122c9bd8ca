"""Shared-PW-Net as a TorchRL policy: frozen encoder → shared prototype pool → action."""

from __future__ import annotations

from collections.abc import Sequence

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
        )
        config = {
            "num_prototypes": num_prototypes,
            "num_slots": num_slots,
            "activations": head.activations,
            "default_projection": projection is None,
        }
        super().__init__(teacher, head, config, logits_key)
