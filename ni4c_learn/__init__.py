"""ni4c_learn: Neural Identification for Control (NI4C) on any ni4c ``ControlEnv``.

``from ni4c_learn import NI4C``. The learner reads top to bottom in `ni4c_learn.agent`; the shared
judge that the learner and the baselines both use (closed-loop rollouts, the ROA estimator, the
certificate, the black-box linearisation, the `Method` protocol and its registry) is
`ni4c_learn.judge`. Names are imported on first use, so ``import ni4c_learn.judge`` does not load
the learner.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "NI4C",
    "NI4CConfig",
    "PRESETS",
    "Dataset",
    "collect",
    "TrainingDivergedError",
    "failure_probability",
]

_WHERE = {
    "NI4C": "ni4c_learn.agent",
    "NI4CConfig": "ni4c_learn.config",
    "PRESETS": "ni4c_learn.config",
    "Dataset": "ni4c_learn.data",
    "collect": "ni4c_learn.data",
    "TrainingDivergedError": "ni4c_learn.training",
    "failure_probability": "ni4c_learn.studies",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'ni4c_learn' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
