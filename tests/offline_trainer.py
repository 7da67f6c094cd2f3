"""tools/train_offline_model.py as a module: the shipped models' training and evaluation
functions, for the tests that check those models (their vocabulary is the library's,
clipmesh.guidance.offline_vocabulary)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "train_offline_model.py"


def load_trainer() -> ModuleType:
    """The training script, imported once (it is not a package module)."""
    if "train_offline_model" in sys.modules:
        return sys.modules["train_offline_model"]
    spec = importlib.util.spec_from_file_location("train_offline_model", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_offline_model"] = module
    spec.loader.exec_module(module)
    return module
