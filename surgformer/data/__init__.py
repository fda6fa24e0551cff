"""Data layer: the JIGSAWS reader, the synthetic JIGSAWS writer, windows/splits/normalisation, data modules."""

from surgformer.data.jigsaws import DataError, Issue, TaskData, Trial, load_task

__all__ = ["DataError", "Issue", "TaskData", "Trial", "load_task"]
