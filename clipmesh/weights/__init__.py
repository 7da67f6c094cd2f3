"""Weights by name: found in the Hugging Face cache, else fetched, else one ``OfflineError``.

``hub`` is the transport (the cache, offline detection, one retry-free probe of the Hub, the
download's progress bar and progress marks, the offline message); ``clip_models`` turns an
open_clip name and pretrained tag (``ModelSpec``) into local weights and a built model
(``resolve_weights``, ``load_model``); ``prior`` does the same for the diffusion prior's
checkpoint (``resolve_prior``: the ``paper`` prior by name, or a file); ``names`` holds the
names with neither torch nor huggingface_hub (``canonical_model_name``,
``PUBLISHED_PRIORS``), for the config and the Blender side.

The names below are imported on first use: ``names`` alone must not pull in torch,
open_clip or huggingface_hub.
"""

from ..lazy import lazy_attributes

__all__ = [
    "PUBLISHED_PRIORS",
    "ModelEntry",
    "ModelSpec",
    "OfflineError",
    "Tokenizer",
    "canonical_model_name",
    "load_model",
    "resolve_prior",
    "resolve_weights",
]

# Name -> the submodule that defines it.
_LAZY = {
    "PUBLISHED_PRIORS": "names",
    "canonical_model_name": "names",
    "OfflineError": "hub",
    "ModelEntry": "clip_models",
    "ModelSpec": "clip_models",
    "Tokenizer": "clip_models",
    "load_model": "clip_models",
    "resolve_weights": "clip_models",
    "resolve_prior": "prior",
}


__getattr__ = lazy_attributes(__name__, _LAZY)
