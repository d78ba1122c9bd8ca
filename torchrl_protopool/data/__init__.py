from torchrl_protopool.data.teacher_dataset import DatasetError, RowReader, TeacherDataset, collect_teacher_dataset

__all__ = ["DatasetError", "RowReader", "TeacherDataset", "collect_teacher_dataset"]
