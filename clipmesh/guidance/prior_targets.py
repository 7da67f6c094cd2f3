"""Image-embedding targets for the optimizer's prior loss, sampled once per prompt.

The diffusion prior turns a prompt's CLIP text embedding into plausible CLIP image embeddings;
the optimizer then pulls its renders toward them (the paper's L_prior). Sampling is slow
(1000 steps by default) and its result depends only on the prompt, the CLIP model, the prior
and the seed, so it is done once and cached on disk under those.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import torch

from ..cache import cache_root
from ..optim.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ..weights.names import canonical_model_name
from .clip import ClipGuidance
from .prior import SAMPLING_COND_DROP_PROB, DiffusionPrior

__all__ = ["PriorTargets", "default_cache_dir", "prior_member"]

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    """Where sampled embeddings are kept: ``$CLIPMESH_CACHE/prior``, else
    ``~/.cache/clipmesh/prior``."""
    return cache_root() / "prior"


def prior_member(clip_model: str, guidance: ClipGuidance) -> int:
    """The index of the guidance's member that a prior for ``clip_model`` guides.

    Names compare in open_clip's spelling (``canonical_model_name``: ViT-B/32 is ViT-B-32).
    Raises ValueError naming both when the guidance lacks that model: cheap, so a run checks
    it before it fetches or loads the prior.
    """
    clip_model = canonical_model_name(clip_model)
    if clip_model not in guidance.names:
        raise ValueError(
            f"the diffusion prior was trained for the CLIP model {clip_model!r}, but the "
            f"guidance uses {guidance.names}: a prior only guides the model whose "
            "embeddings it learned; add that model, or use a prior made for yours"
        )
    return guidance.names.index(clip_model)


class PriorTargets:
    """prompt -> per guidance model a target embedding ([D] or None), as ``generate`` takes.

    Args:
        prior: the diffusion prior.
        clip_model: the open_clip model name the prior was trained for (the paper's: ViT-B-32,
            or ViT-B/32: one model); the guidance must include that model, and only its member
            gets a target.
        guidance: the optimizer's CLIP guidance (for the text embeddings).
        samples: image embeddings sampled per prompt; their mean is the target.
        steps: None for full ancestral sampling (the paper's), else DDIM with that many steps.
        cond_scale: classifier-free guidance scale.
        seed: sampling seed.
        cache_dir: where samples are cached; None for ``default_cache_dir()``.
        prior_id: names the prior's weights in the cache key (e.g. the checkpoint's path and
            size); two different priors must not share cached samples.
    """

    def __init__(
        self,
        prior: DiffusionPrior,
        clip_model: str,
        guidance: ClipGuidance,
        *,
        samples: int = 1,
        steps: int | None = None,
        cond_scale: float = 1.0,
        seed: int = 0,
        cache_dir: str | os.PathLike | None = None,
        prior_id: str = "",
    ) -> None:
        clip_model = canonical_model_name(clip_model)
        self.member = prior_member(clip_model, guidance)
        self.prior, self.guidance, self.clip_model = prior, guidance, clip_model
        self.samples, self.steps, self.cond_scale, self.seed = samples, steps, cond_scale, seed
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.prior_id = prior_id
        text_dim = guidance.encode_text(["a"])[self.member].shape[-1]
        prior_dim = prior.cfg.dim
        if text_dim != prior_dim:
            raise ValueError(
                f"the diffusion prior works on {prior_dim}-d embeddings, but {clip_model!r} in "
                f"the guidance gives {text_dim}-d ones: they do not belong together"
            )

    def _key(self, prompt: str) -> str:
        settings = {
            "prompt": prompt,
            "clip": self.clip_model,
            "seed": self.seed,
            "samples": self.samples,
            "steps": self.steps,
            "cond_scale": self.cond_scale,
            # How a chain is drawn (prior.sample's defaults): samples drawn another way are
            # other samples.
            "chains_per_sample": 1,
            "cond_drop_prob": SAMPLING_COND_DROP_PROB,
            "prior": self.prior_id,
            "timesteps": self.prior.num_timesteps,
        }
        return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:32]

    def sample(self, prompt: str) -> torch.Tensor:
        """[D] the mean of ``samples`` unit image embeddings for the prompt (cached)."""
        path = self.cache_dir / f"{self._key(prompt)}.pt"
        if path.exists():
            try:
                return load_checkpoint(path)["embedding"]
            except (CheckpointError, KeyError):
                log.warning("ignoring the damaged cached prior sample %s", path)
        text = self.guidance.encode_text([prompt])[self.member]
        text = text.to(next(self.prior.parameters()).device).expand(self.samples, -1)
        # Drawn on the CPU whatever the prior runs on: a seed gives the same target on every
        # device (a CUDA generator draws other numbers).
        generator = torch.Generator().manual_seed(self.seed)
        log.info(
            "sampling the diffusion prior for %r (%s)",
            prompt,
            "full" if self.steps is None else f"DDIM {self.steps} steps",
        )
        with torch.no_grad():
            if self.steps is None:
                images = self.prior.sample(text, cond_scale=self.cond_scale, generator=generator)
            else:
                images = self.prior.sample_ddim(
                    text, steps=self.steps, cond_scale=self.cond_scale, generator=generator
                )
        embedding = torch.nn.functional.normalize(images.float(), dim=-1).mean(0).cpu()
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        save_checkpoint(path, {"embedding": embedding, "prompt": prompt})
        return embedding

    def __call__(self, prompt: str) -> list[torch.Tensor | None]:
        targets: list[torch.Tensor | None] = [None] * len(self.guidance.names)
        targets[self.member] = self.sample(prompt)
        return targets
