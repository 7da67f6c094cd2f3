"""Checkpoints of an optimization run: save atomically, load safely, find the one to resume.

Convention: a run keeps **one** checkpoint file, ``checkpoint.pt`` in its output folder, replaced
atomically every time it is saved. Resuming means loading that file; there is no numbering and
no history to prune. The atomic replacement (temporary file in the same folder, fsync,
``os.replace``) means the file on disk is always a complete checkpoint, the newest or the one
before it, even if the process is killed while saving.

What a state may hold: tensors (parameters, optimizer moments, ``torch.Generator.get_state()``
uint8 tensors); dicts, lists and tuples of them; plain ``int``, ``float``, ``bool``, ``str``,
``None``, ``torch.dtype`` and ``torch.device`` (iteration counters, schedule values, the
prompt). ``torch.optim`` ``state_dict()`` results fit. This is a subset of what
``torch.load(weights_only=True)`` accepts, and it is checked at save time: an object that
loading would refuse (any other class) raises ``TypeError`` when saving, not at resume time
when the run is already gone.

Every load uses ``weights_only=True`` (docs/METHOD.md, "Conventions"): a checkpoint is
a file a user may be handed, and full unpickling would run arbitrary code from it.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from ..io.atomic import atomic_write

__all__ = [
    "CHECKPOINT_NAME",
    "CheckpointError",
    "load_checkpoint",
    "save_checkpoint",
]

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"

# Exact types (not subclasses: an IntEnum or a numpy float64 would need its class unpickled).
_LEAVES = (int, float, bool, str, type(None), torch.dtype, torch.device)
_MAPPINGS = (dict, OrderedDict)
_SEQUENCES = (list, tuple, torch.Size)


class CheckpointError(ValueError):
    """A checkpoint file that is missing, truncated, corrupt or holds disallowed objects."""


def _check_state(value: Any, where: str) -> None:
    """Raise TypeError, naming the key path, for anything weights_only loading would refuse."""
    if isinstance(value, torch.Tensor):
        # Plain tensors and Parameters load; other tensor subclasses need their class unpickled.
        if type(value) not in (torch.Tensor, torch.nn.Parameter):
            raise TypeError(f"{where}: tensor subclass {type(value).__name__} is not allowed")
        return
    if type(value) in _MAPPINGS:
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise TypeError(f"{where}: dict key {key!r} is not a str or int")
            _check_state(item, f"{where}[{key!r}]")
        return
    if type(value) in _SEQUENCES:
        for index, item in enumerate(value):
            _check_state(item, f"{where}[{index}]")
        return
    if type(value) not in _LEAVES:
        raise TypeError(
            f"{where}: {type(value).__module__}.{type(value).__qualname__} cannot be loaded "
            "with weights_only=True; store tensors, numbers, strings, lists and dicts only"
        )


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` with ``torch.save``, atomically.

    The bytes go to a temporary file in the destination folder (``os.replace`` is atomic only
    within one file system), are fsynced, and the file is then renamed over ``path``; the folder
    is fsynced too, so the rename itself survives a power loss. On any error the temporary file
    is removed and ``path`` keeps its previous content.

    Raises:
        TypeError: ``state`` holds an object that ``load_checkpoint`` would refuse.
    """
    path = Path(path)
    if not isinstance(state, dict):
        raise TypeError(f"a checkpoint state is a dict, got {type(state).__name__}")
    _check_state(state, "state")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: torch.save(state, handle))
    log.debug("saved checkpoint %s", path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, onto the CPU.

    Uses ``torch.load(weights_only=True)``: only tensors and plain containers and values are
    rebuilt, never arbitrary classes. Move tensors to the device of the run after loading.

    Raises:
        CheckpointError (a ValueError), naming the path: the file is missing, is not a
            checkpoint, is truncated or corrupt, or holds objects weights_only loading refuses.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file there")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except torch.serialization.pickle.UnpicklingError as error:
        # torch raises this both for refused globals and for damaged pickle data.
        raise CheckpointError(
            f"{path}: refused or corrupt checkpoint (only tensors and plain values load with "
            f"weights_only=True): {error}"
        ) from error
    except Exception as error:
        # A truncated zip loses its central directory (RuntimeError from the stream reader);
        # damaged records surface as EOFError / ValueError / KeyError depending on where.
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint: {error}") from error
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(state).__name__})")
    return state
