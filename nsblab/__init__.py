"""nsblab: NSB control with actuator-saturation management for a Khepera II team.

``nsblab.Experiment(lab).run(mission, where="offline" | "emulated" | "lab")`` runs a mission
anywhere (nsblab/system/experiment.py); it is imported on first use, so ``import nsblab`` stays
light.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# name → the module that defines it, imported when the name is first asked for
_LAZY = {"Experiment": "nsblab.system.experiment", "RunResult": "nsblab.system.experiment"}
__all__ = ["Experiment", "RunResult", "__version__"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'nsblab' has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)
