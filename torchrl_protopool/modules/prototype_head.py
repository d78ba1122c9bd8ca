"""The prototype head of Shared-PW-Net: a pool of prototypes shared by per-action slots.

Shapes: B states, D latent size, M prototypes, N actions (or action dimensions),
K slots per action.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.modules.similarity import (
    ACTIVATIONS,
    PerPrototypeProjection,
    activation,
    default_projection,
    log_similarity,
    pairwise_sq_distance,
)

__all__ = ["EDIT_BUFFERS", "EditError", "PrototypeHead"]


#: the buffers that hold a head's edits (:meth:`PrototypeHead.drop`, :meth:`~PrototypeHead.pin`,
#: :meth:`~PrototypeHead.fix_slot`); a checkpoint written before they existed loads without them
EDIT_BUFFERS = ("dropped", "pinned", "pinned_latents", "pinned_index", "fixed_slots")


class EditError(ProtopoolError, ValueError):
    """An edit of a prototype student that cannot be made (an index outside the pool, the
    dataset or the slots; every prototype dropped; not a prototype student): the message
    names the fix."""


class PrototypeHead(nn.Module):
    """Latent → prototype similarities → slot similarities → per-action output.

    The same head serves Shared-PW-Net and the PW-Net baselines; what differs is which
    parts are learned:

    - Shared-PW-Net: one shared φ, trainable prototypes, assignment learned by
      Gumbel-softmax, trainable W (all defaults).
    - PW-Net* / PW-Net**: ``fixed_assignment`` (each prototype owned by one action's slot).
    - PW-Net: a :class:`PerPrototypeProjection`, ``train_prototypes=False`` and a fixed
      ``fixed_weight`` W'.

    Args:
        latent_dim: size D of the teacher's latent.
        num_actions: N, discrete actions or continuous action dimensions.
        num_prototypes: M, the size of the prototype pool (≥ 1).
        num_slots: K, slots per action (≥ 1).
        projection: φ, applied to latents and prototypes alike; defaults to
            :func:`default_projection`; a :class:`PerPrototypeProjection` gives each
            prototype its own.
        activations: one name per action dimension (see :func:`activation`), or one name
            for all (``"identity"`` gives logits).

    Keyword Args:
        fixed_assignment: a [N, M, K] 0/1 tensor; an all-zero column is an empty slot.
        fixed_weight: a [N, N·K] W' that does not train.
        train_prototypes: ``False`` keeps the prototypes where they are set.

    Forward returns ``(output [B, N], similarity [B, M], sq_distance [B, M],
    slot_similarity [B, N, K], assignment [B, N, M, K])``; the assignment is the same for
    every state (an expanded view): with a learned assignment, a Gumbel-softmax sample in
    training mode and the hard argmax over prototypes in eval mode.

    Ablation: :attr:`prototype_mask` (``None``, the default, removes nothing) multiplies the
    similarities before the slot sums; :meth:`ablated` sets it for a block.

    Edits, kept in the head's state (so :meth:`~torchrl_protopool.StudentPolicy.save` /
    ``load`` carry them; a checkpoint from before they existed loads with none):

    - :meth:`drop`: a dropped prototype passes nothing to any slot (its similarity is 0, as
      under :meth:`ablated`). With a learned assignment, each slot's assignment is renormalised
      over the prototypes left (the Gumbel-softmax and the argmax skip the dropped ones), so a
      slot that held one re-picks its best remaining prototype; with a fixed assignment such a
      slot is left empty.
    - :meth:`pin`: the prototype acts at the given latent whatever its parameter holds; a
      training step, a push or a re-initialisation that moved it is undone at the next mode
      switch (``train()`` / ``eval()``) and by :meth:`reset_parameters`.
    - :meth:`fix_slot`: slot (n, k) holds the given prototype, in training and acting alike.

    A head without edits computes exactly what it did before edits existed. Edit through these
    methods (or ``load_state_dict``): they keep the flag the forward checks, a write into the
    buffers does not.
    """

    def __init__(
        self,
        latent_dim: int,
        num_actions: int,
        num_prototypes: int,
        num_slots: int,
        projection: nn.Module | None = None,
        activations: str | Sequence[str] = "identity",
        *,
        fixed_assignment: torch.Tensor | None = None,
        fixed_weight: torch.Tensor | None = None,
        train_prototypes: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (("num_prototypes", num_prototypes), ("num_slots", num_slots), ("num_actions", num_actions)):
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"{name} must be an int, got {value!r} ({type(value).__name__}).")
        if num_prototypes < 1 or num_slots < 1 or num_actions < 1:
            raise ValueError(
                f"need at least one prototype, slot and action; got M={num_prototypes}, K={num_slots}, N={num_actions}."
            )
        names = [activations] * num_actions if isinstance(activations, str) else list(activations)
        if len(names) != num_actions:
            raise ValueError(
                f"activations must be one of {sorted(ACTIVATIONS)} (or 'tanh:LOW:HIGH') per action dimension "
                f"({num_actions}); got {list(names)}."
            )
        self._activation_fns = [activation(a) for a in names]
        self.latent_dim, self.num_actions = latent_dim, num_actions
        self.num_prototypes, self.num_slots = num_prototypes, num_slots
        self.activations = names
        self.train_prototypes = train_prototypes
        self.projection = projection if projection is not None else default_projection(latent_dim)
        self.prototypes = nn.Parameter(torch.empty(num_prototypes, latent_dim), requires_grad=train_prototypes)
        own = torch.block_diag(*[torch.ones(1, num_slots)] * num_actions)
        self.register_buffer("own_slots", own)  # [N, N*K], 1 where a slot belongs to the action
        if fixed_assignment is None:
            self.assignment_logits = nn.Parameter(torch.empty(num_actions, num_prototypes, num_slots))
        else:
            if tuple(fixed_assignment.shape) != (num_actions, num_prototypes, num_slots):
                raise ValueError(
                    f"fixed_assignment must be [N={num_actions}, M={num_prototypes}, K={num_slots}], "
                    f"got {tuple(fixed_assignment.shape)}."
                )
            self.assignment_logits = None
            self.register_buffer("fixed_assignment", fixed_assignment.float().clone())
        if fixed_weight is None:
            self.weight = nn.Parameter(own.clone())
        else:
            if tuple(fixed_weight.shape) != tuple(own.shape):
                raise ValueError(
                    f"fixed_weight must be [N, N·K] = {tuple(own.shape)}, got {tuple(fixed_weight.shape)}."
                )
            self.register_buffer("weight", fixed_weight.float().clone())
        self.register_buffer("gumbel_scale", torch.tensor(1.0))
        self.register_buffer("gumbel_tau", torch.tensor(1.0))
        # dataset index of the state each prototype was last pushed onto (-1: never)
        self.register_buffer("prototype_index", torch.full((num_prototypes,), -1, dtype=torch.long))
        #: factors the similarities are multiplied by before the slot sums, [M] or one row per
        #: state of the forward's batch [B, M]: 0 removes a prototype from every slot holding it
        #: (see :meth:`ablated`). ``None``: nothing removed. Not a buffer: never saved or loaded.
        self.prototype_mask: torch.Tensor | None = None
        self._register_edit_buffers()
        self.reset_parameters()

    def _register_edit_buffers(self) -> None:
        """The persistent edit buffers (:data:`EDIT_BUFFERS`), empty: nothing dropped, pinned or fixed."""
        m, d = self.num_prototypes, self.latent_dim
        self.register_buffer("dropped", torch.zeros(m, dtype=torch.bool))
        self.register_buffer("pinned", torch.zeros(m, dtype=torch.bool))
        self.register_buffer("pinned_latents", torch.zeros(m, d))
        # dataset row of the state each pinned prototype is held at (-1: a latent of no row)
        self.register_buffer("pinned_index", torch.full((m,), -1, dtype=torch.long))
        # the prototype each slot is fixed to, [N, K] (-1: the assignment decides)
        self.register_buffer("fixed_slots", torch.full((self.num_actions, self.num_slots), -1, dtype=torch.long))
        self._edited = False

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Prototypes ~ N(0, 1), assignment logits xavier-normal (as the reference), a
        trainable W = 1 on each action's own slots and 0 elsewhere, φ re-initialised by its
        own layers. Fixed parts (prototypes, W', a fixed assignment) stay as given."""
        if self.train_prototypes:
            nn.init.normal_(self.prototypes)
            self.prototype_index.fill_(-1)
        if self.assignment_logits is not None:
            nn.init.xavier_normal_(self.assignment_logits)
        if isinstance(self.weight, nn.Parameter):
            self.weight.copy_(self.own_slots)
        for m in self.projection.modules():
            if hasattr(m, "reset_parameters"):
                m.reset_parameters()
        self._apply_pins()

    def freeze_representation(self, frozen: bool) -> None:
        """Freeze (or unfreeze) the prototypes and φ; prototypes built fixed stay fixed."""
        self.prototypes.requires_grad_(self.train_prototypes and not frozen)
        for p in self.projection.parameters():
            p.requires_grad_(not frozen)

    def set_gumbel(self, scale: float, tau: float) -> None:
        """Set the Gumbel-softmax logit scale and temperature (see ``GumbelSchedule``)."""
        self.gumbel_scale.fill_(scale)
        self.gumbel_tau.fill_(tau)

    def assignment(self) -> torch.Tensor:
        """[N, M, K] weights of each prototype in each slot (sums to 1 over M, or 0 for
        an empty slot of a fixed assignment)."""
        if self.assignment_logits is None:
            return self._edited_fixed_assignment() if self._edited else self.fixed_assignment
        if self.training:
            logits = self._left_logits()
            # F.gumbel_softmax's arithmetic, with a tensor temperature so that it runs under vmap
            gumbels = -torch.empty_like(logits).exponential_().log()
            soft = ((logits * self.gumbel_scale + gumbels) / self.gumbel_tau).softmax(1)
            return self._with_fixed_slots(soft) if self._edited else soft
        return self._acting_cache("assignment", self._assignment_inputs(), self._hard_assignment)

    def _hard_assignment(self) -> torch.Tensor:
        hard = F.one_hot(self._left_logits().argmax(1), self.num_prototypes).transpose(1, 2).float()
        return self._with_fixed_slots(hard) if self._edited else hard

    def assigned_prototypes(self) -> torch.Tensor:
        """[N, K] index of the prototype each slot holds at evaluation (-1: empty slot)."""
        if self.assignment_logits is None:
            fixed = self._edited_fixed_assignment() if self._edited else self.fixed_assignment
            return torch.where(fixed.sum(1) > 0, fixed.argmax(1), -1)
        held = self._left_logits().argmax(1)
        return torch.where(self.fixed_slots >= 0, self.fixed_slots, held) if self._edited else held

    # -- edits -----------------------------------------------------------------------------------

    @property
    def edited(self) -> bool:
        """Whether any prototype is dropped or pinned, or any slot fixed."""
        return self._edited

    def _refresh_edited(self) -> None:
        self._edited = bool(self.dropped.any() or self.pinned.any() or (self.fixed_slots >= 0).any())

    def _check_prototype(self, prototype: int, what: str) -> int:
        m = self.num_prototypes
        if isinstance(prototype, bool) or not 0 <= int(prototype) < m:
            raise EditError(f"{what}: prototype {prototype!r} is outside the pool: give an index in [0, {m}).")
        return int(prototype)

    @torch.no_grad()
    def drop(self, prototypes: Sequence[int]) -> None:
        """Drop ``prototypes``: they pass nothing to any slot from now on (see the class notes).

        Args:
            prototypes: indices in [0, M).

        Examples:
            >>> head = student.head.eval()
            >>> head.drop([3])
            >>> bool((head.assigned_prototypes() == 3).any()), head(torch.randn(2, head.latent_dim))[1][:, 3].tolist()
            (False, [0.0, 0.0])
        """
        index = [self._check_prototype(p, "drop") for p in prototypes]
        held = set(self.fixed_slots[self.fixed_slots >= 0].tolist())
        if held & set(index):
            raise EditError(
                f"drop: prototype(s) {sorted(held & set(index))} hold a fixed slot: fix that slot to another "
                "prototype first, or do not drop them."
            )
        if len(set(index) | set(self.dropped.nonzero().reshape(-1).tolist())) >= self.num_prototypes:
            raise EditError(
                f"drop: dropping every prototype of the pool ({self.num_prototypes}) leaves the student nothing to "
                "act on: keep at least one."
            )
        self.dropped[index] = True
        self._refresh_edited()

    @torch.no_grad()
    def pin(self, prototype: int, latent: torch.Tensor, index: int = -1) -> None:
        """Hold ``prototype`` at ``latent`` (a state's latent): it acts there from now on,
        and no training, push or re-initialisation moves it (see the class notes).

        Args:
            prototype: an index in [0, M).
            latent: [D], the latent it is held at.
            index: the dataset row of that state (-1: none), kept in :attr:`prototype_index`.

        Examples:
            >>> head = student.head
            >>> state = torch.randn(head.latent_dim)
            >>> head.pin(2, state, index=7)
            >>> _ = head.train(); _ = head.eval()
            >>> torch.equal(head.prototypes[2], state), head.prototype_index[2].item()
            (True, 7)
        """
        m = self._check_prototype(prototype, "pin")
        if self.dropped[m]:
            raise EditError(f"pin: prototype {m} is dropped: pin another one, or do not drop it.")
        latent = torch.as_tensor(latent).reshape(-1)
        if latent.numel() != self.latent_dim:
            raise EditError(
                f"pin: a latent of size {latent.numel()} for a head of latent_dim={self.latent_dim}: give the latent "
                "of a state of this student's teacher."
            )
        self.pinned[m] = True
        self.pinned_latents[m] = latent.to(self.pinned_latents)
        self.pinned_index[m] = int(index)
        self._refresh_edited()
        self._apply_pins()

    @torch.no_grad()
    def fix_slot(self, action: int, slot: int, prototype: int) -> None:
        """Fix slot ``slot`` of action ``action`` to ``prototype``, whatever the assignment says.

        Args:
            action: an index in [0, N).
            slot: an index in [0, K).
            prototype: an index in [0, M), not dropped; -1 frees the slot (the assignment decides again).

        Examples:
            >>> head = student.head
            >>> head.fix_slot(1, 0, 5)
            >>> head.assigned_prototypes()[1, 0].item()
            5
        """
        n, k = self.num_actions, self.num_slots
        if isinstance(action, bool) or isinstance(slot, bool) or not (0 <= int(action) < n and 0 <= int(slot) < k):
            raise EditError(
                f"fix: slot ({action}, {slot}) is not one of this head's: give an action in [0, {n}) and a slot in "
                f"[0, {k})."
            )
        if prototype == -1:
            self.fixed_slots[int(action), int(slot)] = -1
            self._refresh_edited()
            return
        m = self._check_prototype(prototype, "fix")
        if self.dropped[m]:
            raise EditError(f"fix: prototype {m} is dropped: fix the slot to a prototype that is kept.")
        self.fixed_slots[int(action), int(slot)] = m
        self._refresh_edited()

    @torch.no_grad()
    def clear_edits(self) -> None:
        """Undo every edit: nothing dropped, pinned or fixed (a pinned prototype stays where it is)."""
        self.dropped.fill_(False)
        self.pinned.fill_(False)
        self.pinned_latents.zero_()
        self.pinned_index.fill_(-1)
        self.fixed_slots.fill_(-1)
        self._refresh_edited()

    def edits(self) -> dict:
        """The head's edits as JSON values: ``dropped`` [prototype], ``pinned`` {prototype:
        dataset row or -1}, ``fixed`` {"action:slot": prototype}."""
        fixed = (self.fixed_slots >= 0).nonzero().tolist()
        return {
            "dropped": self.dropped.nonzero().reshape(-1).tolist(),
            "pinned": {int(m): int(self.pinned_index[m]) for m in self.pinned.nonzero().reshape(-1).tolist()},
            "fixed": {f"{n}:{k}": int(self.fixed_slots[n, k]) for n, k in fixed},
        }

    @torch.no_grad()
    def _apply_pins(self) -> None:
        """Put the pinned prototypes' parameter rows and ``prototype_index`` back on their pins."""
        if not self._edited or not self.pinned.any():
            return
        rows = self.pinned
        if not torch.equal(self.prototypes[rows], self.pinned_latents[rows]):  # a write renews acting caches
            self.prototypes[rows] = self.pinned_latents[rows].to(self.prototypes)
        self.prototype_index[rows] = self.pinned_index[rows]

    def _left_logits(self) -> torch.Tensor:
        """The assignment logits, −inf on dropped prototypes (a slot picks among those left)."""
        if not self._edited or not self.dropped.any():
            return self.assignment_logits
        return self.assignment_logits.masked_fill(self.dropped[None, :, None], -float("inf"))

    def _with_fixed_slots(self, assign: torch.Tensor) -> torch.Tensor:
        """``assign`` [N, M, K] with each fixed slot one-hot on its prototype."""
        fixed = self.fixed_slots
        one_hot = F.one_hot(fixed.clamp_min(0), self.num_prototypes).transpose(1, 2).to(assign)
        return torch.where((fixed >= 0)[:, None, :], one_hot, assign)

    def _edited_fixed_assignment(self) -> torch.Tensor:
        """A fixed assignment less the dropped prototypes (their slots empty), fixed slots set."""
        kept = self.fixed_assignment * (~self.dropped).to(self.fixed_assignment)[None, :, None]
        return self._with_fixed_slots(kept)

    def _assignment_inputs(self) -> tuple[torch.Tensor, ...]:
        """What the acting assignment depends on: the logits (or fixed assignment), and the edits."""
        source = self.assignment_logits if self.assignment_logits is not None else self.fixed_assignment
        return (source, self.dropped, self.fixed_slots) if self._edited else (source,)

    def _prototype_values(self) -> torch.Tensor:
        """[M, D] the prototypes the head computes with: the pinned ones at their pins."""
        if not self._edited or not self.pinned.any():
            return self.prototypes
        return torch.where(self.pinned[:, None], self.pinned_latents.to(self.prototypes), self.prototypes)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:  # fmt: skip
        # a checkpoint written before edits existed: load it with none (the buffers' empty values)
        for name in EDIT_BUFFERS:
            state_dict.setdefault(prefix + name, getattr(self, name).clone())
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self._refresh_edited()

    @contextmanager
    def ablated(self, prototypes: Sequence[int] | torch.Tensor) -> Iterator[PrototypeHead]:
        """Within the block, the head acts without ``prototypes``: their similarities are
        multiplied by 0 before the slot sums, so a slot holding one passes nothing on (and the
        returned similarity is 0 there). On exit the previous :attr:`prototype_mask` is back.

        Args:
            prototypes: indices ``[k]``, removed for every state, or ``[B, k]``, removed per
                state of each forward's batch of B states (e.g. each decision's own top k).

        Examples:
            >>> head = student.head.eval()
            >>> latent = torch.randn(5, head.latent_dim)
            >>> with head.ablated([0, 3]):
            ...     similarity = head(latent)[1]
            >>> similarity[:, [0, 3]].abs().sum().item(), head.prototype_mask is None
            (0.0, True)
        """
        index = torch.as_tensor(prototypes, dtype=torch.long).cpu()  # the mask moves to the states' device
        m = self.num_prototypes
        if index.ndim == 0 or (index.numel() and not (0 <= int(index.min()) and int(index.max()) < m)):
            raise IndexError(f"prototypes to ablate must be a list of indices in [0, {m}), got {prototypes!r}.")
        mask = torch.ones(*index.shape[:-1], m).scatter_(-1, index, 0.0)
        previous = self.prototype_mask
        self.prototype_mask = mask if previous is None else previous.to(mask) * mask
        try:
            yield self
        finally:
            self.prototype_mask = previous

    def _masked(self, sim: torch.Tensor) -> torch.Tensor:
        """``sim`` [B, M] times :attr:`prototype_mask` (on ``sim``'s device and dtype)."""
        mask = self.prototype_mask.to(sim)
        if mask.ndim > 1:
            mask = mask.reshape(-1, self.num_prototypes)
            if mask.shape[0] not in (1, sim.shape[0]):
                raise ValueError(
                    f"prototype_mask has {mask.shape[0]} rows for a batch of {sim.shape[0]} states: "
                    "give one row per state, or a [M] mask for all."
                )
        return sim * mask

    def sq_distance(self, latent: torch.Tensor) -> torch.Tensor:
        """[B, M] squared L2 distances in φ space between states and prototypes."""
        if isinstance(self.projection, PerPrototypeProjection):
            return self.projection.sq_distance(latent, self._prototype_values())
        return pairwise_sq_distance(self.projection(latent), *self._projected_prototypes())

    def train(self, mode: bool = True) -> PrototypeHead:
        self.__dict__.pop("_acting", None)  # a mode switch drops what acting cached
        self._apply_pins()  # a push or an optimiser step since the last switch may have moved them
        return super().train(mode)

    def _acting_cache(self, name: str, inputs: tuple[torch.Tensor, ...], compute) -> torch.Tensor:
        """``compute()``, kept while acting (eval mode, no gradient) until one of ``inputs``
        changes: φ(prototypes) and the hard assignment then cost a policy step nothing (half
        of the head's layers at batch 1). Any in-place change (training, a push,
        ``load_state_dict``) bumps a tensor version and renews it, as does a mode switch; an
        edit through ``.data`` bumps no version: call ``eval()`` after it."""
        if self.training or torch.is_grad_enabled():
            return compute()
        key = tuple((id(t), t._version) for t in inputs)
        cache = self.__dict__.setdefault("_acting", {})
        if name not in cache or cache[name][0] != key:
            cache[name] = (key, compute())
        return cache[name][1]

    def _slot_matrix(self, assign: torch.Tensor) -> torch.Tensor:
        """``assign`` [N, M, K] as the [M, N·K] matrix of the slots' product, cached while acting."""
        n, m, k = assign.shape
        inputs = self._assignment_inputs()
        return self._acting_cache("slot_matrix", inputs, lambda: assign.transpose(0, 1).reshape(m, n * k))

    def _projected_prototypes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """φ(prototypes) and their squared norms, cached while acting (see :meth:`_acting_cache`)."""
        pins = (self.pinned, self.pinned_latents) if self._edited else ()
        inputs = (self.prototypes, *pins, *self.projection.parameters())
        return self._acting_cache("prototypes", inputs, self._project_prototypes)

    def _project_prototypes(self) -> tuple[torch.Tensor, torch.Tensor]:
        projected = self.projection(self._prototype_values())
        return projected, projected.pow(2).sum(-1)

    def forward(self, latent: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(
                f"latent of size {latent.shape[-1]} given to a head built for latent_dim="
                f"{self.latent_dim}: build the student from the same teacher/encoder as the data."
            )
        batch = latent.shape[:-1]
        flat = latent.reshape(-1, self.latent_dim)
        sq_dist = self.sq_distance(flat)
        sim = log_similarity(sq_dist)
        if self.prototype_mask is not None:  # an ablation (see ablated); the default path is untouched
            sim = self._masked(sim)
        if self._edited and self.dropped.any():  # a dropped prototype passes nothing on
            sim = sim * (~self.dropped).to(sim)
        assign = self.assignment()
        n, _, k = assign.shape
        # einsum("bm,nmk->bnk") as one matmul: einsum's own dispatch costs more than the product
        slot_sim = (sim @ self._slot_matrix(assign)).reshape(-1, n, k)
        out = slot_sim.flatten(1) @ self.weight.T
        if any(a != "identity" for a in self.activations):  # logits need no per-dimension pass
            out = torch.stack([fn(out[:, i]) for i, fn in enumerate(self._activation_fns)], -1)
        return (
            out.reshape(*batch, self.num_actions),
            sim.reshape(*batch, -1),
            sq_dist.reshape(*batch, -1),
            slot_sim.reshape(*batch, self.num_actions, self.num_slots),
            assign.expand(*batch, *assign.shape),
        )
