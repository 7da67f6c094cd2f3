"""Guidance of the optimizer: CLIP scores of the renders against the prompt (``clip``).

``ClipGuidance`` is a frozen open_clip ensemble with ``encode_text`` (cached), ``encode_images``
(differentiable) and ``loss``; ``ModelSpec`` names a model (open_clip name and pretrained tag,
or a local weights file); ``OfflineError`` is raised when weights are missing and cannot be
fetched. ``DiffusionPrior`` (``prior``) samples CLIP image embeddings from text embeddings,
and ``PriorTargets`` (``prior_targets``) turns it into the optimizer's prior-loss targets.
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
from .prior import DiffusionPrior, PriorConfig
from .prior_targets import PriorTargets

__all__ = [
    "ClipGuidance",
    "DiffusionPrior",
    "ModelEntry",
    "ModelSpec",
    "OfflineError",
    "PriorConfig",
    "PriorTargets",
    "Tokenizer",
    "load_model",
    "resolve_weights",
]
