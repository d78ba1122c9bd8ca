"""The distillation objective of Shared-PW-Net as a TorchRL ``LossModule``."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import vmap
from torchrl.objectives.common import LossModule

from torchrl_protopool import keys
from torchrl_protopool.modules.policy import StudentPolicy
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.teacher import action_index

__all__ = ["DEFAULT_CLUSTER_COEFFS", "PrototypeDistillationLoss", "slot_orthogonality"]

Distill = Literal["ce", "kl", "mse"]
Reduction = Literal["mean", "sum", "none"]


def slot_orthogonality(assignment: torch.Tensor) -> torch.Tensor:
    """Mean pairwise cosine similarity between the slots of the same action.

    ``assignment`` is [N, M, K]; each slot is a distribution over the M prototypes and
    the cosine is taken over that prototype axis (ProtoPool / the paper's Eq. 7; the
    reference code takes it over the slot axis, between prototypes). The mean runs over
    the N·K·(K−1) ordered pairs of distinct slots; 0 for a single slot.
    """
    n, _, k = assignment.shape
    if k < 2:
        return assignment.new_zeros(())
    unit = F.normalize(assignment, dim=1)
    cos = torch.einsum("nmk,nml->nkl", unit, unit)
    off_diagonal = cos.sum() - cos.diagonal(dim1=1, dim2=2).sum()
    return off_diagonal / (n * k * (k - 1))


#: ``(cluster, separation)`` coefficients by kind of student: a tenth of the paper's Pong
#: values (0.008 / 0.0008) for both. The cluster term is worth up to 0.008 × 11.5 (the
#: similarity's ceiling) whatever the teacher, while the distillation term ends near 0.001
#: (a continuous student's MSE) or 0.05 (a discrete one's cross-entropy): with the paper's
#: values it outweighed the distillation (the benchmarks page has the comparison).
DEFAULT_CLUSTER_COEFFS: dict[str, tuple[float, float]] = {
    "discrete": (0.0008, 0.00008),
    "continuous": (0.0008, 0.00008),
}


class PrototypeDistillationLoss(LossModule):
    """Distil a teacher into a prototype student (Shared-PW-Net and the PW-Net family).

    Terms, each already multiplied by its coefficient (so their sum is the total loss):

    - ``loss_distill``: MSE to the teacher's action (continuous); cross-entropy against
      the teacher's action, or KL(teacher ‖ student) to the teacher's logits with
      ``distill="kl"`` (discrete).
    - ``loss_orthogonality``: :func:`slot_orthogonality` of the slot assignment.
    - ``loss_cluster``: per state, minus its similarity to the nearest prototype assigned
      to its action (pulls states towards their own prototypes).
    - ``loss_separation``: per state, its similarity to the nearest prototype *not*
      assigned to its action (pushes states away from the others). These are ProtoPool's
      terms with the directions ProtoPool intends. ProtoPool writes them on distances that
      its sigmoid features bound; φ here is unbounded, so on raw distances the separation
      term diverges (measured: PW-Net* blew up within two epochs), and they are taken on the
      bounded, monotone similarity instead. The reference code plugs similarities into the
      distance formulas, which inverts both terms: it pushes states away from their own
      prototypes.
    - ``loss_l1``: L1 norm of W's weights from a slot to an action it does not belong to.

    A state's action is the teacher's action (discrete), or for continuous teachers the
    dimension with the largest |action| relative to that dimension's mean |action| in the
    batch.

    Args:
        student: a :class:`~torchrl_protopool.SharedPWNet`, a baseline (``PWNet``,
            ``PWNetStar``, ``BCMLP``: the latter gets ``loss_distill`` only), or the
            ``prototype_module`` of one. A list of students of the same architecture
            trains them all at once (independent seeds): their parameters are stacked,
            the forward takes a ``[num_members, batch]`` tensordict and is vmapped, and
            every term has shape ``[num_members]`` (sum them to backpropagate).

    Keyword Args:
        distill: ``"ce"`` or ``"kl"`` (discrete), ``"mse"`` (continuous). Defaults to
            ``"ce"`` / ``"mse"``.
        orthogonality_coeff: defaults to 1.0 (the paper).
        cluster_coeff: defaults to 0.0008, a tenth of the paper's Pong setting (see
            :data:`~torchrl_protopool.objectives.DEFAULT_CLUSTER_COEFFS`).
        separation_coeff: defaults to 0.00008, a tenth of the paper's.
        l1_coeff: defaults to 1e-5.
        reduction: how the per-state terms (``loss_distill``, ``loss_cluster``,
            ``loss_separation``) reduce over the batch: ``"mean"`` (default), ``"sum"``, or
            ``"none"`` (one value per state; the assignment terms stay scalars).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_protopool import PrototypeDistillationLoss, SharedPWNet, make_env, wrap_teacher
        >>> from torchrl_protopool.teachers import load_demo_teacher
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> loss_fn = PrototypeDistillationLoss(SharedPWNet(teacher, 8, 2))
        >>> batch = teacher.label(env.rollout(16, teacher.actor))  # latents and the teacher's labels
        >>> losses = loss_fn(batch)
        >>> sorted(losses.keys()) == sorted(loss_fn.out_keys)
        True
        >>> sum(losses.values()).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            teacher_action: the teacher's action (label). Defaults to ``("teacher", "action")``.
            teacher_logits: the teacher's logits, for ``distill="kl"``. Defaults to
                ``("teacher", "logits")``.
            output: the student's logits / pre-clamp action. Defaults to the student's.
            similarity: state–prototype similarities. Defaults to ``("protopool", "similarity")``.
            assignment: slot assignment. Defaults to ``("protopool", "assignment")``.
        """

        teacher_action: NestedKey = keys.TEACHER_ACTION
        teacher_logits: NestedKey = keys.TEACHER_LOGITS
        output: NestedKey = keys.LOGITS
        similarity: NestedKey = keys.SIMILARITY
        assignment: NestedKey = keys.ASSIGNMENT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    student_network: TensorDictModule
    student_network_params: TensorDictParams
    # LossModule's own getattr serves it as a detached view of the parameters (no copy is
    # made: there is no target network); convert_to_functional asks that it be declared
    target_student_network_params: TensorDictParams

    def __init__(
        self,
        student: StudentPolicy | TensorDictModule | Sequence[StudentPolicy],
        *,
        distill: Distill | None = None,
        orthogonality_coeff: float = 1.0,
        cluster_coeff: float | None = None,
        separation_coeff: float | None = None,
        l1_coeff: float = 1e-5,
        reduction: Reduction = "mean",
    ) -> None:
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
        self.reduction = reduction
        members = list(student) if isinstance(student, (list, tuple)) else None
        if members is not None:
            if not members:
                raise ValueError("give at least one student.")
            student = members[0]
        network = student.prototype_module if isinstance(student, StudentPolicy) else student
        self.discrete = student.discrete if isinstance(student, StudentPolicy) else distill != "mse"
        distill = distill or ("ce" if self.discrete else "mse")
        if distill not in (("ce", "kl") if self.discrete else ("mse",)):
            kind = "discrete" if self.discrete else "continuous"
            raise ValueError(f"distill={distill!r} does not apply to a {kind} student.")
        self.distill = distill
        cluster, separation = DEFAULT_CLUSTER_COEFFS["discrete" if self.discrete else "continuous"]
        self.coeffs = {
            "orthogonality": orthogonality_coeff,
            "cluster": cluster if cluster_coeff is None else cluster_coeff,
            "separation": separation if separation_coeff is None else separation_coeff,
            "l1": l1_coeff,
        }
        # heads without prototypes (BC-MLP) get the distillation term only
        self.has_prototypes = isinstance(network.module, PrototypeHead)
        self.num_members = None if members is None else len(members)
        if members is None:
            self.convert_to_functional(network, "student_network")
        else:  # the members' parameters stacked along a leading dim, as TorchRL's ensembles
            # vmapped calls swap the stacked parameters in and out of the first module, which
            # becomes the functional template: a copy, so that the members' own are left alone
            modules = [copy.deepcopy(members[0].prototype_module)] + [m.prototype_module for m in members[1:]]
            self.convert_to_functional(modules, "student_network", expand_dim=len(members))
        self.set_keys(output=network.out_keys[0])
        if self.has_prototypes:
            self.register_buffer("off_action", 1.0 - network.module.own_slots)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def out_keys(self) -> list[str]:
        """The terms :meth:`forward` returns: ``loss_distill`` alone for a head without
        prototypes (BC-MLP), all five otherwise."""
        if not self.has_prototypes:
            return ["loss_distill"]
        return ["loss_distill", "loss_orthogonality", "loss_cluster", "loss_separation", "loss_l1"]

    def _reduce(self, per_state: torch.Tensor) -> torch.Tensor:
        if self.reduction == "mean":
            return per_state.mean()
        return per_state.sum() if self.reduction == "sum" else per_state

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [*self.student_network.in_keys, self.tensor_keys.teacher_action]
        return keys + ([self.tensor_keys.teacher_logits] if self.distill == "kl" else [])

    def _distill(self, output: torch.Tensor, target: torch.Tensor, teacher_logits: torch.Tensor | None) -> torch.Tensor:
        """The distillation term; ``"mean"`` keeps torch's own batch reductions (batch-mean
        MSE, cross-entropy, ``batchmean`` KL), the others reduce the per-state values."""
        mean = self.reduction == "mean"
        if self.distill == "mse":
            if mean:
                return F.mse_loss(output, target.to(output.dtype))
            per_state = F.mse_loss(output, target.to(output.dtype), reduction="none").mean(-1)
        elif self.distill == "kl":
            # KL(teacher || student) from ops that batch: F.kl_div has no vmap batching rule (the
            # stacked seeds would fall back to a per-member loop); the same values, bit for bit
            teacher_logp = teacher_logits.log_softmax(-1)
            terms = teacher_logp.exp() * (teacher_logp - output.log_softmax(-1))
            if mean:  # F.kl_div's "batchmean"
                return terms.sum() / output.shape[0]
            per_state = terms.sum(-1)
        else:
            if mean:
                return F.cross_entropy(output, action_index(target))
            per_state = F.cross_entropy(output, action_index(target), reduction="none")
        return self._reduce(per_state)

    def _state_actions(self, target: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            return action_index(target)
        magnitude = target.abs()
        return (magnitude / magnitude.mean(0).clamp_min(1e-8)).argmax(-1)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.num_members is None:
            return TensorDict(self.losses(*self._read(tensordict)), batch_size=[])
        if tensordict.batch_dims < 2 or tensordict.shape[0] != self.num_members:
            raise ValueError(
                f"this loss trains {self.num_members} students at once: give it a [{self.num_members}, batch] "
                f"tensordict (one batch per student), got batch size {tuple(tensordict.shape)}."
            )
        # one vmapped call for all members: each its own parameters, batch and Gumbel noise
        return vmap(self._member_losses, (0, 0), randomness="different")(tensordict, self.student_network_params)

    def _read(self, td: TensorDictBase) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor | None]:
        inputs = [td.get(key) for key in self.student_network.in_keys]
        logits = td.get(self.tensor_keys.teacher_logits) if self.distill == "kl" else None
        return inputs, td.get(self.tensor_keys.teacher_action), logits

    def _member_losses(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        with params.to_module(self.student_network):  # this member's slice of the stacked parameters
            return TensorDict(self.losses(*self._read(tensordict)), batch_size=[])

    def losses(
        self, inputs: list[torch.Tensor], target: torch.Tensor, teacher_logits: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The terms from tensors: the head's inputs (e.g. ``[latent]``), the teacher's
        action and, for ``distill="kl"``, its logits. :meth:`forward` reads them from a
        tensordict; a training loop holding plain tensors calls this directly and builds no
        tensordict per step (one student; the stacked members go through :meth:`forward`)."""
        net = self.student_network
        # the head's nn.Module itself: the loss needs its tensors, not a tensordict
        outputs = net.module(*inputs)
        outputs = dict(zip(net.out_keys, outputs if isinstance(outputs, tuple) else (outputs,), strict=True))
        distill = self._distill(outputs[self.tensor_keys.output], target, teacher_logits)
        if not self.has_prototypes:
            return {"loss_distill": distill}
        sim = outputs[self.tensor_keys.similarity]
        assignment = outputs[self.tensor_keys.assignment]
        assignment = assignment.reshape(-1, *assignment.shape[-3:])[0]  # the same for every state
        # prototypes present in any slot of each action: [N, M], soft while training
        present = assignment.sum(-1).clamp(max=1.0)[self._state_actions(target)]
        c = self.coeffs
        return {
            "loss_distill": distill,
            "loss_orthogonality": c["orthogonality"] * slot_orthogonality(assignment),
            "loss_cluster": c["cluster"] * self._reduce(-(sim * present).max(-1).values),
            "loss_separation": c["separation"] * self._reduce((sim * (1 - present)).max(-1).values),
            "loss_l1": c["l1"] * (net.module.weight * self.off_action).abs().sum(),
        }
