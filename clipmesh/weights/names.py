"""Names of weights, with no torch and no huggingface_hub: the Blender side and the config read
them.

``canonical_model_name`` is the one spelling of an open_clip model name (``ViT-B/32`` and
``ViT-B-32`` name one model). ``PUBLISHED_PRIORS`` names the diffusion priors fetched by name
(``Config.prior_checkpoint = "paper"``): where each one lives on the Hugging Face Hub and the
CLIP model it was trained for. ``PUBLISHED_DIFFUSION_MODELS`` names the text-to-image models
score distillation fetches by a short name (``Config.diffusion_model = "sd-1.5"``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "PUBLISHED_DIFFUSION_MODELS",
    "PUBLISHED_PRIORS",
    "HubFile",
    "PublishedDiffusionModel",
    "PublishedPrior",
    "canonical_model_name",
]

# open_clip's own names that hold a path or a repo: kept as they are.
_PATH_PREFIXES = ("hf-hub:", "local-dir:")


def canonical_model_name(name: str) -> str:
    """open_clip's spelling of a model name: ``ViT-B/32`` -> ``ViT-B-32``.

    open_clip cleans names so when it builds a model (``/`` -> ``-``); done where a name is
    parsed, every comparison of names (the guidance's members against a prior's model) sees
    one spelling. ``hf-hub:org/repo`` and ``local-dir:/path`` names hold a repo or a path and
    are returned as they are.
    """
    if name.startswith(_PATH_PREFIXES):
        return name
    return name.replace("/", "-")


@dataclass(frozen=True)
class HubFile:
    """One file of a Hugging Face Hub repo: ``repo_type`` is "model", "dataset" or "space"."""

    repo_id: str
    filename: str
    repo_type: str = "model"


@dataclass(frozen=True)
class PublishedPrior:
    """A diffusion prior fetched by name: its file on the Hub, the open_clip model whose
    embeddings it learned (canonical spelling), and where it comes from."""

    file: HubFile
    clip_model: str
    source: str


#: Name -> published prior. ``paper``: the ViT-B/32 prior the reference implementation
#: (NasirKhalid24/CLIP-Mesh) fetches for its paper config (``prior_path: weights/model.pth``),
#: the ``larger-model.pth`` of the Space NasirKhalid24/Dalle2-Diffusion-Prior.
PUBLISHED_PRIORS: dict[str, PublishedPrior] = {
    "paper": PublishedPrior(
        HubFile("NasirKhalid24/Dalle2-Diffusion-Prior", "larger-model.pth", repo_type="space"),
        clip_model="ViT-B-32",
        source="the reference implementation's prior (NasirKhalid24/CLIP-Mesh, configs/paper.yml)",
    ),
}


@dataclass(frozen=True)
class PublishedDiffusionModel:
    """A text-to-image diffusion model fetched by name: its Hugging Face Hub repo (diffusers
    layout) and its licence, which its users accept by fetching it."""

    repo_id: str
    licence: str


#: Short name -> published diffusion model. Any other hub id of the Stable Diffusion family
#: (diffusers layout), or a local folder, works too.
PUBLISHED_DIFFUSION_MODELS: dict[str, PublishedDiffusionModel] = {
    "sd-1.5": PublishedDiffusionModel(
        "stable-diffusion-v1-5/stable-diffusion-v1-5", "CreativeML OpenRAIL-M"
    ),
    "sd-2.1-base": PublishedDiffusionModel(
        "stabilityai/stable-diffusion-2-1-base", "CreativeML Open RAIL++-M"
    ),
}
