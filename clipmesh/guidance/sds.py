"""Score distillation (SDS) from a text-to-image diffusion model: the renders pulled toward
what the model, told the prompt, would denoise them into (DreamFusion, Poole et al. 2022).

For a batch of renders x, encoded to latents z = E(x) with the gradient through the encoder,
a noise level t ~ U[t_low, t_high] a view and noise eps ~ N(0, I):

    z_t = sqrt(a_t) z + sqrt(1 - a_t) eps                        (a_t: alphas_cumprod[t])
    eps_hat = eps_u + s (eps_c - eps_u)                           (classifier-free guidance)
    g = w(t) (eps_hat - eps)
    loss = 0.5 ||z - stopgrad(z - g)||^2 / B

so that d loss / d z = g / B: the model's Jacobian is never formed. ``eps_c`` is the model's
noise prediction told the prompt (with a view suffix by the camera's azimuth and elevation,
DreamFusion's answer to objects with a face on every side), ``eps_u`` told the negative prompt
(the empty prompt when there is none). Every choice and its source is in docs/GUIDANCE.md.

``ScoreDistillation`` takes any ``DiffusionModel``: ``clipmesh.guidance.diffusion`` wraps
Stable Diffusion family checkpoints (diffusers) and pixel-space models in it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = [
    "VIEWS",
    "WEIGHTINGS",
    "DiffusionModel",
    "ScoreDistillation",
    "guided_noise",
    "noise_weights",
    "sample_timesteps",
    "sds_loss",
    "timestep_bounds",
    "view_names",
    "view_prompt",
]

#: View name -> the suffix its prompt gets (DreamFusion's view-dependent conditioning;
#: threestudio's prompt_processors/base.py).
VIEWS = {
    "front": ", front view",
    "side": ", side view",
    "back": ", back view",
    "overhead": ", overhead view",
}
# threestudio's thresholds (prompt_processors/base.py, PromptProcessor.Config), in degrees:
# overhead above 60 deg of elevation; else front within 45 deg of azimuth 0, back within 45
# deg of 180, side between.
OVERHEAD_DEG = 60.0
FRONT_DEG = 45.0
BACK_DEG = 45.0

#: w(t) by name, of a_t = alphas_cumprod[t]: "sds", 1 - a_t (DreamFusion's sigma_t^2);
#: "uniform", 1; "fantasia3d", sqrt(a_t) (1 - a_t) (threestudio's stable_diffusion_guidance.py).
WEIGHTINGS = ("sds", "uniform", "fantasia3d")


class DiffusionModel(Protocol):
    """What score distillation needs of a text-conditioned noise-predicting model."""

    #: Side of the square images the model reads, pixels.
    resolution: int
    #: [T] float32, the cumulative products of 1 - beta_t of its training schedule.
    alphas_cumprod: Tensor

    def encode_text(self, prompts: Sequence[str]) -> Tensor:
        """[P, L, D] conditioning of P prompts (no gradient)."""
        ...

    def encode_images(self, images: Tensor, generator: torch.Generator | None) -> Tensor:
        """Latents [B, C, h, w] of images [B, 3, resolution, resolution] in [0, 1],
        differentiable (a pixel-space model returns its own input scaling); a sampling
        encoder draws from ``generator``."""
        ...

    def predict_noise(self, noisy: Tensor, t: Tensor, text: Tensor) -> Tensor:
        """The noise [B, C, h, w] in ``noisy`` latents at integer steps ``t`` [B], told the
        conditioning ``text`` [B, L, D]."""
        ...


def view_names(azimuth_deg: Tensor, elevation_deg: Tensor) -> list[str]:
    """The view (a key of VIEWS) of each camera, by its azimuth (0 the front) and elevation,
    degrees [B]."""
    azimuth = torch.remainder(azimuth_deg.detach().double().cpu() + 180.0, 360.0) - 180.0
    elevation = elevation_deg.detach().double().cpu()
    names = []
    for az, el in zip(azimuth.tolist(), elevation.tolist(), strict=True):
        if el > OVERHEAD_DEG:
            names.append("overhead")
        elif abs(az) < FRONT_DEG:
            names.append("front")
        elif abs(az) > 180.0 - BACK_DEG:
            names.append("back")
        else:
            names.append("side")
    return names


def view_prompt(prompt: str, view: str | None) -> str:
    """``prompt`` with the suffix of ``view`` (None: as it is)."""
    return prompt if view is None else prompt + VIEWS[view]


def timestep_bounds(
    progress: float, steps: int, t_min: float, t_max: tuple[float, float]
) -> tuple[int, int]:
    """The integer steps [low, high] t is drawn from at ``progress`` (0 the run's start, 1 its
    end) of a model trained over ``steps``: low = steps * t_min; the upper end's fraction
    falls linearly from t_max[0] to t_max[1] over the run (never below low)."""
    progress = min(max(progress, 0.0), 1.0)
    high_fraction = t_max[0] + (t_max[1] - t_max[0]) * progress
    low = int(steps * t_min)
    high = min(max(low, int(steps * high_fraction)), steps - 1)
    return low, high


def sample_timesteps(n: int, low: int, high: int, generator: torch.Generator) -> Tensor:
    """[n] int64 steps uniform in [low, high] (both included), on the generator's device."""
    return torch.randint(low, high + 1, (n,), generator=generator, device=generator.device)


def guided_noise(conditional: Tensor, unconditional: Tensor, scale: float) -> Tensor:
    """Classifier-free guidance (Ho and Salimans 2021): eps_u + scale (eps_c - eps_u)."""
    return unconditional + scale * (conditional - unconditional)


def noise_weights(alphas_cumprod: Tensor, t: Tensor, weighting: str) -> Tensor:
    """w(t) [B,1,1,1] (WEIGHTINGS) of steps ``t`` [B]."""
    a = alphas_cumprod.to(t.device)[t].view(-1, 1, 1, 1)
    if weighting == "sds":
        return 1.0 - a
    if weighting == "uniform":
        return torch.ones_like(a)
    if weighting == "fantasia3d":
        return a.sqrt() * (1.0 - a)
    raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")


def sds_loss(latents: Tensor, grad: Tensor) -> Tensor:
    """0.5 ||z - stopgrad(z - g)||^2 / B for latents z [B, ...] and the step g: its gradient
    in z is g / B exactly, whatever z is."""
    target = (latents - grad).detach()
    return 0.5 * F.mse_loss(latents, target, reduction="sum") / latents.shape[0]


class ScoreDistillation:
    """The SDS loss of a ``DiffusionModel`` for batches of renders.

    Args:
        model: the diffusion model (frozen; its parameters get no gradient).
        guidance_scale: classifier-free guidance's scale s.
        t_min, t_max: the range t is drawn from, as fractions of the model's steps
            (``timestep_bounds``: t_max anneals from its first value to its second).
        weighting: w(t), one of WEIGHTINGS.
        view_prompts: the prompt gets each view's suffix (VIEWS).
    """

    def __init__(
        self,
        model: DiffusionModel,
        *,
        guidance_scale: float = 100.0,
        t_min: float = 0.02,
        t_max: tuple[float, float] = (0.98, 0.5),
        weighting: str = "sds",
        view_prompts: bool = True,
    ) -> None:
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        self.model = model
        self.guidance_scale = guidance_scale
        self.t_min, self.t_max = t_min, tuple(t_max)
        self.weighting = weighting
        self.view_prompts = view_prompts
        self._text: dict[str, Tensor] = {}

    def text_embeddings(self, prompts: Sequence[str]) -> Tensor:
        """[P, L, D] conditioning of ``prompts``, each encoded once a run."""
        missing = [p for p in dict.fromkeys(prompts) if p not in self._text]
        if missing:
            with torch.no_grad():
                encoded = self.model.encode_text(missing)
            self._text.update(zip(missing, encoded, strict=True))
        return torch.stack([self._text[p] for p in prompts])

    def loss(
        self,
        images: Tensor,
        prompt: str,
        negative: str,
        angles: tuple[Tensor, Tensor] | None,
        progress: float,
        generator: torch.Generator,
    ) -> Tensor:
        """The SDS loss of renders ``images`` [B, H, W, 3] in [0, 1] toward ``prompt``, its
        unconditional branch told ``negative`` ("" for none).

        ``angles``: each view's (azimuth, elevation) in degrees [B] for its prompt's suffix
        (None: no suffixes). ``progress``: how far the run is, 0 to 1 (the annealed t range).
        ``generator``: the steps' and noise's randomness (CPU, so runs repeat on any device).
        """
        model = self.model
        n = images.shape[0]
        side = model.resolution
        pixels = images.permute(0, 3, 1, 2)
        if pixels.shape[-2:] != (side, side):
            pixels = F.interpolate(pixels, (side, side), mode="bilinear", align_corners=False)
        latents = model.encode_images(pixels, generator)
        steps = int(model.alphas_cumprod.shape[0])
        low, high = timestep_bounds(progress, steps, self.t_min, self.t_max)
        t = sample_timesteps(n, low, high, generator).to(latents.device)
        noise = torch.randn(latents.shape, generator=generator, device=generator.device)
        noise = noise.to(latents.device, latents.dtype)
        views = view_names(*angles) if self.view_prompts and angles is not None else [None] * n
        text = self.text_embeddings([view_prompt(prompt, v) for v in views] + [negative] * n)
        with torch.no_grad():
            a = model.alphas_cumprod.to(latents.device)[t].view(-1, 1, 1, 1)
            noisy = a.sqrt() * latents + (1.0 - a).sqrt() * noise
            predicted = model.predict_noise(
                torch.cat([noisy, noisy]), torch.cat([t, t]), text.to(latents.device)
            )
            conditional, unconditional = predicted.float().chunk(2)
            guided = guided_noise(conditional, unconditional, self.guidance_scale)
            weights = noise_weights(model.alphas_cumprod, t, self.weighting)
            grad = torch.nan_to_num(weights * (guided - noise.float()))
        return sds_loss(latents.float(), grad)
