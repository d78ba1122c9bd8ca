"""Training: the distillation loop, online (DAgger) distillation, prototype init and push."""

from torchrl_protopool.training.distiller import DistillConfig, Distiller, NonFiniteLossError
from torchrl_protopool.training.gate import FidelityGate, LowFidelityWarning, reference_fidelity
from torchrl_protopool.training.init import align_assignment, init_prototypes, kmeans_centroids
from torchrl_protopool.training.online import MixturePolicy, OnlineConfig, OnlineDistiller
from torchrl_protopool.training.push import nearest_states, project_prototypes, push_prototypes
from torchrl_protopool.training.schedules import GumbelSchedule, ProjectionSchedule, PushSchedule

__all__ = [
    "DistillConfig",
    "Distiller",
    "FidelityGate",
    "GumbelSchedule",
    "LowFidelityWarning",
    "MixturePolicy",
    "NonFiniteLossError",
    "OnlineConfig",
    "OnlineDistiller",
    "ProjectionSchedule",
    "PushSchedule",
    "align_assignment",
    "init_prototypes",
    "kmeans_centroids",
    "nearest_states",
    "project_prototypes",
    "push_prototypes",
    "reference_fidelity",
]
