"""ni4c_learn: Neural Identification for Control (NI4C) on any ni4c ``ControlEnv``.

``from ni4c_learn import NI4C``. Modules: `ni4c_learn.trainer` (the `NI4C` API),
`ni4c_learn.model` (networks, V, f_s, losses), `ni4c_learn.training` (the stage runner),
`ni4c_learn.config` (options and presets), `ni4c_learn.data` (black-box datasets),
`ni4c_learn.rollout` (the one closed-loop simulator), `ni4c_learn.roa` (the ROA estimator),
`ni4c_learn.linearize`, `ni4c_learn.studies` (MC dropout), `ni4c_learn.persist` (model files).
"""

from ni4c_learn.config import PRESETS, ModelConfig, TrainConfig
from ni4c_learn.data import Dataset, collect
from ni4c_learn.studies import failure_probability
from ni4c_learn.trainer import NI4C
from ni4c_learn.training import TrainingDivergedError

__all__ = [
    "NI4C",
    "ModelConfig",
    "TrainConfig",
    "PRESETS",
    "Dataset",
    "collect",
    "TrainingDivergedError",
    "failure_probability",
]
