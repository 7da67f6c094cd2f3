"""Text-to-image diffusion models' folders (diffusers layout), local first.

A model is named by a short name (``PUBLISHED_DIFFUSION_MODELS``: ``sd-1.5``, ...), a Hugging
Face Hub id of the Stable Diffusion family, or a local folder. Only what score distillation
loads is fetched: the UNet, VAE, text encoder, tokenizer and scheduler configs and their
safetensors weights (no EMA checkpoints, no fp16 copies, no safety checker). No torch.
"""

from __future__ import annotations

import os
from pathlib import Path

from .hub import fetch_hub_folder
from .names import PUBLISHED_DIFFUSION_MODELS

__all__ = ["DIFFUSION_FILES", "resolve_diffusion_model"]

#: The files of a diffusers repo that score distillation loads (huggingface_hub patterns).
DIFFUSION_FILES = (
    "model_index.json",
    "unet/config.json",
    "unet/diffusion_pytorch_model.safetensors",
    "vae/config.json",
    "vae/diffusion_pytorch_model.safetensors",
    "text_encoder/config.json",
    "text_encoder/model.safetensors",
    "tokenizer/*",
    "scheduler/scheduler_config.json",
)


def resolve_diffusion_model(
    name: str,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
) -> Path:
    """The local folder of diffusion model ``name``: a folder as it is, else a published
    model's or a hub id's snapshot in the Hugging Face cache, fetched where allowed.

    Raises ``OfflineError`` when a hub model is not cached and cannot be fetched (before
    anything is written), ``FileNotFoundError`` for a path-like name with no folder.
    """
    path = Path(name).expanduser()
    if path.is_dir():
        return path
    published = PUBLISHED_DIFFUSION_MODELS.get(name)
    repo_id = published.repo_id if published is not None else name
    if published is None and (name.count("/") != 1 or name.startswith((".", "/", "~"))):
        raise FileNotFoundError(
            f"no diffusion model folder at {path}, and {name!r} is neither a published name "
            f"({', '.join(PUBLISHED_DIFFUSION_MODELS)}) nor a Hugging Face Hub id (org/name)"
        )
    hint = (
        "Or save the model (diffusers layout) in a folder and pass that folder: "
        "diffusion_model='/path/to/folder' (--diffusion /path/to/folder)."
    )
    return Path(
        fetch_hub_folder(
            f"the diffusion model {name!r}",
            repo_id,
            DIFFUSION_FILES,
            hint=hint,
            cache_dir=cache_dir,
            offline=offline,
        )
    )
