"""A discrete actor's deterministic action without its distribution object.

Under ``ExplorationType.DETERMINISTIC`` a ``ProbabilisticActor`` over a ``OneHotCategorical``
builds the distribution, takes its mode and scores it (``action_log_prob``) on every call, and
a ``QValueActor`` writes the chosen action value as well. Stepping envs one batch at a time,
that bookkeeping costs more than the network: :func:`greedy_actor` gives a module that writes
the same action from the same logits and nothing else.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torchrl.modules import OneHotCategorical, QValueModule

from torchrl_protopool import keys

__all__ = ["GreedyActor", "greedy_actor", "one_hot_mode"]


class GreedyActor(TensorDictModuleBase):
    """Writes ``"action"``: ``pick`` of what ``network`` writes at ``logits_key``.

    Args:
        network: the actor's modules before its distribution (or its ``QValueModule``).
        logits_key: where ``network`` writes the logits (or action values).
        pick: logits → the action, as the actor's last module computes it deterministically.
    """

    def __init__(
        self, network: TensorDictModuleBase, logits_key: NestedKey, pick: Callable[[torch.Tensor], torch.Tensor]
    ) -> None:
        super().__init__()
        self.network, self.logits_key, self.pick = network, logits_key, pick
        self.in_keys, self.out_keys = list(network.in_keys), [keys.ACTION]

        # one plain module from one entry to the logits is called on the tensor: its TensorDict
        # wrapper costs more than a small network
        single = type(network) is TensorDictModule and len(network.in_keys) == 1
        self.plain = network.module if single and list(network.out_keys) == [logits_key] else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.plain is not None:
            logits = self.plain(tensordict.get(self.network.in_keys[0]))
        else:
            logits = self.network(tensordict).get(self.logits_key)
        return tensordict.set(keys.ACTION, self.pick(logits))


def one_hot_mode(logits: torch.Tensor) -> torch.Tensor:
    """``OneHotCategorical(logits=logits).mode``: the normalised logits' maxima, as ``long``
    (torch's ``Categorical`` normalises them so; a tie marks every tied action, as it does)."""
    normalised = logits - logits.logsumexp(-1, keepdim=True)
    return (normalised == normalised.max(-1, keepdim=True)[0]).to(torch.long)


def greedy_actor(actor: TensorDictModuleBase) -> GreedyActor | None:
    """A :class:`GreedyActor` giving ``actor``'s deterministic action, or ``None`` unless
    ``actor`` is a ``ProbabilisticActor`` over a ``OneHotCategorical`` of its logits (no
    other parameters, no spec projection, the action its first output) or a ``QValueActor``
    without an action mask whose action space is ``"one_hot"`` or ``"categorical"``."""
    if not isinstance(actor, TensorDictSequential) or len(actor.module) < 2:
        return None
    *body, last = actor.module
    network = body[0] if len(body) == 1 else TensorDictSequential(*body)
    if isinstance(actor, ProbabilisticTensorDictSequential) and isinstance(last, ProbabilisticTensorDictModule):
        plain = type(last).__name__ in ("ProbabilisticTensorDictModule", "SafeProbabilisticModule")
        if plain and _one_hot_from_logits(last):
            return GreedyActor(network, last.in_keys[0], one_hot_mode)
        return None
    if type(last) is QValueModule and last.action_mask_key is None and last.action_space in ("one_hot", "categorical"):
        return GreedyActor(network, last.action_value_key, last.action_func_mapping[last.action_space])
    return None


def _one_hot_from_logits(module: ProbabilisticTensorDictModule) -> bool:
    """Whether ``module`` draws a torchrl ``OneHotCategorical`` from one ``logits`` entry alone
    and writes the action as its first output, unprojected."""
    return (
        module.distribution_class is OneHotCategorical
        and not module.distribution_kwargs
        and list(module.dist_keys) == ["logits"]
        and list(module.out_keys)[:1] == [keys.ACTION]
        and not getattr(module, "safe", False)
    )
