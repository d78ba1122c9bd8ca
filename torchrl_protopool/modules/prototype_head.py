"""The prototype head of Shared-PW-Net: a pool of prototypes shared by per-action slots.

Shapes: B states, D latent size, M prototypes, N actions (or action dimensions),
K slots per action.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "ACTIVATIONS",
    "PerPrototypeProjection",
    "PrototypeHead",
    "activation",
    "default_projection",
    "log_similarity",
    "pairwise_sq_distance",
    "pass_through_relu",
]


def pass_through_relu(x: torch.Tensor) -> torch.Tensor:
    """``relu(x)`` exactly, with the identity's gradient where it clamps.

    A plain ReLU output that goes negative on every state (a push of the prototypes can send it
    there) gets no gradient again and stays at zero for good: on CarRacing, 6 of 10 seeds of
    a student ended with gas (or brake) dead at 0 and a car that never moves. Passed through,
    an MSE target above zero pulls the output back, and a target of zero gives no gradient
    (the clamped output already equals it)."""
    return x + (x.clamp(min=0) - x).detach()


ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "identity": lambda x: x,
    "tanh": torch.tanh,
    "relu": pass_through_relu,
    "sigmoid": torch.sigmoid,
}


def activation(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """The function of an output activation: a name of :data:`ACTIVATIONS`, or
    ``"tanh:LOW:HIGH"``, a tanh scaled onto the box [LOW, HIGH] (an action dimension with
    finite bounds other than [-1, 1], e.g. a TD3 actor's ±0.4)."""
    if name in ACTIVATIONS:
        return ACTIVATIONS[name]
    kind, *bounds = name.split(":")
    try:
        low, high = (float(b) for b in bounds)
    except ValueError:
        low = high = None
    if kind != "tanh" or low is None or not low < high:
        raise ValueError(
            f"unknown activation {name!r}: activations are one of {sorted(ACTIVATIONS)} or 'tanh:LOW:HIGH' "
            "(LOW < HIGH) per action dimension."
        )
    half, middle = (high - low) / 2, (high + low) / 2
    return lambda x: middle + half * torch.tanh(x)


def default_projection(latent_dim: int, hidden: int = 50) -> nn.Sequential:
    """φ of the paper: Linear(D, 50) → per-row normalisation → ReLU → Linear(50, 50).

    The reference applies ``InstanceNorm1d(50)`` to (B, 50) rows, which normalises each row
    over its own features: that is a LayerNorm without affine parameters.
    """
    return nn.Sequential(
        nn.Linear(latent_dim, hidden),
        nn.LayerNorm(hidden, elementwise_affine=False),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
    )


def pairwise_sq_distance(x: torch.Tensor, y: torch.Tensor, y_sq: torch.Tensor | None = None) -> torch.Tensor:
    """[B, M] squared distances; unlike ``cdist(...)**2`` its gradient is finite at 0,
    which matters right after a prototype is pushed onto a training state. ``y_sq``: the
    rows' squared norms of ``y`` when already known (the prototypes' while acting)."""
    y_sq = y.pow(2).sum(-1) if y_sq is None else y_sq
    # one addmm for ‖x‖² + ‖y‖² − 2 x·y: scaling by −2 is exact, so it equals the three ops
    return torch.addmm(x.pow(2).sum(-1, keepdim=True) + y_sq, x, y.T, alpha=-2).clamp_min(0.0)


def log_similarity(sq_distance: torch.Tensor) -> torch.Tensor:
    """PW-Net's similarity ``log((d² + 1) / (d² + 1e-5))``: large when close, → 0 when far."""
    if torch.is_grad_enabled() and sq_distance.requires_grad:
        return torch.log((sq_distance + 1.0) / (sq_distance + 1e-5))
    return (sq_distance + 1.0).div_(sq_distance + 1e-5).log_()  # the same values, two buffers fewer


class PerPrototypeProjection(nn.Module):
    """PW-Net's projections: one network h_m per prototype, evaluated as one batched op.

    Each h_m is Linear(D, H) → per-row normalisation → ReLU → Linear(H, H), like
    :func:`default_projection`; states go through every h_m, prototype m through its own.
    """

    def __init__(self, num_prototypes: int, latent_dim: int, hidden: int = 50) -> None:
        super().__init__()
        self.hidden = hidden
        self.w1 = nn.Parameter(torch.empty(num_prototypes, latent_dim, hidden))
        self.b1 = nn.Parameter(torch.empty(num_prototypes, hidden))
        self.w2 = nn.Parameter(torch.empty(num_prototypes, hidden, hidden))
        self.b2 = nn.Parameter(torch.empty(num_prototypes, hidden))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """As ``nn.Linear`` does, per prototype: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
        for w, b in ((self.w1, self.b1), (self.w2, self.b2)):
            bound = 1.0 / w.shape[1] ** 0.5
            nn.init.uniform_(w, -bound, bound)
            nn.init.uniform_(b, -bound, bound)

    def _mlp(self, h: torch.Tensor, pattern1: str, pattern2: str) -> torch.Tensor:
        h = torch.einsum(pattern1, h, self.w1) + self.b1
        h = torch.relu(F.layer_norm(h, (self.hidden,)))
        return torch.einsum(pattern2, h, self.w2) + self.b2

    def sq_distance(self, latent: torch.Tensor, prototypes: torch.Tensor) -> torch.Tensor:
        """[B, M] ``‖h_m(z_b) − h_m(p_m)‖²``."""
        states = self._mlp(latent, "bd,mdh->bmh", "bmh,mhk->bmk")
        protos = self._mlp(prototypes, "md,mdh->mh", "mh,mhk->mk")
        return (states - protos).pow(2).sum(-1)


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
        self.reset_parameters()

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
            return self.fixed_assignment
        if self.training:
            # F.gumbel_softmax's arithmetic, with a tensor temperature so that it runs under vmap
            gumbels = -torch.empty_like(self.assignment_logits).exponential_().log()
            return ((self.assignment_logits * self.gumbel_scale + gumbels) / self.gumbel_tau).softmax(1)
        return self._acting_cache("assignment", (self.assignment_logits,), self._hard_assignment)

    def _hard_assignment(self) -> torch.Tensor:
        return F.one_hot(self.assignment_logits.argmax(1), self.num_prototypes).transpose(1, 2).float()

    def assigned_prototypes(self) -> torch.Tensor:
        """[N, K] index of the prototype each slot holds at evaluation (-1: empty slot)."""
        if self.assignment_logits is None:
            held = self.fixed_assignment.argmax(1)
            return torch.where(self.fixed_assignment.sum(1) > 0, held, -1)
        return self.assignment_logits.argmax(1)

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
            return self.projection.sq_distance(latent, self.prototypes)
        return pairwise_sq_distance(self.projection(latent), *self._projected_prototypes())

    def train(self, mode: bool = True) -> PrototypeHead:
        self.__dict__.pop("_acting", None)  # a mode switch drops what acting cached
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
        source = self.assignment_logits if self.assignment_logits is not None else self.fixed_assignment
        return self._acting_cache("slot_matrix", (source,), lambda: assign.transpose(0, 1).reshape(m, n * k))

    def _projected_prototypes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """φ(prototypes) and their squared norms, cached while acting (see :meth:`_acting_cache`)."""
        inputs = (self.prototypes, *self.projection.parameters())
        return self._acting_cache("prototypes", inputs, self._project_prototypes)

    def _project_prototypes(self) -> tuple[torch.Tensor, torch.Tensor]:
        projected = self.projection(self.prototypes)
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
