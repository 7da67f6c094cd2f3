"""The project's own cache folder: ``$CLIPMESH_CACHE``, else ``~/.cache/clipmesh``.

What is kept there can always be made again (sampled prior targets, the offline models'
training renders); model weights live in huggingface_hub's cache instead
(``clipmesh.weights.hub``).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_root"]


def cache_root() -> Path:
    """``$CLIPMESH_CACHE`` when set, else ``~/.cache/clipmesh`` (not created here)."""
    return Path(os.environ.get("CLIPMESH_CACHE") or Path.home() / ".cache" / "clipmesh")
