"""CLIP guidance: the L_CLIP term of the loss (shared/DESIGN.md, "Loss").

``ClipGuidance`` wraps one or more frozen open_clip models (an ensemble). It embeds prompts once
(cached), embeds rendered views differentiably, and returns minus the mean cosine similarity
between the two, averaged over the ensemble's models.

Models come from open_clip by name and pretrained tag (``ViT-B-32`` / ``openai`` by default; any
other name and tag open_clip knows works the same way, e.g. ``ViT-L-14`` / ``laion2b_s32b_b82k``),
from a local weights file, or random (``pretrained=None``, for tests and timing). Weights live
in the standard Hugging Face cache, as open_clip would put them. Offline without them, one
``OfflineError`` says what to fetch and where to put it, at once: huggingface_hub, asked
directly, would retry for a minute and print a stack of warnings first.

Images are the renderer's channels-last ``[B,H,W,3]`` floats in [0, 1] (docs/RENDERING.md).
"""

from __future__ import annotations

import contextlib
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
import torch.nn.functional as F
from huggingface_hub import constants as hf_constants
from huggingface_hub import (
    get_hf_file_metadata,
    hf_hub_download,
    hf_hub_url,
    try_to_load_from_cache,
)
from huggingface_hub.errors import RemoteEntryNotFoundError
from huggingface_hub.file_download import repo_folder_name
from huggingface_hub.utils import tqdm as hub_tqdm
from open_clip.constants import HF_CONFIG_NAME, HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME
from torch import Tensor, nn

from .. import liveness
from .objective import Objective, objective_loss
from .shipped import shipped_model_dir

__all__ = [
    "ClipGuidance",
    "ModelEntry",
    "ModelSpec",
    "OfflineError",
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
# Seconds the single, retry-free metadata request may take before the Hub counts as unreachable.
_PROBE_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class ModelSpec:
    """Which CLIP model to load.

    ``name``: an open_clip model name (``open_clip.list_models()``; ``ViT-B/32`` is accepted
    for ``ViT-B-32``), or an ``hf-hub:org/repo`` / ``local-dir:/path`` name as open_clip takes
    them, or the name of a model shipped with the project (``offline-shapes``,
    ``offline-shapes-eval``: clipmesh/guidance/shipped.py). ``pretrained``: an open_clip
    pretrained tag (``open_clip.list_pretrained_tags_by_model(name)``), a path to a local
    weights file (.pt / .pth / .bin / .safetensors), or None for random weights (tests,
    timing). Ignored for ``hf-hub:`` / ``local-dir:`` names and shipped
    models, which carry their weights.

    A local file gets the named architecture's config as it is and open_clip's default
    preprocessing: a file of weights trained with QuickGELU (the OpenAI ones) needs the
    ``-quickgelu`` name (``ViT-B-32-quickgelu``), which a tag would have implied.
    """

    name: str = "ViT-B-32"
    pretrained: str | None = "openai"


class OfflineError(RuntimeError):
    """The weights are not cached and cannot be fetched (offline, or the Hub is unreachable).

    The message names the model and tag, the file to fetch and where to put it.
    """


# --------------------------------------------------------------------------------------------
# Finding the weights: cache first, then (where allowed) one retry-free probe, then download.


@dataclass(frozen=True)
class _Resolved:
    """What ``open_clip.create_model`` gets for a spec, once its weights are local."""

    model_name: str  # a built-in name, or local-dir:<snapshot> for a cached hf-hub: model
    checkpoint: str | None  # local weights file; None: random, or inside local-dir:
    pretrained_cfg: dict[str, Any] = field(default_factory=dict)  # the tag's open_clip config


class _HubUnreachable(Exception):
    """Internal: the single probe of the Hub failed (no network, DNS, firewall, server)."""


def _is_true(value: str | None) -> bool:
    # huggingface_hub's own reading of its boolean environment variables.
    return (value or "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def _offline_reason(offline: bool | None) -> str | None:
    """Why downloads are not allowed, or None if they are.

    The environment is read now, not at import: huggingface_hub reads HF_HUB_OFFLINE once when
    it is imported, and a process (or a test) may set it later.
    """
    if offline:
        return "offline=True"
    if offline is None:
        for var in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
            if _is_true(os.environ.get(var)):
                return f"{var}={os.environ[var]} is set"
        if hf_constants.HF_HUB_OFFLINE:
            return "HF_HUB_OFFLINE was set when huggingface_hub was imported"
    return None


def _hub_cache(cache_dir: str | os.PathLike[str] | None) -> str:
    """The Hugging Face cache directory downloads go to (open_clip passes cache_dir through)."""
    return str(cache_dir) if cache_dir is not None else str(hf_constants.HF_HUB_CACHE)


def _hub_endpoint() -> str | None:
    # HF_ENDPOINT read now (huggingface_hub froze it at import): a mirror set later still counts.
    return os.environ.get("HF_ENDPOINT", "").rstrip("/") or None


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


def _cached_hub_file(
    repo_id: str, candidates: Sequence[str], cache_dir: str | os.PathLike[str] | None
) -> str | None:
    """Path of the first candidate already in the HF cache; touches no network."""
    for filename in candidates:
        path = try_to_load_from_cache(repo_id, filename, cache_dir=cache_dir)
        if isinstance(path, str):  # else None (not cached) or _CACHED_NO_EXIST
            return path
    return None


class _MarkedBar(hub_tqdm):
    """huggingface_hub's progress bar, its bytes also the process's progress mark
    (:mod:`clipmesh.liveness`), shown or not: a download moves the mark with every chunk that
    arrives (over HTTP every 10 MiB, huggingface_hub's chunk; over Xet more often)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bytes_so_far = int(kwargs.get("initial") or 0)
        liveness.mark(liveness.DOWNLOADING, self.bytes_so_far)

    def update(self, n: float | None = 1) -> bool | None:
        # Counted here: a bar that is not shown (no terminal) counts nothing itself.
        self.bytes_so_far += int(n or 0)
        liveness.mark(liveness.DOWNLOADING, self.bytes_so_far)
        return super().update(n)


def _download_hub_file(
    repo_id: str, candidates: Sequence[str], cache_dir: str | os.PathLike[str] | None
) -> str:
    """Download the first candidate that exists on the Hub into the HF cache.

    One metadata request per candidate, without retries, decides first: on a dead network
    ``hf_hub_download`` alone would retry with backoff for about a minute per file and log each
    try. A missing file (404) moves on to the next candidate, like open_clip does.
    """
    endpoint = _hub_endpoint()
    for filename in candidates:
        url = hf_hub_url(repo_id, filename, endpoint=endpoint)
        try:
            get_hf_file_metadata(url, timeout=_PROBE_TIMEOUT_S, retry_on_errors=False)
        except RemoteEntryNotFoundError:
            continue
        except Exception as error:  # connection, DNS, timeout, proxy, 5xx, gated repo, ...
            raise _HubUnreachable(f"{type(error).__name__}: {error}") from None
        _logger.info("Downloading %s from the Hugging Face Hub repo %s", filename, repo_id)
        return hf_hub_download(
            repo_id,
            filename,
            cache_dir=cache_dir,
            endpoint=endpoint,
            library_name="open_clip",
            library_version=open_clip.__version__,
            tqdm_class=_MarkedBar,
        )
    raise FileNotFoundError(f"None of {candidates} exist in the Hugging Face Hub repo {repo_id}")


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


def _offline_message(
    what: str, files: Sequence[tuple[str, list[str]]], cache_dir: str | None, reason: str, hint: str
) -> str:
    """One message: what is missing, why it cannot be fetched, the file(s), where they go.

    ``files``: (HF repo id, candidate names) per file needed, or ("", [url]) for a plain URL.
    """
    hub_cache = _hub_cache(cache_dir)
    lines = [
        f"Cannot load {what}: the weights are not in the local cache and cannot be downloaded "
        f"({reason})."
    ]
    for repo_id, candidates in files:
        if not repo_id:  # a plain URL, fetched by open_clip into a flat folder
            url = candidates[0]
            folder = cache_dir if cache_dir is not None else os.path.expanduser("~/.cache/clip")
            lines.append(f"Fetch {url}")
            lines.append(f"and put it at {os.path.join(folder, os.path.basename(url))!r}.")
            continue
        first, others = candidates[0], candidates[1:]
        alternatives = "".join(f" (or {name!r})" for name in others)
        lines += [
            f"Fetch the file {first!r}{alternatives} of the Hugging Face Hub repo {repo_id!r},",
            f"    {hf_hub_url(repo_id, first, endpoint=_hub_endpoint())}",
            f"and put it into the Hugging Face cache {hub_cache!r}: where there is internet, run",
            f"    hf download {repo_id} {first} --cache-dir {hub_cache}",
            "  (on another machine, then copy its folder"
            f" {repo_folder_name(repo_id=repo_id, repo_type='model')!r} into {hub_cache!r} here).",
        ]
    lines.append(hint)
    return "\n".join(lines)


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

    if hf_hub and (path := _cached_hub_file(repo_id, candidates, cache_dir)):
        return path
    if url and os.path.isfile(url_target):
        return url_target

    # open_clip prefers the Hub over the plain URL where a tag has both; so does this.
    files = [(repo_id, candidates)] if hf_hub else [("", [url])]
    weights_name = candidates[0] if hf_hub else os.path.basename(url)
    what = f"CLIP model {model_name!r} with pretrained weights {tag!r}"
    hint = (
        "Or save the file anywhere and pass its path instead of the tag: ModelSpec(name="
        f"{_quickgelu_name(model_name, pretrained_cfg)!r}, pretrained='/path/to/{weights_name}')."
    )
    reason = _offline_reason(offline)
    if reason is None:
        try:
            if hf_hub:
                return _download_hub_file(repo_id, candidates, cache_dir)
            liveness.mark(liveness.DOWNLOADING, 0)  # open_clip's own loop marks nothing more
            return open_clip.pretrained.download_pretrained_from_url(
                url, cache_dir=None if cache_dir is None else str(cache_dir)
            )
        except _HubUnreachable as error:
            reason = f"the Hugging Face Hub could not be reached: {error}"
        except urllib.error.URLError as error:
            reason = f"{url} could not be reached: {error}"
    raise OfflineError(
        _offline_message(what, files, None if cache_dir is None else str(cache_dir), reason, hint)
    )


def _resolve_hub_model(
    repo_id: str, cache_dir: str | os.PathLike[str] | None, offline: bool | None
) -> _Resolved:
    """An ``hf-hub:`` model, as the ``local-dir:`` of its cached snapshot (config + weights).

    Once both files are cached, open_clip reads them from the snapshot folder without asking
    the Hub again; given the ``hf-hub:`` name it would (and retry when offline).
    """
    needed = [(repo_id, [HF_CONFIG_NAME]), _hub_weight_files(f"{repo_id}/")]
    paths = [_cached_hub_file(repo, names, cache_dir) for repo, names in needed]
    if None in paths:
        reason = _offline_reason(offline)
        if reason is None:
            try:
                paths = [
                    path or _download_hub_file(repo, names, cache_dir)
                    for path, (repo, names) in zip(paths, needed, strict=True)
                ]
            except _HubUnreachable as error:
                reason = f"the Hugging Face Hub could not be reached: {error}"
        if reason is not None:
            hint = (
                "Or download the repo's files into a folder and use "
                "ModelSpec(name='local-dir:/path/to/folder')."
            )
            what = f"CLIP model 'hf-hub:{repo_id}'"
            cache = None if cache_dir is None else str(cache_dir)
            raise OfflineError(_offline_message(what, needed, cache, reason, hint))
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

    name = spec.name.replace("/", "-")  # open_clip's own cleaning: ViT-B/32 -> ViT-B-32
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


# --------------------------------------------------------------------------------------------
# The guidance module.


def _pair(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    height, width = size
    return int(height), int(width)


def _resize(images: Tensor, size: tuple[int, int]) -> Tensor:
    """[B,3,H,W] -> [B,3,h,w]: centre crop to the target's aspect, then antialiased bicubic.

    open_clip's eval transform resizes the shortest side and centre-crops; renders are square,
    so the crop is normally a no-op. Antialiasing matters: the renders are 512^2 and CLIP's
    input 224^2, and plain bicubic would alias. No clamping to [0, 1] after the bicubic
    overshoot, so every pixel keeps its gradient.
    """
    height, width = images.shape[-2:]
    target_h, target_w = size
    if height * target_w != width * target_h:
        scale = max(target_h / height, target_w / width)
        crop_h = min(height, round(target_h / scale))
        crop_w = min(width, round(target_w / scale))
        top, left = (height - crop_h) // 2, (width - crop_w) // 2
        images = images[..., top : top + crop_h, left : left + crop_w]
        height, width = crop_h, crop_w
    if (height, width) == (target_h, target_w):
        return images
    return F.interpolate(images, size=size, mode="bicubic", align_corners=False, antialias=True)


class _Member(nn.Module):
    """One model of the ensemble with its tokenizer and preprocessing constants."""

    def __init__(self, entry: ModelEntry) -> None:
        super().__init__()
        model, tokenizer, size, mean, std = entry
        self.model = model
        self.tokenizer = tokenizer
        self.size = _pair(size)
        # Buffers: they follow the module across .to(device).
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))


class ClipGuidance(nn.Module):
    """Frozen CLIP ensemble that scores renders against prompts (or target embeddings).

    Args:
        specs: the models to load (an ensemble when several); ignored when ``models`` is given.
        device: where the models run.
        cache_dir: Hugging Face cache for the weights; None: huggingface_hub's default
            (``HF_HUB_CACHE``, ``~/.cache/huggingface/hub``), as open_clip uses it.
        offline: True: cache (and local files) only; None: cache first, then download unless
            HF_HUB_OFFLINE is set; False: cache first, then download. Missing weights that
            cannot be fetched raise one ``OfflineError``, at once.
        models: already-built members ``(model, tokenizer, input_size, mean, std)`` instead of
            ``specs`` (tests pass tiny in-process models).

    Attributes:
        input_sizes: each model's input side in pixels (height where not square).

    Every CLIP parameter is frozen and stays in eval mode, also under ``.train()``. On CUDA the
    encoders run under bf16 autocast (the embeddings come back float32); on CPU and MPS in
    float32.
    """

    def __init__(
        self,
        specs: Sequence[ModelSpec] = (ModelSpec(),),
        *,
        device: str | torch.device = "cpu",
        cache_dir: str | os.PathLike[str] | None = None,
        offline: bool | None = None,
        models: Sequence[ModelEntry] | None = None,
        names: Sequence[str | None] | None = None,
    ) -> None:
        super().__init__()
        if names is None:
            names = [spec.name for spec in specs] if models is None else [None] * len(models)
        if models is None:
            # Every member's weights first, before building any model: an ensemble missing
            # several files reports them all in one message.
            missing = []
            for spec in specs:
                try:
                    resolve_weights(spec, cache_dir=cache_dir, offline=offline)
                except OfflineError as error:
                    missing.append(str(error))
            if missing:
                raise OfflineError("\n\n".join(missing))
            models = [
                load_model(spec, device=device, cache_dir=cache_dir, offline=offline)
                for spec in specs
            ]
        if not models:
            raise ValueError("ClipGuidance needs at least one model")
        self.members = nn.ModuleList(_Member(entry) for entry in models).to(device)
        for parameter in self.members.parameters():
            parameter.requires_grad_(False)
        self.input_sizes: list[int] = [member.size[0] for member in self.members]
        if len(names) != len(self.members):
            raise ValueError(f"{len(names)} names for {len(self.members)} models")
        # The open_clip model name of each member (None where unknown): what a diffusion
        # prior, trained for one CLIP model, is matched against.
        self.names: list[str | None] = list(names)
        # prompt -> per-model [D_m] embeddings. A plain dict: not part of the state_dict.
        self._text_cache: dict[str, list[Tensor]] = {}
        self.eval()

    def train(self, mode: bool = True) -> ClipGuidance:
        # The encoders are fixed functions: an optimizer calling .train() on everything must
        # not switch on their dropout / patch dropout.
        super().train(mode)
        for member in self.members:
            member.model.eval()
        return self

    @property
    def device(self) -> torch.device:
        return self.members[0].mean.device

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        # bf16 on CUDA: tensor-core matmuls and half the activation memory, and precise enough
        # for a cosine; CPU and MPS stay float32 (CPU bf16 is slow, MPS autocast is partial).
        if self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def encode_text(self, prompts: Sequence[str] | str) -> list[Tensor]:
        """Per model a ``[P, D_m]`` float32 tensor of L2-normalized text embeddings.

        Each distinct prompt is encoded once per guidance object and cached; later calls only
        gather. No gradient (the text is a fixed target).
        """
        if isinstance(prompts, str):
            prompts = [prompts]
        if not prompts:
            raise ValueError("encode_text needs at least one prompt")
        missing = list(dict.fromkeys(p for p in prompts if p not in self._text_cache))
        if missing:
            per_model = []
            for member in self.members:
                tokens = member.tokenizer(missing).to(self.device)
                with self._autocast():
                    embeddings = member.model.encode_text(tokens)
                per_model.append(F.normalize(embeddings.float(), dim=-1))
            for i, prompt in enumerate(missing):
                self._text_cache[prompt] = [embeddings[i].clone() for embeddings in per_model]
        return [
            torch.stack([self._text_cache[p][k] for p in prompts]).to(self.device)
            for k in range(len(self.members))
        ]

    def encode_images(self, images: Tensor) -> list[Tensor]:
        """Per model a ``[B, D_m]`` float32 tensor of L2-normalized image embeddings.

        ``images``: ``[B, H, W, 3]``, values in [0, 1], channels-last (the renderer's output),
        any size: each model gets them centre-cropped to its aspect, resized (antialiased
        bicubic) to its input size and normalized with its mean and std. Differentiable with
        respect to ``images``.
        """
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B,H,W,3], got {tuple(images.shape)}")
        # A channels-first view for the convolutions, no copy.
        pixels = images.to(device=self.device, dtype=torch.float32).permute(0, 3, 1, 2)
        resized: dict[tuple[int, int], Tensor] = {}  # models of one input size share a resize
        out = []
        for member in self.members:
            if member.size not in resized:
                resized[member.size] = _resize(pixels, member.size)
            normalized = (resized[member.size] - member.mean) / member.std
            with self._autocast():
                embeddings = member.model.encode_image(normalized)
            out.append(F.normalize(embeddings.float(), dim=-1))
        return out

    @torch.no_grad()
    def encode_reference(self, images: Sequence[Any]) -> list[Tensor]:
        """Per model a ``[N, D_m]`` float32 tensor of unit embeddings of N reference images.

        ``images``: each ``[H, W, 3]`` in [0, 1] (sRGB, as ``clipmesh.targets.prepare_image``
        gives them), sizes differing: each model crops and resizes each one to its own input
        as it does the renders. No gradient: they are fixed targets, embedded once a run.
        """
        per_image = [
            self.encode_images(torch.as_tensor(image, dtype=torch.float32)[None])
            for image in images
        ]
        if not per_image:
            raise ValueError("encode_reference needs at least one image")
        return [torch.cat([e[k] for e in per_image]) for k in range(len(self.members))]

    def loss(
        self,
        images: Tensor,
        prompts: Sequence[str] | str | None = None,
        *,
        targets: Sequence[Tensor] | None = None,
        objective: Objective | None = None,
    ) -> Tensor:
        """Minus the mean cosine similarity of the images to their targets; a scalar.

        Averaged over the ``B`` images, then over the ensemble's models: in [-1, 1], lower is
        better. Give exactly one of:

        - ``prompts``: one prompt for all images, or one per image (``B`` of them);
        - ``targets``: per model a ``[D_m]`` or ``[B, D_m]`` embedding (e.g. the diffusion
          prior's samples, or embeddings of reference images), or None to leave that model
          out (a prior serves only the CLIP model it was trained for); normalized here. Not
          detached: pass detached tensors for fixed targets;
        - ``objective``: weighted positives and hinged negatives (``embed_objective``; the
          loss of ``clipmesh.guidance.objective``, no longer bounded by [-1, 1] alone).

        ``images`` as in ``encode_images``. Differentiable with respect to ``images``.
        """
        if sum(x is not None for x in (prompts, targets, objective)) != 1:
            raise ValueError("give exactly one of prompts, targets or objective")
        batch = images.shape[0]
        image_embeddings = self.encode_images(images)
        if objective is not None:
            return objective_loss(image_embeddings, objective)
        if prompts is not None:
            if isinstance(prompts, str):
                prompts = [prompts]
            if len(prompts) not in (1, batch):
                raise ValueError(f"{len(prompts)} prompts for {batch} images: give 1 or {batch}")
            target_embeddings = self.encode_text(prompts)
        else:
            assert targets is not None
            if len(targets) != len(self.members):
                raise ValueError(f"{len(targets)} targets for {len(self.members)} models")
            if all(target is None for target in targets):
                raise ValueError("every target is None")
            kept = [i for i, target in enumerate(targets) if target is not None]
            image_embeddings = [image_embeddings[i] for i in kept]
            targets = [targets[i] for i in kept]
            target_embeddings = []
            for target, embeddings in zip(targets, image_embeddings, strict=True):
                target = target.to(device=embeddings.device, dtype=torch.float32)
                target = target[None] if target.ndim == 1 else target
                if (
                    target.ndim != 2
                    or target.shape[0] not in (1, batch)
                    or target.shape[1] != embeddings.shape[1]
                ):
                    raise ValueError(
                        f"target of shape {tuple(target.shape)} for image embeddings "
                        f"{tuple(embeddings.shape)}: give [D] or [B,D]"
                    )
                target_embeddings.append(F.normalize(target, dim=-1))
        per_model = [
            -(embeddings * target).sum(dim=-1).mean()
            for embeddings, target in zip(image_embeddings, target_embeddings, strict=True)
        ]
        return torch.stack(per_model).mean()
