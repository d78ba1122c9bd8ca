from torchrl_protopool.objectives.distillation import (
    DEFAULT_CLUSTER_COEFFS,
    PrototypeDistillationLoss,
    slot_orthogonality,
)

__all__ = ["DEFAULT_CLUSTER_COEFFS", "PrototypeDistillationLoss", "slot_orthogonality"]
