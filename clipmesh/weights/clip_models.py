"""CLIP models by open_clip name and pretrained tag, with their weights local first.

Models come from open_clip by name and pretrained tag (``ViT-B-32`` / ``openai`` by default; any
other name and tag open_clip knows works the same way, e.g. ``ViT-L-14`` / ``laion2b_s32b_b82k``),
from a local weights file, or random (``pretrained=None``, for tests and timing). Weights live
in the standard Hugging Face cache, as open_clip would put them (``hub``). Offline without them,
one ``OfflineError`` says what to fetch and where to put it, at once.
"""

from __future__ import annotations

import difflib
import logging
import os
import urllib.error
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import open_clip
import torch
from open_clip.constants import HF_CONFIG_NAME, HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME
from torch import Tensor, nn

from .. import liveness
from ..guidance.shipped import shipped_model_dir
from .hub import (
    HubUnreachable,
    OfflineError,
    cached_hub_file,
    download_hub_file,
    fetch_hub_file,
    offline_message,
    offline_reason,
)
from .names import canonical_model_name

__all__ = [
    "ModelEntry",
    "ModelSpec",
    "Tokenizer",
    "load_model",
    "resolve_weights",
]

_logger = logging.getLogger(__name__)

#: A tokenizer maps ``P`` prompts to a ``[P, context_length]`` int64 tensor (open_clip's do).
Tokenizer = Callable[[Sequence[str]], Tensor]
#: One member of an ensemble: (model, tokenizer, input size in pixels (side, or (H, W)),
#: per-channel mean, per-channel std). ``model`` has open_clip's ``encode_image`` /
#: ``encode_text``; mean and std are what the model's pixels in [0, 1] are normalized with.
ModelEntry = tuple[nn.Module, Tokenizer, int | tuple[int, int], Sequence[float], Sequence[float]]

# Weight-file suffixes: a `pretrained` value ending so is a path, never a tag.
_WEIGHT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt", ".npz")
# open_clip's preprocessing keys a pretrained tag may set (not `size`: the model decides that).
_TAG_PREPROCESS_KEYS = ("mean", "std", "interpolation", "resize_mode", "fill_color")


@dataclass(frozen=True)
class ModelSpec:
    """Which CLIP model to load.

    ``name``: an open_clip model name (``open_clip.list_models()``), or an ``hf-hub:org/repo``
    / ``local-dir:/path`` name as open_clip takes them, or the name of a model shipped with the
    project (``offline-shapes``, ``offline-shapes-eval``: clipmesh/guidance/shipped.py). Kept
    in open_clip's spelling (``canonical_model_name``): ``ModelSpec("ViT-B/32").name`` is
    ``ViT-B-32``, so both spellings name one model everywhere (a diffusion prior's model is
    matched against it). ``pretrained``: an open_clip pretrained tag
    (``open_clip.list_pretrained_tags_by_model(name)``), a path to a local weights file
    (.pt / .pth / .bin / .safetensors), or None for random weights (tests, timing). Ignored for
    ``hf-hub:`` / ``local-dir:`` names and shipped models, which carry their weights.

    A local file gets the named architecture's config as it is and open_clip's default
    preprocessing: a file of weights trained with QuickGELU (the OpenAI ones) needs the
    ``-quickgelu`` name (``ViT-B-32-quickgelu``), which a tag would have implied.
    """

    name: str = "ViT-B-32"
    pretrained: str | None = "openai"

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", canonical_model_name(self.name))


# --------------------------------------------------------------------------------------------
# Finding the weights: cache first, then (where allowed) one retry-free probe, then download.


@dataclass(frozen=True)
class _Resolved:
    """What ``open_clip.create_model`` gets for a spec, once its weights are local."""

    model_name: str  # a built-in name, or local-dir:<snapshot> for a cached hf-hub: model
    checkpoint: str | None  # local weights file; None: random, or inside local-dir:
    pretrained_cfg: dict[str, Any] = field(default_factory=dict)  # the tag's open_clip config


def _hub_weight_files(hf_hub: str) -> tuple[str, list[str]]:
    """(repo id, candidate file names in open_clip's order of preference) of a tag's hf_hub.

    Mirrors ``open_clip.pretrained.download_pretrained``: ``hf_hub`` is ``org/repo/filename``
    or ``org/repo/`` for the default file; ``download_pretrained_from_hf`` then prefers a
    .safetensors twin of the file where one exists.
    """
    repo_id, filename = os.path.split(hf_hub)
    filename = filename or HF_WEIGHTS_NAME
    candidates = []
    if filename == HF_WEIGHTS_NAME:
        candidates.append(HF_SAFE_WEIGHTS_NAME)
    elif filename.endswith((".bin", ".pth")):
        candidates.append(filename[:-4] + ".safetensors")
    candidates.append(filename)
    return repo_id, candidates


def _download_model_file(
    repo_id: str, candidates: Sequence[str], cache_dir: str | os.PathLike[str] | None
) -> str:
    """``download_hub_file`` as open_clip's own download names itself to the Hub."""
    return download_hub_file(
        repo_id,
        candidates,
        cache_dir,
        library_name="open_clip",
        library_version=open_clip.__version__,
    )


def _quickgelu_name(model_name: str, pretrained_cfg: dict[str, Any]) -> str:
    """The model name a bare weights file of this tag needs.

    A tag can say its weights were trained with QuickGELU (the OpenAI ones); a file cannot, so
    a file needs open_clip's ``-quickgelu`` variant of the architecture to give the same
    embeddings.
    """
    config = open_clip.get_model_config(model_name) or {}
    if pretrained_cfg.get("quick_gelu") and not config.get("quick_gelu"):
        variant = f"{model_name}-quickgelu"
        if variant in open_clip.list_models():
            return variant
    return model_name


def _fetch_tag_weights(
    model_name: str,
    tag: str,
    pretrained_cfg: dict[str, Any],
    cache_dir: str | os.PathLike[str] | None,
    offline: bool | None,
) -> str:
    """Local path of a pretrained tag's weights file: from the cache, else downloaded."""
    if "file" in pretrained_cfg:  # open_clip lets a config point at a local file directly
        return str(pretrained_cfg["file"])
    hf_hub = pretrained_cfg.get("hf_hub", "")
    url = pretrained_cfg.get("url", "")
    repo_id, candidates = _hub_weight_files(hf_hub) if hf_hub else ("", [])
    url_target = os.path.join(
        str(cache_dir) if cache_dir is not None else os.path.expanduser("~/.cache/clip"),
        os.path.basename(url),
    )

    if hf_hub and (path := cached_hub_file(repo_id, candidates, cache_dir)):
        return path
    if url and os.path.isfile(url_target):
        return url_target

    # open_clip prefers the Hub over the plain URL where a tag has both; so does this.
    weights_name = candidates[0] if hf_hub else os.path.basename(url)
    what = f"CLIP model {model_name!r} with pretrained weights {tag!r}"
    hint = (
        "Or save the file anywhere and pass its path instead of the tag: ModelSpec(name="
        f"{_quickgelu_name(model_name, pretrained_cfg)!r}, pretrained='/path/to/{weights_name}')."
    )
    if hf_hub:
        return fetch_hub_file(
            what,
            repo_id,
            candidates,
            hint=hint,
            cache_dir=cache_dir,
            offline=offline,
            library_name="open_clip",
            library_version=open_clip.__version__,
        )
    reason = offline_reason(offline)
    if reason is None:
        try:
            liveness.mark(liveness.DOWNLOADING, 0)  # open_clip's own loop marks nothing more
            return open_clip.pretrained.download_pretrained_from_url(
                url, cache_dir=None if cache_dir is None else str(cache_dir)
            )
        except urllib.error.URLError as error:
            reason = f"{url} could not be reached: {error}"
    files = [("", [url])]
    raise OfflineError(
        offline_message(what, files, None if cache_dir is None else str(cache_dir), reason, hint)
    )


def _resolve_hub_model(
    repo_id: str, cache_dir: str | os.PathLike[str] | None, offline: bool | None
) -> _Resolved:
    """An ``hf-hub:`` model, as the ``local-dir:`` of its cached snapshot (config + weights).

    Once both files are cached, open_clip reads them from the snapshot folder without asking
    the Hub again; given the ``hf-hub:`` name it would (and retry when offline).
    """
    needed = [(repo_id, [HF_CONFIG_NAME]), _hub_weight_files(f"{repo_id}/")]
    paths = [cached_hub_file(repo, names, cache_dir) for repo, names in needed]
    if None in paths:
        reason = offline_reason(offline)
        if reason is None:
            try:
                paths = [
                    path or _download_model_file(repo, names, cache_dir)
                    for path, (repo, names) in zip(paths, needed, strict=True)
                ]
            except HubUnreachable as error:
                reason = f"the Hugging Face Hub could not be reached: {error}"
        if reason is not None:
            hint = (
                "Or download the repo's files into a folder and use "
                "ModelSpec(name='local-dir:/path/to/folder')."
            )
            what = f"CLIP model 'hf-hub:{repo_id}'"
            cache = None if cache_dir is None else str(cache_dir)
            raise OfflineError(offline_message(what, needed, cache, reason, hint))
    config_path, weights_path = (str(p) for p in paths)
    if Path(config_path).parent != Path(weights_path).parent:
        # Different revisions were cached: local-dir: needs both in one folder.
        raise OfflineError(
            f"The cached config {config_path} and weights {weights_path} of 'hf-hub:{repo_id}' "
            "are from different revisions; delete the repo's cache folder and fetch it again."
        )
    return _Resolved(f"local-dir:{Path(config_path).parent}", None, {})


def _looks_like_path(value: str) -> bool:
    """Whether a `pretrained` value was meant as a file (open_clip tags have no / . ~)."""
    return (
        "/" in value
        or os.sep in value
        or bool(os.altsep and os.altsep in value)
        or value.startswith(("~", "."))
        or value.lower().endswith(_WEIGHT_SUFFIXES)
    )


def _resolve(
    spec: ModelSpec, cache_dir: str | os.PathLike[str] | None, offline: bool | None
) -> _Resolved:
    """Turn a spec into open_clip arguments with local weights; fetch them if allowed."""
    liveness.mark(liveness.LOADING_MODEL)
    # A shipped model's name (clipmesh/guidance/shipped.py) is its local-dir: folder.
    if (shipped := shipped_model_dir(spec.name)) is not None:
        return _Resolved(f"local-dir:{shipped}", None, {})
    if spec.name.startswith("local-dir:"):
        return _Resolved(spec.name, None, {})
    if spec.name.startswith("hf-hub:"):
        return _resolve_hub_model(spec.name.removeprefix("hf-hub:"), cache_dir, offline)

    name = spec.name  # open_clip's spelling already (ModelSpec): ViT-B/32 is ViT-B-32
    if open_clip.get_model_config(name) is None:
        close = difflib.get_close_matches(name, open_clip.list_models(), n=5)
        raise ValueError(
            f"Unknown open_clip model {spec.name!r}; close matches: {close} "
            "(all: open_clip.list_models())"
        )
    if spec.pretrained is None:
        return _Resolved(name, None, {})

    pretrained_cfg = open_clip.get_pretrained_cfg(name, spec.pretrained)
    if pretrained_cfg:
        checkpoint = _fetch_tag_weights(name, spec.pretrained, pretrained_cfg, cache_dir, offline)
        return _Resolved(name, checkpoint, dict(pretrained_cfg))

    path = Path(spec.pretrained).expanduser()
    if path.is_file():
        return _Resolved(name, str(path), {})
    if _looks_like_path(spec.pretrained):
        raise FileNotFoundError(
            f"Local CLIP weights file for model {name!r} not found: {path} "
            "(ModelSpec.pretrained is neither an existing file nor a pretrained tag)"
        )
    raise ValueError(
        f"Unknown pretrained tag {spec.pretrained!r} for open_clip model {name!r}; known tags: "
        f"{open_clip.list_pretrained_tags_by_model(name)}; or pass the path of a weights file"
    )


def resolve_weights(
    spec: ModelSpec,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
) -> str | None:
    """Local path of a spec's weights, fetched into the cache first where allowed.

    Returns the weights file (for ``hf-hub:`` names: the cached snapshot folder; for
    ``local-dir:`` names: the folder), or None for random weights. ``offline``: True never
    downloads; None downloads unless HF_HUB_OFFLINE is set; False downloads. Raises
    ``OfflineError`` when the weights are not cached and cannot be fetched,
    ``FileNotFoundError`` for a missing local file, ``ValueError`` for an unknown name or tag.
    Useful for a "download weights" step ahead of a run.
    """
    resolved = _resolve(spec, cache_dir, offline)
    if resolved.model_name.startswith("local-dir:"):
        return resolved.model_name.removeprefix("local-dir:")
    return resolved.checkpoint


def load_model(
    spec: ModelSpec,
    *,
    device: str | torch.device = "cpu",
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
) -> ModelEntry:
    """Build one open_clip model, its tokenizer and its preprocessing, weights local first.

    Returns ``(model, tokenizer, input_size, mean, std)`` (a ``ModelEntry``), the model in
    float32 on ``device``. Raises as ``resolve_weights``.
    """
    resolved = _resolve(spec, cache_dir, offline)
    cfg = resolved.pretrained_cfg
    # open_clip, given a tag, applies the tag's preprocessing; given the file we resolved it
    # to, it would not: pass them on. Likewise the tag's activation (QuickGELU for the OpenAI
    # weights), which open_clip only warns about otherwise and which changes the embeddings.
    preprocess = {key: cfg[key] for key in _TAG_PREPROCESS_KEYS if cfg.get(key) is not None}
    cache = None if cache_dir is None else str(cache_dir)
    model = open_clip.create_model(
        resolved.model_name,
        pretrained=resolved.checkpoint,
        device=device,
        force_quick_gelu=bool(cfg.get("quick_gelu", False)),
        force_preprocess_cfg=preprocess or None,
        # Random weights must be random in full: no base text-tower download for HF towers.
        pretrained_text=spec.pretrained is not None,
        cache_dir=cache,
    )
    liveness.mark(liveness.LOADING_MODEL)
    tokenizer = open_clip.get_tokenizer(resolved.model_name, cache_dir=cache)
    pp = open_clip.get_model_preprocess_cfg(model)
    if resolved.model_name.startswith("local-dir:"):  # weights from the folder (shipped ones)
        weights = resolved.model_name.removeprefix("local-dir:")
    else:
        weights = resolved.checkpoint or spec.pretrained or "random weights"
    _logger.info("Loaded CLIP %s (%s) on %s: input %s", spec.name, weights, device, pp["size"])
    return model, tokenizer, pp["size"], tuple(pp["mean"]), tuple(pp["std"])
