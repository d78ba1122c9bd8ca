"""Car Racing: the PPO CNN of the paper's black box, in TorchRL.

Architecture of the reference agent (a public PPO CarRacing driver whose weights cannot be
had here, so the project trains its own with :func:`~torchrl_protopool.teachers.train_ppo_teacher`):
4 stacked gray 96×96 frames → Conv(4→32, k8, s4) → ReLU → Conv(32→64, k4, s2) → ReLU →
Conv(64→64, k3, s1) → ReLU → flatten (4096) → actor FC 256 + ReLU (the latent the paper
wraps) → Beta(softplus + 1, softplus + 1) over 2 dims, mapped to the env's 3 actions by
:class:`BetaToCarRacing`; the critic is a separate FC 256 → 1 on the shared conv trunk.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import distributions as D
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from torchrl_protopool import keys
from torchrl_protopool.envs.carracing import (  # re-exported: the env the teacher drives
    CarRacingGray,
    NoProgressTermination,
    RenderLastFrameRepeat,
    make_carracing,
)

__all__ = [
    "BetaToCarRacing",
    "CarRacingGray",
    "IndependentBeta",
    "NoProgressTermination",
    "RenderLastFrameRepeat",
    "build_carracing_actor_critic",
    "carracing_encoder",
    "carracing_loss_networks",
    "make_carracing",
]


class IndependentBeta(D.Independent):
    """Independent Beta distributions over the last dim, whose deterministic action is
    the mean (the reference agent's evaluation), with log-probabilities safe at 0 and 1."""

    def __init__(self, concentration1: torch.Tensor, concentration0: torch.Tensor) -> None:
        super().__init__(D.Beta(concentration1, concentration0), 1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mean

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(value.clamp(1e-6, 1 - 1e-6))


class BetaToCarRacing(nn.Module):
    """[.., 2] in [0, 1] → [.., 3]: steer = 2a₀ − 1, gas = max(0, 2a₁ − 1), brake = max(0, 1 − 2a₁)."""

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return torch.stack([2 * a[..., 0] - 1, (2 * a[..., 1] - 1).clamp_min(0), (1 - 2 * a[..., 1]).clamp_min(0)], -1)


class _ConvTrunk(nn.Sequential):
    def __init__(self) -> None:
        super().__init__(
            nn.Conv2d(4, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(), nn.Conv2d(64, 64, 3, 1), nn.ReLU()
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-3]
        return super().forward(obs.reshape(-1, *obs.shape[-3:])).flatten(1).reshape(*batch, -1)


class _BetaParams(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.alpha, self.beta = nn.Linear(256, 2), nn.Linear(256, 2)

    def forward(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return F.softplus(self.alpha(latent)) + 1, F.softplus(self.beta(latent)) + 1


def build_carracing_actor_critic(env: EnvBase) -> tuple[TensorDictSequential, TensorDictSequential]:
    """The actor (conv trunk → ``features`` → FC 256 + ReLU → ``latent`` → Beta over
    ``beta_action`` → env ``action``) and the critic (the same trunk → FC 256 → 1)."""
    trunk = TensorDictModule(_ConvTrunk(), ["observation"], ["features"])
    latent = TensorDictModule(nn.Sequential(nn.Linear(4096, 256), nn.ReLU()), ["features"], [keys.LATENT])
    params = TensorDictModule(_BetaParams(), [keys.LATENT], ["concentration1", "concentration0"])
    beta_spec = Bounded(0.0, 1.0, shape=(*env.action_spec.shape[:-1], 2))
    dist = ProbabilisticActor(
        TensorDictSequential(trunk, latent, params),
        in_keys=["concentration1", "concentration0"],
        out_keys=["beta_action"],
        spec=beta_spec,
        distribution_class=IndependentBeta,
        default_interaction_type=InteractionType.DETERMINISTIC,
        return_log_prob=True,
    )
    to_env = TensorDictModule(BetaToCarRacing(), ["beta_action"], [keys.ACTION])
    actor = TensorDictSequential(dist, to_env)
    value_head = nn.Sequential(nn.Linear(4096, 256), nn.ReLU(), nn.Linear(256, 1))
    critic = TensorDictSequential(trunk, TensorDictModule(value_head, ["features"], ["state_value"]))
    return actor, critic


def carracing_encoder(actor: TensorDictSequential) -> TensorDictSequential:
    """The latent the paper wraps: the conv trunk and the actor's FC 256 + ReLU."""
    network = actor.module[0].module[0]  # ProbabilisticActor → its TensorDictSequential
    return TensorDictSequential(network.module[0], network.module[1])


def carracing_loss_networks(
    actor: TensorDictSequential, critic: TensorDictSequential
) -> tuple[TensorDictModuleBase, TensorDictModuleBase]:
    """The actor and critic :class:`~torchrl.objectives.ClipPPOLoss` gets: the Beta part of
    the actor (the env's action is a deterministic map of its sample) and the critic's head
    alone, which reads the ``features`` the actor wrote into the minibatch. The conv trunk
    then runs once per minibatch instead of twice, and both losses still train it."""
    return actor.module[0], critic.module[1]
