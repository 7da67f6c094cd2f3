"""A tiny Stable-Diffusion-architecture model built in-process (random weights, no download).

``write_tiny_diffusion(folder, seed)`` (``python tests/tiny_diffusion.py FOLDER``) saves a
diffusers-layout folder: a 2-level ``UNet2DConditionModel`` with cross-attention, a 2-level
``AutoencoderKL`` (16^2 images to 4 x 8^2 latents), a 1-layer ``CLIPTextModel`` with a
``CLIPTokenizer`` over a character vocabulary (the offline diffusion training's own
``character_text_encoder``), and Stable Diffusion's own ``DDPMScheduler``
schedule (scaled linear betas, 0.00085 to 0.012, 1000 steps). Loaded by
``clipmesh.guidance.diffusion.load_diffusion_model`` exactly as a real checkpoint's folder is;
a forward and backward takes milliseconds.
"""

from __future__ import annotations

from pathlib import Path

import torch

RESOLUTION = 16  # image side the tiny model reads
TEXT_LENGTH = 24  # the tokenizer's padded length


def write_tiny_diffusion(folder: Path, seed: int = 0, latent: bool = True) -> Path:
    """The tiny model's folder (created); ``latent`` False leaves the VAE out (a model that
    denoises 3-channel pixels)."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel

    from clipmesh.training.offline_diffusion import character_text_encoder

    folder = Path(folder)
    torch.manual_seed(seed)
    channels = 4 if latent else 3
    side = RESOLUTION // 2 if latent else RESOLUTION
    unet = UNet2DConditionModel(
        sample_size=side,
        in_channels=channels,
        out_channels=channels,
        layers_per_block=1,
        block_out_channels=(8, 16),
        norm_num_groups=4,
        cross_attention_dim=16,
        attention_head_dim=2,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
    )
    unet.save_pretrained(folder / "unet")
    if latent:
        vae = AutoencoderKL(
            in_channels=3,
            out_channels=3,
            latent_channels=4,
            block_out_channels=(8, 8),
            norm_num_groups=4,
            layers_per_block=1,
            down_block_types=("DownEncoderBlock2D",) * 2,
            up_block_types=("UpDecoderBlock2D",) * 2,
            sample_size=RESOLUTION,
        )
        vae.save_pretrained(folder / "vae")
    tokenizer, text = character_text_encoder(folder / "tokenizer", TEXT_LENGTH, 16, 1, 2)
    tokenizer.save_pretrained(folder / "tokenizer")
    text.save_pretrained(folder / "text_encoder")
    DDPMScheduler(
        num_train_timesteps=1000,
        beta_schedule="scaled_linear",
        beta_start=0.00085,
        beta_end=0.012,
    ).save_pretrained(folder / "scheduler")
    return folder


if __name__ == "__main__":
    # ``python tests/tiny_diffusion.py FOLDER``: writes the model, prints its folder (for the
    # Blender-side tests, whose interpreter may lack torch).
    import sys

    print(write_tiny_diffusion(Path(sys.argv[1])))
