"""Guidance of the optimizer: CLIP scores of the renders against the prompt (``clip``).

``ClipGuidance`` is a frozen open_clip ensemble with ``encode_text`` (cached), ``encode_images``
(differentiable) and ``loss``; ``ModelSpec`` names a model (open_clip name and pretrained tag,
or a local weights file); ``OfflineError`` is raised when weights are missing and cannot be
fetched.
"""

from .clip import (
    ClipGuidance,
    ModelEntry,
    ModelSpec,
    OfflineError,
    Tokenizer,
    load_model,
    resolve_weights,
)

__all__ = [
    "ClipGuidance",
    "ModelEntry",
    "ModelSpec",
    "OfflineError",
    "Tokenizer",
    "load_model",
    "resolve_weights",
]
