"""CLIP guidance: the L_CLIP term of the loss (docs/METHOD.md, "Loss").

``ClipGuidance`` wraps one or more frozen open_clip models (an ensemble). It embeds prompts once
(cached), embeds rendered views differentiably, and returns minus the mean cosine similarity
between the two, averaged over the ensemble's models.

The models are named by ``ModelSpec`` and loaded by ``clipmesh.weights.clip_models``: by
open_clip name and pretrained tag, from a local weights file, or random; their weights are
found in the Hugging Face cache or fetched there, and missing offline they are one
``OfflineError`` that says what to fetch and where to put it (``clipmesh.weights.hub``).

Images are the renderer's channels-last ``[B,H,W,3]`` floats in [0, 1] (docs/RENDERING.md).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..weights.clip_models import ModelEntry, ModelSpec, Tokenizer, load_model, resolve_weights
from ..weights.hub import OfflineError
from ..weights.names import canonical_model_name
from .objective import Objective, objective_loss

# ModelSpec, OfflineError, load_model, resolve_weights and the two types are clipmesh.weights'
# (fetching weights is not guidance), named here too: the guidance's callers know them so.
__all__ = [
    "PRECISIONS",
    "ClipGuidance",
    "ModelEntry",
    "ModelSpec",
    "OfflineError",
    "Tokenizer",
    "load_model",
    "resolve_weights",
]


#: The encoders' autocast dtypes (``ClipGuidance(precision=...)``); "auto" picks per device.
PRECISIONS = ("auto", "float32", "bfloat16", "float16")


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
        precision: one of ``PRECISIONS``: the encoders' autocast dtype; ``"auto"`` is bfloat16
            on CUDA and float32 elsewhere. The embeddings come back float32 whatever it is.
            ``python -m clipmesh.bench precision`` measures what each costs in the
            embeddings' and the gradients' directions (docs/BENCHMARKS.md).

    Attributes:
        input_sizes: each model's input side in pixels (height where not square).

    Every CLIP parameter is frozen and stays in eval mode, also under ``.train()``. By default
    the encoders run under bf16 autocast on CUDA (the embeddings come back float32), in float32
    on CPU and MPS.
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
        precision: str = "auto",
    ) -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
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
        # prior, trained for one CLIP model, is matched against; in open_clip's spelling, as
        # ModelSpec keeps it (ViT-B/32 is ViT-B-32).
        self.names: list[str | None] = [
            None if name is None else canonical_model_name(name) for name in names
        ]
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
        # "auto": bf16 on CUDA (tensor-core matmuls, half the activation memory, and the
        # exponent range of float32, so no gradient underflows); CPU and MPS stay float32
        # (CPU bf16 is slow, MPS autocast is partial).
        precision = self.precision
        if precision == "auto":
            precision = "bfloat16" if self.device.type == "cuda" else "float32"
        if precision == "float32":
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=getattr(torch, precision))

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
        images: Tensor | None,
        prompts: Sequence[str] | str | None = None,
        *,
        targets: Sequence[Tensor] | None = None,
        objective: Objective | None = None,
        image_embeddings: Sequence[Tensor] | None = None,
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

        ``image_embeddings``: the images' embeddings as ``encode_images(images)`` gives them
        (per model ``[B, D_m]``), where the caller has them already: they are scored and the
        images are not encoded again, so several losses of one batch of views share one
        encoding, its compute and its activations, and their gradients meet in one graph.
        ``images`` may then be None; given, it must be the ``B`` images they embed (only the
        count is checked).
        """
        if sum(x is not None for x in (prompts, targets, objective)) != 1:
            raise ValueError("give exactly one of prompts, targets or objective")
        if image_embeddings is None:
            if images is None:
                raise ValueError("give images or their image_embeddings")
            image_embeddings = self.encode_images(images)
        elif len(image_embeddings) != len(self.members) or any(
            e.ndim != 2 or e.shape[0] != image_embeddings[0].shape[0] for e in image_embeddings
        ):
            shapes = [tuple(e.shape) for e in image_embeddings]
            raise ValueError(
                f"image_embeddings of shapes {shapes} for {len(self.members)} models: "
                "give per model a [B, D] tensor"
            )
        batch = image_embeddings[0].shape[0]
        if images is not None and images.shape[0] != batch:
            raise ValueError(f"{images.shape[0]} images for {batch} image embeddings")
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
