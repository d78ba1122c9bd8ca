from torchrl_protopool.data.teacher_dataset import DatasetError, TeacherDataset, collect_teacher_dataset

__all__ = ["DatasetError", "TeacherDataset", "collect_teacher_dataset"]
