"""What CLIP's reduced precisions change in what guides the optimizer.

The same renders (the benchmarks' limit surface with random maps, the paper's cameras, lights
and backgrounds, downsampled to the model's input) go through one ``ClipGuidance`` at each of
its precisions. Against float32, per image: the cosine between the image embeddings, and the
cosine between the loss's gradients with respect to the render, with the ratio of their norms.
The optimizer follows the gradients' direction (Adam rescales their size per parameter), so
their cosine is the figure that matters; the embeddings' cosine bounds how far the loss's
value moves. Random CLIP weights unless the model has a tag: only the arithmetic is compared.
"""

from __future__ import annotations

import platform

import torch
import torch.nn.functional as F

from ..guidance import ClipGuidance, ModelSpec
from ..render.augment import downsample, random_backgrounds
from ..render.camera import light_directions, sample_cameras
from ..render.renderer import RenderMesh, render
from .raster import benchmark_surface

PROMPT = "a red chair"


def _renders(views: int, res: int, size: int, device: torch.device, seed: int) -> torch.Tensor:
    """[views, size, size, 3] renders at ``res``^2 downsampled to the model's ``size``."""
    generator = torch.Generator().manual_seed(seed)
    surface, control = benchmark_surface(1, device)
    albedo = torch.rand(256, 256, 4, generator=generator).to(device)
    normal_map = torch.rand(256, 256, 3, generator=generator).to(device)
    mesh = RenderMesh(
        surface(control),
        surface.normals(control),
        torch.from_numpy(surface.faces).to(device),
        torch.from_numpy(surface.uvs).to(device),
        torch.from_numpy(surface.uv_faces).to(device),
        albedo,
        normal_map,
    )
    cameras = sample_cameras(views, generator=generator).to(device)
    lights = light_directions(cameras, generator).to(device)
    background = random_backgrounds(views, res, res, generator, device=device)
    with torch.no_grad():
        image = render(mesh, cameras, res, background, light_pos=lights).image
    return downsample(image, size) if size != res else image


def _embedding_and_gradient(
    guidance: ClipGuidance, renders: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The renders' image embeddings [B, D] and d(loss)/d(render) [B, H*W*3], float32."""
    images = renders.clone().requires_grad_(True)
    embeddings = guidance.encode_images(images)
    loss = guidance.loss(images, PROMPT, image_embeddings=embeddings)
    (gradient,) = torch.autograd.grad(loss, images)
    return embeddings[0].detach().float(), gradient.flatten(1).float()


def run(
    model: str = "ViT-B-32",
    tag: str | None = None,
    views: int = 4,
    res: int = 224,
    precisions: tuple[str, ...] = ("bfloat16", "float16"),
    device: str = "cpu",
    seed: int = 0,
) -> dict:
    """Each of ``precisions`` against float32 on the same renders; returns JSON.

    A precision the device cannot autocast to is reported as ``{"error": ...}``.
    """
    dev = torch.device(device)
    guidance = ClipGuidance([ModelSpec(model, tag)], device=dev, precision="float32")
    renders = _renders(views, res, guidance.input_sizes[0], dev, seed)
    reference_embedding, reference_gradient = _embedding_and_gradient(guidance, renders)
    result: dict = {
        "benchmark": "precision",
        "device": device if dev.type != "cpu" else f"cpu ({platform.machine()})",
        "clip": model if tag is None else f"{model}:{tag}",
        "views": views,
        "res": res,
        "precisions": {},
    }
    for precision in precisions:
        guidance.precision = precision
        try:
            embedding, gradient = _embedding_and_gradient(guidance, renders)
        except RuntimeError as error:  # no autocast to that dtype on this device
            result["precisions"][precision] = {"error": str(error).splitlines()[0]}
            continue
        embedding_cos = F.cosine_similarity(embedding, reference_embedding, dim=1)
        gradient_cos = F.cosine_similarity(gradient, reference_gradient, dim=1)
        norm_ratio = gradient.norm(dim=1) / reference_gradient.norm(dim=1)
        result["precisions"][precision] = {
            "embedding_cos_min": round(float(embedding_cos.min()), 6),
            "embedding_cos_mean": round(float(embedding_cos.mean()), 6),
            "gradient_cos_min": round(float(gradient_cos.min()), 6),
            "gradient_cos_mean": round(float(gradient_cos.mean()), 6),
            "gradient_norm_ratio_mean": round(float(norm_ratio.mean()), 4),
        }
    guidance.precision = "auto"
    return result
