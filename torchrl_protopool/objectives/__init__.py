from torchrl_protopool.objectives.distillation import PrototypeDistillationLoss, slot_orthogonality

__all__ = ["PrototypeDistillationLoss", "slot_orthogonality"]
