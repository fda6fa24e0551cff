"""Data layer: the JIGSAWS reader, the synthetic JIGSAWS writer, windows/splits/normalisation, data modules."""

from surgformer.data.jigsaws import load_task
from surgformer.data.schema import DataError, Issue, TaskData, Trial

__all__ = ["DataError", "Issue", "TaskData", "Trial", "load_task"]
