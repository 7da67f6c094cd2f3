"""Text-to-image diffusion models in the diffusers layout, as score distillation's
``DiffusionModel`` (``clipmesh.guidance.sds``).

A folder holds ``unet/``, ``text_encoder/``, ``tokenizer/`` and ``scheduler/`` (diffusers'
and transformers' ``save_pretrained`` layout) and, for a latent model such as Stable
Diffusion, ``vae/``: without it the model denoises pixels scaled to [-1, 1]. Loaded with
``from_pretrained`` from the local folder alone (``clipmesh.weights.diffusion_models`` finds
or fetches it), frozen, fp16 on CUDA and MPS, fp32 on the CPU.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

__all__ = ["DiffusersModel", "diffusers_missing", "load_diffusion_model"]

log = logging.getLogger(__name__)


def diffusers_missing() -> str | None:
    """Why diffusion guidance cannot run here (diffusers or transformers not importable),
    or None."""
    for module in ("diffusers", "transformers"):
        try:
            __import__(module)
        except ImportError as error:
            return f"{module} is not installed ({error}); run 'make setup' or Install Dependencies"
    return None


class DiffusersModel(nn.Module):
    """A frozen text-conditioned UNet with its text encoder, tokenizer, noise schedule and
    (for latent models) VAE.

    Attributes:
        resolution: image side the model reads, pixels (the VAE's sample size, or the UNet's
            for a pixel model).
        alphas_cumprod: [T] float32 of the scheduler's training schedule.
    """

    def __init__(self, unet, text_encoder, tokenizer, alphas_cumprod: Tensor, vae=None) -> None:
        super().__init__()
        self.unet, self.text_encoder, self.vae = unet, text_encoder, vae
        self.tokenizer = tokenizer
        self.register_buffer("alphas_cumprod", alphas_cumprod.float(), persistent=False)
        if vae is not None:
            self.resolution = int(vae.config.sample_size)
            self.latent_scale = float(vae.config.scaling_factor)
        else:
            self.resolution = int(unet.config.sample_size)
        self.requires_grad_(False)
        self.eval()

    @property
    def dtype(self) -> torch.dtype:
        return self.unet.dtype

    def encode_text(self, prompts: Sequence[str]) -> Tensor:
        """[P, L, D] last hidden states of the text encoder (the UNet's cross-attention
        input), padded to the tokenizer's length."""
        tokens = self.tokenizer(
            list(prompts),
            padding="max_length",
            max_length=self.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        ).input_ids.to(self.alphas_cumprod.device)
        return self.text_encoder(tokens)[0].to(self.dtype)

    def encode_images(self, images: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Latents [B, C, h, w] of images [B, 3, H, W] in [0, 1]: the VAE posterior's sample
        (drawn from ``generator``) times its scaling factor, with the gradient through the
        encoder; or, for a pixel model, the pixels in [-1, 1]."""
        pixels = (images * 2.0 - 1.0).to(self.dtype)
        if self.vae is None:
            return pixels
        posterior = self.vae.encode(pixels).latent_dist
        return posterior.sample(generator=generator) * self.latent_scale

    def predict_noise(self, noisy: Tensor, t: Tensor, text: Tensor) -> Tensor:
        return self.unet(noisy.to(self.dtype), t, encoder_hidden_states=text).sample


def load_diffusion_model(folder: str | Path, device: torch.device) -> DiffusersModel:
    """The model of a local diffusers folder on ``device`` (fp16 on CUDA/MPS, else fp32);
    reads nothing but the folder. ``FileNotFoundError`` names a missing part."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from diffusers.utils import logging as diffusers_logging
    from transformers import CLIPTextModel, CLIPTokenizer

    folder = Path(folder)
    for part in ("unet", "text_encoder", "tokenizer", "scheduler"):
        if not (folder / part).is_dir():
            raise FileNotFoundError(f"the diffusion model {folder} has no {part}/ folder")
    dtype = torch.float16 if device.type in ("cuda", "mps") else torch.float32
    before = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()  # its hint to install accelerate, once a part
    try:
        common = {"torch_dtype": dtype, "local_files_only": True}
        unet = UNet2DConditionModel.from_pretrained(folder / "unet", **common)
        vae = None
        if (folder / "vae").is_dir():
            vae = AutoencoderKL.from_pretrained(folder / "vae", **common)
        text_encoder = CLIPTextModel.from_pretrained(folder / "text_encoder", **common)
        tokenizer = CLIPTokenizer.from_pretrained(folder / "tokenizer", local_files_only=True)
        scheduler = DDPMScheduler.from_pretrained(folder / "scheduler", local_files_only=True)
    finally:
        diffusers_logging.set_verbosity(before)
    log.info("diffusion model %s (%s, %s)", folder, "latent" if vae else "pixel", dtype)
    model = DiffusersModel(unet, text_encoder, tokenizer, scheduler.alphas_cumprod, vae)
    return model.to(device)
