"""ni4c_learn: Neural Identification for Control (NI4C) on any ni4c ``ControlEnv``.

``from ni4c_learn import NI4C``; see `ni4c_learn.trainer.NI4C`.
"""

from ni4c_learn.config import NI4CConfig
from ni4c_learn.data import Dataset, collect
from ni4c_learn.trainer import NI4C, TrainingDivergedError, failure_probability

__all__ = [
    "NI4C",
    "NI4CConfig",
    "Dataset",
    "collect",
    "TrainingDivergedError",
    "failure_probability",
]
