"""Training: the distillation loop, online (DAgger) distillation, prototype init and push."""

from torchrl_protopool.training.collapse import assignment_collapse, reseed_collapsed, worst_fit_states
from torchrl_protopool.training.config import DistillConfig
from torchrl_protopool.training.distiller import HOOKS, Distiller, NonFiniteLossError
from torchrl_protopool.training.editing import EditError, EditResult, edit_student, from_states, nearest_observation
from torchrl_protopool.training.gate import ClosedLoopGate, FidelityGate, LowFidelityWarning, reference_fidelity
from torchrl_protopool.training.init import align_assignment, init_prototypes, kmeans_centroids
from torchrl_protopool.training.online import MixturePolicy, OnlineConfig, OnlineDistiller
from torchrl_protopool.training.push import nearest_states, push_prototypes
from torchrl_protopool.training.schedules import GumbelSchedule, PushSchedule
from torchrl_protopool.training.sizing import PoolSizeSearch, SizeSearchConfig

__all__ = [
    "HOOKS",
    "ClosedLoopGate",
    "DistillConfig",
    "Distiller",
    "EditError",
    "EditResult",
    "FidelityGate",
    "GumbelSchedule",
    "LowFidelityWarning",
    "MixturePolicy",
    "NonFiniteLossError",
    "OnlineConfig",
    "OnlineDistiller",
    "PoolSizeSearch",
    "PushSchedule",
    "SizeSearchConfig",
    "align_assignment",
    "assignment_collapse",
    "edit_student",
    "from_states",
    "init_prototypes",
    "kmeans_centroids",
    "nearest_observation",
    "nearest_states",
    "push_prototypes",
    "reference_fidelity",
    "reseed_collapsed",
    "worst_fit_states",
]
