"""The diffusion prior's checkpoint by name or path: ``Config.prior_checkpoint``.

A name of ``names.PUBLISHED_PRIORS`` (``paper``: the reference implementation's ViT-B/32
prior) is a file of the Hugging Face Hub, found in the Hugging Face cache where huggingface_hub
keeps it, else downloaded there where allowed (with the progress bar and progress marks CLIP
weights get), else one ``OfflineError`` in CLIP's words. Anything else is a local file.
Loading the file (``DiffusionPrior.from_checkpoint``, tensors only: ``weights_only=True``) is
the guidance's.
"""

from __future__ import annotations

import os
from pathlib import Path

from .hub import fetch_hub_file
from .names import PUBLISHED_PRIORS

__all__ = ["resolve_prior"]


def resolve_prior(
    name_or_path: str,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
) -> Path:
    """The local checkpoint file of a published prior's name, or of a path.

    ``cache_dir`` and ``offline`` as for CLIP weights (``hub.offline_reason``). Raises
    ``OfflineError`` when a named prior is not cached and cannot be fetched (before anything
    is written), ``FileNotFoundError`` for a path with no file.
    """
    published = PUBLISHED_PRIORS.get(name_or_path)
    if published is None:
        path = Path(name_or_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"no diffusion prior checkpoint at {path}")
        return path
    file = published.file
    hint = (
        "Or save the file anywhere and pass its path as the prior's checkpoint: "
        f"prior_checkpoint='/path/to/{file.filename}' (--prior /path/to/{file.filename}); "
        "prior_checkpoint=None (--no-prior) runs without the prior."
    )
    return Path(
        fetch_hub_file(
            f"the diffusion prior {name_or_path!r}",
            file.repo_id,
            [file.filename],
            hint=hint,
            cache_dir=cache_dir,
            offline=offline,
            repo_type=file.repo_type,
            library_name="clipmesh",
        )
    )
