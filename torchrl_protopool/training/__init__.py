from torchrl_protopool.training.distiller import DistillConfig, Distiller, NonFiniteLossError
from torchrl_protopool.training.init import action_groups, init_prototypes, kmeans_centroids
from torchrl_protopool.training.online import MixturePolicy, OnlineConfig, OnlineDistiller
from torchrl_protopool.training.projection import nearest_states, project_prototypes
from torchrl_protopool.training.schedules import GumbelSchedule, ProjectionSchedule

__all__ = [
    "DistillConfig",
    "Distiller",
    "GumbelSchedule",
    "MixturePolicy",
    "NonFiniteLossError",
    "OnlineConfig",
    "OnlineDistiller",
    "ProjectionSchedule",
    "action_groups",
    "init_prototypes",
    "kmeans_centroids",
    "nearest_states",
    "project_prototypes",
]
