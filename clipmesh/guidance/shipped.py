"""The CLIP models shipped with the project, by name (docs/OFFLINE_MODEL.md).

Each is an open_clip ``local-dir:`` folder under ``clipmesh/guidance/models/`` (an
``open_clip_config.json`` and an ``open_clip_model.safetensors``), trained by
``tools/train_offline_model.py`` on renders of coloured primitives. They need no network, so
tests and demos can run end to end on machines that cannot fetch real CLIP weights.
``ModelSpec("offline-shapes", None)`` (and ``--clip offline-shapes``) loads one through the
same open_clip path as every other ``local-dir:`` model. Standard library only.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["MODELS_DIR", "SHIPPED_MODELS", "shipped_model_dir"]

#: Where the shipped model folders live (package data of ``clipmesh``).
MODELS_DIR = Path(__file__).resolve().parent / "models"

#: Name -> what it is for. ``offline-shapes`` guides; ``offline-shapes-eval``, trained alike
#: from another seed, evaluates (the paper scores with models other than the generator).
SHIPPED_MODELS: dict[str, str] = {
    "offline-shapes": "shapes-and-colours model that guides generation (seed 1)",
    "offline-shapes-eval": "shapes-and-colours model for evaluation (seed 2)",
}


def shipped_model_dir(name: str) -> Path | None:
    """The folder of the shipped model ``name``, or None if no shipped model has that name.

    Raises:
        FileNotFoundError: ``name`` is a shipped model but its files are missing (a broken
            install, or a checkout without the package data).
    """
    if name not in SHIPPED_MODELS:
        return None
    folder = MODELS_DIR / name
    missing = [
        f
        for f in ("open_clip_config.json", "open_clip_model.safetensors")
        if not (folder / f).is_file()
    ]
    if missing:
        raise FileNotFoundError(
            f"The shipped CLIP model {name!r} is incomplete: {missing} missing in {folder}; "
            f"retrain it with: python tools/train_offline_model.py --name {name} "
            "(seeds and settings in docs/OFFLINE_MODEL.md)"
        )
    return folder
