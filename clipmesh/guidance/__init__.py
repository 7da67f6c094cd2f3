"""Guidance of the optimizer: CLIP scores of the renders against the prompt (``clip``).

``ClipGuidance`` is a frozen open_clip ensemble with ``encode_text`` (cached),
``encode_images`` (differentiable), ``encode_reference`` (reference images, once) and
``loss``; ``Objective`` (``objective``) weighs a view set's prompt and images and hinges its
negatives. ``ModelSpec`` (a model: open_clip name and pretrained tag, or a local weights
file), ``load_model``, ``resolve_weights`` and ``OfflineError`` (weights missing that cannot be
fetched) are ``clipmesh.weights``' (fetching weights is not guidance), offered here as well.
``DiffusionPrior`` (``prior``) samples CLIP image embeddings from text embeddings, and
``PriorTargets`` (``prior_targets``) turns it into the optimizer's prior-loss targets.
``shipped`` names the project's own offline CLIP models and their vocabulary.
``ScoreDistillation`` (``sds``) is the score distillation loss of a text-to-image diffusion
model, ``DiffusersModel`` and ``load_diffusion_model`` (``diffusion``) such a model from a
diffusers folder.

The names below are imported on first use: ``clip``, ``prior`` and ``prior_targets`` need
torch and open_clip (``diffusion`` diffusers and transformers too), while ``shipped`` does
not, and importing it must not pull them in.
"""

from ..lazy import lazy_attributes

__all__ = [
    "ClipGuidance",
    "DiffusersModel",
    "DiffusionPrior",
    "ModelEntry",
    "ModelSpec",
    "Objective",
    "OfflineError",
    "PriorConfig",
    "PriorTargets",
    "ScoreDistillation",
    "Tokenizer",
    "embed_objective",
    "load_diffusion_model",
    "load_model",
    "resolve_weights",
]

# Name -> the submodule that defines it.
_LAZY = {
    "ClipGuidance": "clip",
    "ModelEntry": "clip",
    "ModelSpec": "clip",
    "OfflineError": "clip",
    "Tokenizer": "clip",
    "load_model": "clip",
    "resolve_weights": "clip",
    "Objective": "objective",
    "embed_objective": "objective",
    "DiffusionPrior": "prior",
    "PriorConfig": "prior",
    "PriorTargets": "prior_targets",
    "ScoreDistillation": "sds",
    "DiffusersModel": "diffusion",
    "load_diffusion_model": "diffusion",
}


__getattr__ = lazy_attributes(__name__, _LAZY)
