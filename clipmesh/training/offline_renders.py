"""The training and evaluation images of the shipped offline CLIP models (docs/OFFLINE_MODEL.md).

Renders, by the project's own differentiable renderer, of the vocabulary's six closed
primitives in its nine colours (``clipmesh.guidance.shipped``), from the optimizer's random
views, lights, image offsets and backgrounds.

How the training data is made, and why:

- Geometry and lighting are rendered once per view with a white, opaque albedo on black; the
  render of that view in colour ``c`` over background ``B`` is then ``c * S + B * (1 - A)``
  (``S`` the shaded white render, ``A`` its coverage): the renderer's shading is linear in
  the albedo. So every training step composites fresh colours and backgrounds onto a pool of
  renders (``render_pool``, ``composite_batch``) at almost no cost. Evaluation renders every
  view in full, through ``render`` (``render_caption_views``).
- Views: a quarter of them exactly the optimizer's under the paper's preset
  (``OPTIMIZER_VIEWS``: elevation 90 * Beta(1, 5), fov 30-90 deg, distance 5-12
  bounding-sphere radii), what the guiding model is shown; three quarters "framed"
  (elevation uniform in 0-50 deg, fov 30-60 deg, distance 3-7 radii), where the object is
  large enough at the models' 64 px to tell a cube from a cylinder, and the held-out 45 deg
  evaluation pose is inside what the models know (as it is for a real CLIP). All with image
  offsets up to 0.25, cosine-sampled lights and ``random_backgrounds`` (made at 4x the input
  size and downsampled, as the optimizer's 512^2 backgrounds reach CLIP).
- Another renderer's images (``RenderedSet``: Blender's Cycles, one set per rig, ``pooled``
  to train on several) are few per class, so each
  draw is varied as a photograph or another set-up varies it (``vary_rendered``): mirrored,
  rolled, zoomed and shifted, and its tone curve, contrast and saturation changed, the hue
  never (the colour words are hues and lightnesses).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import TriangleMesh, vertex_normals
from ..guidance.shipped import COLOURS, SHAPES
from ..optim.config import preset
from ..render.augment import downsample, random_backgrounds
from ..render.camera import (
    Cameras,
    held_out_camera,
    image_offsets,
    light_directions,
    sample_cameras,
    view_angles,
)
from ..render.renderer import RenderMesh, render

__all__ = [
    "MAX_OFFSET",
    "OPTIMIZER_VIEWS",
    "RenderedSet",
    "ShadingPool",
    "composite_batch",
    "draw_rendered",
    "jittered",
    "load_rendered_set",
    "normalized_mesh",
    "pooled",
    "render_caption_views",
    "render_pool",
    "vary_rendered",
]

#: The optimizer's views that a quarter of the training views copy: the paper's reference
#: run, the ranges the shipped models were trained on.
OPTIMIZER_VIEWS = preset("paper")
#: Image-space offsets of every training view, in NDC (the object off the image centre).
MAX_OFFSET = 0.25
# The framed views (module doc).
FRAMED_FOV_DEG = (30.0, 60.0)
FRAMED_DISTANCE = (3.0, 7.0)
FRAMED_ELEVATION_MAX = 50.0
# Backgrounds are made at this multiple of the input size, then downsampled.
BACKGROUND_SUPERSAMPLE = 4
# Colour jitter per channel (uniform +-), so that "red" is a range, not one value.
COLOUR_JITTER = 0.06
# Views rendered at once into the pool, each chunk with its own stretch of the primitive.
POOL_CHUNK = 24
#: How a drawn image of another renderer's set is varied (``vary_rendered``), each uniform in
#: its range per image: camera roll (degrees), zoom (image scale), shift (NDC, each axis),
#: the tone curve's gamma (its log2 within +-RENDERED_LOG2_GAMMA: 0.78 to 1.27), contrast
#: about the image's mean, and saturation about each pixel's luma.
RENDERED_ROLL_DEG = 12.0
RENDERED_ZOOM = (0.85, 1.2)
RENDERED_SHIFT = 0.1
RENDERED_LOG2_GAMMA = 0.35
RENDERED_CONTRAST = (0.75, 1.3)
RENDERED_SATURATION = (0.75, 1.3)
# Rec. 709 luma weights (sRGB primaries).
LUMA = (0.2126, 0.7152, 0.0722)


def normalized_mesh(mesh: TriangleMesh, scale: Sequence[float] = (1.0, 1.0, 1.0)) -> RenderMesh:
    """A white, opaque RenderMesh of ``mesh`` scaled per axis, then framed as the optimizer
    frames a scene: bounding-box centre at the origin, bounding-sphere radius 1. Smooth
    (area-weighted) vertex normals."""
    v = mesh.vertices * np.asarray(scale, dtype=np.float64)
    v = v - (v.min(0) + v.max(0)) / 2
    v = v / np.linalg.norm(v, axis=1).max()
    return RenderMesh(
        positions=torch.tensor(v, dtype=torch.float32),
        normals=torch.tensor(vertex_normals(v, mesh.faces), dtype=torch.float32),
        tris=torch.tensor(mesh.faces, dtype=torch.int64),
        uvs=torch.tensor(mesh.uvs, dtype=torch.float32),
        uv_faces=torch.tensor(mesh.uv_faces, dtype=torch.int64),
        albedo=torch.ones(1, 1, 4),
    )


def framed_cameras(n: int, generator: torch.Generator) -> Cameras:
    """Random "framed" views (module doc): elevation U[0, 50] deg, fov 30-60, distance 3-7."""
    return sample_cameras(
        n,
        generator=generator,
        fov=FRAMED_FOV_DEG,
        distance=FRAMED_DISTANCE,
        elevation_max_deg=FRAMED_ELEVATION_MAX,
        elevation_beta=1.0,
    )


def _concat(parts: Sequence[Cameras]) -> Cameras:
    return Cameras(
        view=torch.cat([c.view for c in parts]),
        proj=torch.cat([c.proj for c in parts]),
        eye=torch.cat([c.eye for c in parts]),
        fov_deg=torch.cat([c.fov_deg for c in parts]),
        target=torch.cat([c.target for c in parts]),
    )


def training_cameras(n: int, generator: torch.Generator) -> Cameras:
    """n // 4 of the optimizer's views (``OPTIMIZER_VIEWS``), then framed views."""
    first = n // 4
    optimizer_views = sample_cameras(
        first,
        generator=generator,
        fov=OPTIMIZER_VIEWS.fov_deg,
        distance=OPTIMIZER_VIEWS.distance,
        elevation_max_deg=OPTIMIZER_VIEWS.elevation_max_deg,
        elevation_beta=OPTIMIZER_VIEWS.elevation_beta,
    )
    return _concat([optimizer_views, framed_cameras(n - first, generator)])


def _backgrounds(n: int, size: int, generator: torch.Generator) -> torch.Tensor:
    """[n,size,size,3] random_backgrounds made at BACKGROUND_SUPERSAMPLE x size, downsampled."""
    big = size * BACKGROUND_SUPERSAMPLE
    return downsample(random_backgrounds(n, big, big, generator), size)


@dataclass
class ShadingPool:
    """Per shape, renders of white opaque meshes on black: shading ``S`` [N,s,s,1] and
    coverage ``A`` [N,s,s,1] (float16, at the model's input size), and each view's camera
    angles [N,2] (azimuth, elevation in degrees, ``render.camera.view_angles``)."""

    shading: dict[str, torch.Tensor]
    coverage: dict[str, torch.Tensor]
    angles: dict[str, torch.Tensor]


def _render_chunk(
    mesh: TriangleMesh,
    stretch: torch.Tensor,
    n: int,
    size: int,
    generator: torch.Generator,
    views: Callable[[int, torch.Generator], Cameras],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Shading and coverage [n,size,size,1] of ``mesh`` stretched per axis, rendered at twice
    ``size`` from n cameras of ``views`` and downsampled, and the views' angles [n,2]."""
    res = 2 * size
    cameras = views(n, generator)
    lights = light_directions(cameras, generator)
    offsets = image_offsets(n, generator, MAX_OFFSET)
    with torch.no_grad():
        out = render(
            normalized_mesh(mesh, stretch.tolist()),
            cameras,
            res,
            torch.zeros(1, res, res, 3),
            light_pos=lights,
            layers=1,
            offsets=offsets,
        )
    shading = downsample(out.image[..., :1], size).half()
    angles = torch.stack(view_angles(cameras), dim=1).float()
    return shading, downsample(out.alpha, size).clamp(0, 1).half(), angles


def render_pool(
    views_per_shape: int,
    size: int,
    generator: torch.Generator,
    views: Callable[[int, torch.Generator], Cameras] = training_cameras,
) -> ShadingPool:
    """Render the geometry-and-lighting pool of every shape at ``size``, from ``views``'
    cameras (by default ``training_cameras``).

    Each chunk of POOL_CHUNK views gets its own mild per-axis stretch of the primitive
    (0.85-1.15), so the models see a family of cubes, not one cube.
    """
    shading, coverage, angles = {}, {}, {}
    for name, make in SHAPES.items():
        mesh = make()
        s_parts, a_parts, angle_parts = [], [], []
        done = 0
        while done < views_per_shape:
            n = min(POOL_CHUNK, views_per_shape - done)
            stretch = 0.85 + 0.3 * torch.rand(3, generator=generator, dtype=torch.float64)
            if name in ("sphere", "cube", "torus"):
                # Their identity is their symmetry: keep x = y (a torus stays round).
                stretch[1] = stretch[0]
            s, a, view = _render_chunk(mesh, stretch, n, size, generator, views)
            s_parts.append(s)
            a_parts.append(a)
            angle_parts.append(view)
            done += n
        shading[name] = torch.cat(s_parts)
        coverage[name] = torch.cat(a_parts)
        angles[name] = torch.cat(angle_parts)
    return ShadingPool(shading, coverage, angles)


def jittered(colour: Sequence[float], n: int, generator: torch.Generator) -> torch.Tensor:
    """[n,3] colours within +-COLOUR_JITTER of ``colour``, clamped to [0, 1]."""
    base = torch.tensor(colour, dtype=torch.float32)
    noise = (2 * torch.rand(n, 3, generator=generator) - 1) * COLOUR_JITTER
    return (base + noise).clamp(0.0, 1.0)


def composite_batch(
    pool: ShadingPool,
    shapes: Sequence[str],
    colours: torch.Tensor,
    generator: torch.Generator,
    picked: list[int] | None = None,
    background: torch.Tensor | None = None,
) -> torch.Tensor:
    """[B,s,s,3] images: a random pool view of each shape, in each colour [B,3], over
    ``background`` ([B,s,s,3] or broadcastable; None: a fresh random background each); each
    view's index in its shape's pool is appended to ``picked``."""
    size = next(iter(pool.shading.values())).shape[1]
    images_s, images_a = [], []
    for shape in shapes:
        k = int(torch.randint(len(pool.shading[shape]), (1,), generator=generator))
        if picked is not None:
            picked.append(k)
        images_s.append(pool.shading[shape][k])
        images_a.append(pool.coverage[shape][k])
    s = torch.stack(images_s).float()
    a = torch.stack(images_a).float()
    if background is None:
        background = _backgrounds(len(shapes), size, generator)
    return colours[:, None, None, :] * s + background * (1.0 - a)


@dataclass
class RenderedSet:
    """Another renderer's images of the vocabulary's classes, at the model's input size:
    ``images`` [N,s,s,3] float16 sRGB in [0, 1] (as an 8-bit file reaches CLIP), ``labels``
    [N] int64 indices into ``classes()``, ``rig`` the set-up that made them."""

    images: torch.Tensor
    labels: torch.Tensor
    rig: str

    def of_class(self, label: int) -> torch.Tensor:
        """Indices [k] of the images of class ``label``."""
        return torch.nonzero(self.labels == label).flatten()


def load_rendered_set(path: Path, size: int | None = None) -> RenderedSet:
    """Read a set written by ``tools/render_blender_shapes.py`` and resize it to ``size``
    (antialiased bicubic, as ClipGuidance resizes a reference image; None: as stored)."""
    with np.load(path) as data:
        pixels = torch.from_numpy(data["images"]).float() / 255.0
        labels = torch.from_numpy(data["labels"]).long()
        rig = json.loads(str(data["meta"]))["rig"]
    if size is not None and pixels.shape[1] != size:
        pixels = downsample(pixels, size).clamp(0.0, 1.0)
    return RenderedSet(pixels.half(), labels, rig)


def pooled(sets: Sequence[RenderedSet]) -> RenderedSet:
    """One set of the images of ``sets`` (at one size), in their order; its ``rig`` names them
    all ("train+studio")."""
    sizes = {tuple(s.images.shape[1:]) for s in sets}
    if len(sizes) != 1:
        raise ValueError(f"rendered sets of different image sizes cannot be pooled: {sizes}")
    if len(sets) == 1:
        return sets[0]
    return RenderedSet(
        torch.cat([s.images for s in sets]),
        torch.cat([s.labels for s in sets]),
        "+".join(s.rig for s in sets),
    )


def draw_rendered(
    rendered: RenderedSet,
    labels: Sequence[int],
    generator: torch.Generator,
    vary: bool = False,
) -> torch.Tensor:
    """[B,s,s,3]: a random image of each class in ``labels`` from ``rendered``, mirrored left
    to right with probability 1/2 (every shape of the vocabulary is mirror-symmetric), then
    with ``vary`` each varied by ``vary_rendered``."""
    images = []
    for label in labels:
        choices = rendered.of_class(label)
        if len(choices) == 0:
            raise ValueError(f"the {rendered.rig!r} set has no image of class {label}")
        k = choices[int(torch.randint(len(choices), (1,), generator=generator))]
        image = rendered.images[k].float()
        if bool(torch.rand(1, generator=generator) < 0.5):
            image = image.flip(1)
        images.append(image)
    drawn = torch.stack(images)
    return vary_rendered(drawn, generator) if vary else drawn


def _uniform(n: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(n, generator=generator)


def vary_rendered(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """[B,s,s,3] sRGB images in [0, 1] -> the same, each with its own random view and tone
    (the ``RENDERED_*`` ranges): rolled about the image centre, zoomed and shifted (bilinear,
    edges extended: the backgrounds are smooth there), then the tone curve (x^gamma), the
    contrast about the image's mean and the saturation about each pixel's luma, clamped to
    [0, 1]. Hue is kept: a red stays red however bright."""
    n = len(images)
    roll = torch.deg2rad(_uniform(n, -RENDERED_ROLL_DEG, RENDERED_ROLL_DEG, generator))
    zoom = _uniform(n, *RENDERED_ZOOM, generator)
    shift = _uniform(2 * n, -RENDERED_SHIFT, RENDERED_SHIFT, generator).view(n, 2)
    cos, sin = torch.cos(roll) / zoom, torch.sin(roll) / zoom
    # Output pixel -> where it samples the input (normalized coordinates, y down).
    theta = torch.stack(
        [torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1
    )
    x = images.permute(0, 3, 1, 2)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    x = x.permute(0, 2, 3, 1).clamp(0.0, 1.0)
    gamma = torch.exp2(_uniform(n, -RENDERED_LOG2_GAMMA, RENDERED_LOG2_GAMMA, generator))
    contrast = _uniform(n, *RENDERED_CONTRAST, generator)
    saturation = _uniform(n, *RENDERED_SATURATION, generator)
    x = x.pow(gamma[:, None, None, None])
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = mean + contrast[:, None, None, None] * (x - mean)
    luma = (x * torch.tensor(LUMA)).sum(-1, keepdim=True)
    x = luma + saturation[:, None, None, None] * (x - luma)
    return x.clamp(0.0, 1.0)


def render_caption_views(
    shape: str,
    colour: str,
    n: int,
    generator: torch.Generator,
    *,
    res: int = 128,
    held_out: bool = False,
) -> torch.Tensor:
    """[n,res,res,3] full renders of a coloured primitive over random backgrounds.

    ``held_out``: the evaluation pose (45 deg elevation, fov 60, distance 10) at n azimuths
    spread round the object (plus a random phase), no image offset; else random framed views
    (``framed_cameras``) with image offsets.
    """
    rmesh = normalized_mesh(SHAPES[shape]())
    colour_rgb = jittered(COLOURS[colour], 1, generator)[0]
    rmesh.albedo = torch.cat([colour_rgb, torch.ones(1)]).view(1, 1, 4)
    if held_out:
        phase = float(torch.rand(1, generator=generator)) * 360.0
        cameras = _concat([held_out_camera(azimuth_deg=phase + 360.0 * k / n) for k in range(n)])
        offsets = None
    else:
        cameras = framed_cameras(n, generator)
        offsets = image_offsets(n, generator, MAX_OFFSET)
    lights = light_directions(cameras, generator)
    background = random_backgrounds(n, res, res, generator)
    with torch.no_grad():
        return render(
            rmesh, cameras, res, background, light_pos=lights, layers=2, offsets=offsets
        ).image
