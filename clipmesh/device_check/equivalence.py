"""Numerical equivalence of the engine on a candidate device against a reference (issue 13).

The same computations run twice from the same inputs: once as the *reference* (by default the
CPU in float64, where the code takes float64) and once as the *candidate* (by default CUDA, in
float32, the dtype the engine runs in). Each comparison is one row::

    {"check", "quantity", "metric", "error", "tolerance", "constant", "reference", "passed"}

``error <= tolerance`` passes (every metric is written so that smaller is better); ``constant``
names the module-level tolerance used; ``reference`` says what the reference ran as (device and
dtype). The checks:

- ``limit``: the Loop limit operator (:class:`~clipmesh.geometry.LimitSurface`, level 2, on the
  template icosphere): positions and normals, forward and backward, through both kernels of
  :class:`~clipmesh.geometry.limit_surface.SparseOperator` (CSR product and gather + ``index_add``).
- ``raster``: the four primitives chained (``rasterize_fragments``, ``interpolate``,
  ``interpolate_derivatives`` + trilinear ``texture``, ``antialias``): the image and the
  gradients with respect to the clip positions, a per-vertex attribute, the UVs and the texture.
- ``render``: ``render`` itself (two depth-peeled layers, point light, normal map, trilinear
  lookups, antialiasing): the image and the gradients with respect to the vertex positions, the
  normals, the albedo and the normal map.
- ``generate``: one full iteration of :func:`clipmesh.generate` with a small open_clip model. The
  engine's optimizer is float32-only, so its reference is float32 on the reference device.
- ``prior``: :class:`~clipmesh.guidance.DiffusionPrior` sampling (DDIM deterministic and
  stochastic with guidance, respaced ancestral, and with ``small=False`` the full chain) of a
  small randomly initialised prior.

Rasterization picks one triangle per pixel by exact sign tests; a pixel centre that lies within
rounding of an edge may pick a different triangle in another dtype or on another device, which
is legitimate. The raster and render checks therefore (1) measure the fraction of pixels whose
triangle (in every peeled layer) differs, and (2) compare images and gradients only away from
those pixels: a pixel is compared when neither it nor any of its 8 neighbours disagrees (the
antialiasing blends each pixel with its 4 neighbours), and the loss whose gradients are
compared weights only those pixels (fixed random weights), so a disagreeing pixel sends no
gradient anywhere in either run.
"""

from __future__ import annotations

import copy
import functools
import math
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry.limit_surface import LimitSurface, SparseOperator
from ..guidance import ClipGuidance, ModelSpec
from ..guidance.prior import DiffusionPrior, PriorConfig
from ..optim.checkpoint import CHECKPOINT_NAME, load_checkpoint
from ..optim.config import Config
from ..optim.loop import generate
from ..optim.state import ObjectState
from ..render.antialias import antialias, edge_neighbours
from ..render.camera import Cameras, look_at, perspective, transform
from ..render.raster import interpolate, interpolate_derivatives, rasterize_fragments
from ..render.renderer import RenderMesh, render
from ..render.texture import texture
from ..scene import Scene, template_sphere

__all__ = [
    "CHECKS",
    "check_generate",
    "check_limit",
    "check_prior",
    "check_raster",
    "check_render",
    "run",
    "shipped_guidance",
]

# --- Tolerances. Every row passes when error <= its tolerance. Unless a row says otherwise,
# error = max |candidate - reference| / max |reference| over the whole tensor (relative to the
# reference's scale), computed in float64. "Measured" is the CPU float32 candidate against the
# CPU float64 reference, worst of seeds 0-7 at the full sizes; each tolerance leaves about 10x
# over it (and over the rounding bound where there is one) for CUDA's other summation orders,
# fused multiply-adds and atomics. They assume torch's default float32 matmul precision
# ("highest": no TF32), which the report records.

#: Limit positions: each limit point is a convex combination (non-negative weights summing to 1)
#: of at most 12 control vertices at level 2, so the float32 weights and a 12-term sum in any
#: order are off by at most (12 + 2) u of max |x| (u = 2^-24: 8e-7). Measured 2.5e-7.
LIMIT_APPLY_TOL = 1e-5
#: The backward A^T g sums up to 169 terms per control vertex (level 2, valence 6) of upstream
#: gradients of either sign: the worst-case bound, 170 u sum |a g|, is about 1e-4 of the
#: result's scale (rounding in practice grows like sqrt(169) u). Measured 5.8e-7.
LIMIT_BACKWARD_TOL = 1e-4
#: Limit normals (forward and backward): two tangents whose weights sum to 0 (a 12-term sum
#: cancelling down to about an edge length, 1/10 of |x| at level 2: 10x the positions' relative
#: error), a cross product and a normalization; the backward adds the 169-term transpose.
#: Measured 1.3e-5.
LIMIT_NORMALS_TOL = 2e-4

#: Fraction of pixels (all views, any peeled layer) whose triangle differs: only pixel centres
#: within float32 rounding (about 1e-6 pixel) of an edge may flip, far fewer than one in a
#: thousand for these meshes of 1-4 pixel triangles; agreement >= 0.999, as issue 13 asks.
#: Measured 0 (no pixel flipped).
RASTER_TRIANGLE_DISAGREEMENT_TOL = 1e-3
#: Images of the chained primitives, on the compared pixels: perspective-correct barycentrics
#: (a cross product divided by its sum, which cancels by up to ~100x for sub-pixel triangles),
#: a trilinear lookup, a product and the antialias blend: ~100 rounded operations times that
#: cancellation, ~1e-4 of the image's scale at worst. Measured 2.2e-5.
RASTER_IMAGE_TOL = 3e-4
#: Gradients of the chained primitives (clip positions, vertex colours, UVs, texture): the
#: barycentric derivatives divide by each triangle's small screen-space area and the antialias
#: weights by an edge-function step, squaring the image's conditioning; the clip-position
#: gradient is the worst of the four. Measured 2.8e-4.
RASTER_GRAD_TOL = 3e-3
#: The renderer's image: the chain above plus normal interpolation and normalization, tangent
#: frames, the normal-map perturbation, a Lambert term and the two-layer composite, each a few
#: rounded operations on O(1) values: the raster budget. Measured 2.3e-5.
RENDER_IMAGE_TOL = 3e-4
#: The renderer's gradients (positions, normals, albedo, normal map): the raster gradients'
#: budget; the shading's hand-written backward passes add a few operations. Measured 6.3e-5.
RENDER_GRAD_TOL = 3e-3

#: generate's loss (minus a mean cosine under CLIP, plus the Laplacian term). On CUDA the CLIP
#: encoders run under bf16 autocast (clip.py ``ClipGuidance._autocast``): 8-bit mantissas, u =
#: 2^-9 = 2e-3 per operation, through the model's towers and the bicubic resize; the cosine
#: moves by ~1e-3 (measured with the shipped offline model on the CPU under bf16 autocast: at
#: most 5.3e-3 over seeds 0-3 at both sizes; in float32 on the same device it is
#: bit-identical). Metric: |d loss| / max(1, |loss|), the absolute difference at a cosine's
#: scale of 1.
GENERATE_LOSS_TOL = 2e-2
#: generate's parameter updates (after - before, per group: control vertices, albedo, normal
#: map). One Adam step moves every parameter with a non-zero gradient by about +-lr whatever
#: the gradient's size, so where a gradient is within rounding of 0 a tiny difference flips
#: that parameter's step: an elementwise comparison would fail on any device. Metric: 1 -
#: cosine between the two update vectors (for pure sign steps, 2x the fraction of flipped
#: steps). Measured with the shipped offline model on the CPU under bf16 autocast: at most
#: 0.138 over seeds 0-3 at both sizes (about 7 % of the steps flipped); another CLIP model
#: gives 0.6-0.94. 0.3: cosine >= 0.7, 15 % flips.
GENERATE_UPDATE_TOL = 0.3

#: Prior samples: a 2-layer causal transformer (LayerNorms, softmax, SwiGLU) once per step; the
#: x_0 prediction and the DDIM / DDPM updates mix it with the previous sample with weights
#: below 1, so per-step errors (~100 rounded operations on O(1) values, ~1e-5) do not grow
#: over the steps. Measured 1.1e-6 (5 steps) and 4e-7 (the 64-step chain).
PRIOR_SAMPLE_TOL = 1e-4

Row = dict[str, Any]
GuidanceFactory = Callable[[str], ClipGuidance]


# ----------------------------------------------------------------------------------------------
# Rows and metrics
# ----------------------------------------------------------------------------------------------


def _row(
    check: str,
    quantity: str,
    metric: str,
    error: float,
    constant: str,
    reference: str,
) -> Row:
    tolerance = float(globals()[constant])
    finite = math.isfinite(error)
    return {
        "check": check,
        "quantity": quantity,
        "metric": metric,
        "error": float(error) if finite else None,
        "tolerance": tolerance,
        "constant": constant,
        "reference": reference,
        "passed": bool(finite and error <= tolerance),
    }


class _Rows(list):
    """The rows of one check against one reference, added one quantity at a time."""

    def __init__(self, check: str, reference: str) -> None:
        super().__init__()
        self.check, self.reference = check, reference

    def add(self, quantity: str, metric: str, error: float, constant: str) -> None:
        self.append(_row(self.check, quantity, metric, error, constant, self.reference))


def _as64(x: Tensor) -> Tensor:
    return x.detach().to(device="cpu", dtype=torch.float64)


def _relative_max(reference: Tensor, candidate: Tensor, mask: Tensor | None = None) -> float:
    """max |candidate - reference| / max |reference| (over ``mask``'s True entries, broadcast
    from the left); the absolute difference where the reference is all zero; inf if the
    candidate is not finite or the shapes differ."""
    ref, cand = _as64(reference), _as64(candidate)
    if ref.shape != cand.shape:
        return math.inf
    if mask is not None:
        mask = mask.to("cpu")
        mask = mask.reshape(mask.shape + (1,) * (ref.dim() - mask.dim())).expand_as(ref)
        ref, cand = ref[mask], cand[mask]
    if ref.numel() == 0:
        return 0.0
    if not bool(torch.isfinite(cand).all()):
        return math.inf
    scale = float(ref.abs().max())
    diff = float((cand - ref).abs().max())
    return diff / scale if scale > 0 else diff


def _cosine_gap(reference: Tensor, candidate: Tensor) -> float:
    """1 - cosine between two tensors seen as vectors (0 when both are zero)."""
    ref, cand = _as64(reference).reshape(-1), _as64(candidate).reshape(-1)
    if not bool(torch.isfinite(cand).all()):
        return math.inf
    norms = float(ref.norm() * cand.norm())
    if norms == 0:
        return 0.0 if float(ref.norm() + cand.norm()) == 0 else 1.0
    return max(0.0, 1.0 - float(ref @ cand) / norms)


def _leaf(x: Tensor, where: str | torch.device, dtype: torch.dtype) -> Tensor:
    """A fresh leaf copy of ``x`` on ``where`` in ``dtype`` that requires grad (``x`` itself is
    never marked: ``.to`` may return it unchanged)."""
    return x.detach().to(device=where, dtype=dtype, copy=True).requires_grad_(True)


def _label(device: str | torch.device, dtype: torch.dtype) -> str:
    return f"{torch.device(device)}/{str(dtype).removeprefix('torch.')}"


REL = "max |cand - ref| / max |ref|"
REL_MASKED = REL + " over pixels whose 3x3 neighbourhood has the same triangles in both runs"
REL_GRAD = REL + " of the gradient of a loss weighting only the compared pixels"


# ----------------------------------------------------------------------------------------------
# (a) The Loop limit operator
# ----------------------------------------------------------------------------------------------


def check_limit(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
) -> list[Row]:
    """The level-2 limit operator of the template icosphere (642 control vertices -> 10242
    limit points): positions [N,3] and normals [N,3], and their backward to the control
    vertices [n,3], through the operator's own kernel and through the gather + ``index_add``
    one; positions also for a batch [2,n,3]. ``small`` changes nothing (it is fast)."""
    del small
    obj = template_sphere()
    ref_surface = LimitSurface(
        obj.faces, len(obj.vertices), 2, dtype=reference_dtype, device=reference_device
    )
    cand_surface = LimitSurface(obj.faces, len(obj.vertices), 2, device=device)
    gen = torch.Generator().manual_seed(seed)
    n, big_n = len(obj.vertices), ref_surface.n_points
    # float32 inputs, shared exactly: the reference sees their float64 values.
    control = (
        torch.as_tensor(obj.vertices, dtype=torch.float32) + 0.05 * torch.randn(n, 3, generator=gen)
    ).contiguous()
    batch = control + 0.05 * torch.randn(2, n, 3, generator=gen)
    upstream = torch.randn(big_n, 3, generator=gen)
    rows = _Rows("limit", _label(reference_device, reference_dtype))

    def forward_backward(op: Callable[[Tensor], Tensor], x: Tensor, dtype, where):
        leaf = _leaf(x, where, dtype)
        out = op(leaf)
        g = upstream.to(device=where, dtype=dtype)
        (out * g.expand_as(out)).sum().backward()
        return out.detach(), leaf.grad

    kernels = {
        "csr": (ref_surface.positions, cand_surface.positions),
        "scatter": (
            SparseOperator(
                ref_surface.matrix,
                dtype=reference_dtype,
                device=reference_device,
                kernel="scatter",
            ),
            SparseOperator(ref_surface.matrix, device=device, kernel="scatter"),
        ),
    }
    for name, (ref_op, cand_op) in kernels.items():
        kind = f"{name} (candidate kernel: {cand_op.kernel})" if name == "csr" else name
        ref_out, ref_grad = forward_backward(ref_op, control, reference_dtype, reference_device)
        cand_out, cand_grad = forward_backward(cand_op, control, torch.float32, device)
        rows.add(f"positions [{kind}]", REL, _relative_max(ref_out, cand_out), "LIMIT_APPLY_TOL")
        rows.add(
            f"positions backward [{kind}]",
            REL,
            _relative_max(ref_grad, cand_grad),
            "LIMIT_BACKWARD_TOL",
        )
    ref_out, ref_grad = forward_backward(ref_surface, batch, reference_dtype, reference_device)
    cand_out, cand_grad = forward_backward(cand_surface, batch, torch.float32, device)
    rows.add("positions [2,n,3] batch", REL, _relative_max(ref_out, cand_out), "LIMIT_APPLY_TOL")
    rows.add(
        "positions backward [2,n,3] batch",
        REL,
        _relative_max(ref_grad, cand_grad),
        "LIMIT_BACKWARD_TOL",
    )
    ref_out, ref_grad = forward_backward(
        ref_surface.normals, control, reference_dtype, reference_device
    )
    cand_out, cand_grad = forward_backward(cand_surface.normals, control, torch.float32, device)
    rows.add("normals", REL, _relative_max(ref_out, cand_out), "LIMIT_NORMALS_TOL")
    rows.add("normals backward", REL, _relative_max(ref_grad, cand_grad), "LIMIT_NORMALS_TOL")
    return rows


# ----------------------------------------------------------------------------------------------
# (b) Rasterization, interpolation, texturing, antialiasing
# ----------------------------------------------------------------------------------------------


def _scene_views(seed: int, small: bool) -> dict[str, Any]:
    """float32 inputs shared by the raster and render checks (CPU tensors).

    The template icosphere's level-0 limit surface (642 vertices, 1280 triangles, about one
    to four pixels each at these sizes), randomly perturbed so that nothing is symmetric, seen
    by B random cameras at distance 3 (2 views of 48 px when small, else 3 of 96 px).
    """
    gen = torch.Generator().manual_seed(seed + 1)
    obj = template_sphere()
    surface = LimitSurface(obj.faces, len(obj.vertices), 0, uvs=obj.uvs, uv_faces=obj.uv_faces)
    control = torch.as_tensor(obj.vertices, dtype=torch.float64)
    control = control * (1 + 0.1 * torch.rand(len(control), 1, generator=gen, dtype=torch.float64))
    matrix = torch.as_tensor(surface.matrix.toarray())
    positions = (matrix @ control).float()
    normals = LimitSurface(obj.faces, len(obj.vertices), 0, dtype=torch.float64).normals(control)
    views, res = (2, 48) if small else (3, 96)
    direction = torch.randn(views, 3, generator=gen, dtype=torch.float64)
    eye = 3.0 * direction / direction.norm(dim=1, keepdim=True)
    fov = torch.full((views,), 45.0, dtype=torch.float64)
    cameras = Cameras(
        look_at(eye, torch.zeros(3, dtype=torch.float64)).float(),
        perspective(fov, near=0.5, far=10.0).float(),
        eye.float(),
        fov.float(),
        torch.zeros(views, 3),
    )
    light = (eye * 1.5 + torch.randn(views, 3, generator=gen, dtype=torch.float64)).float()
    tex_res = 32 if small else 64
    albedo = torch.rand(tex_res, tex_res, 4, generator=gen)
    albedo[..., 3] = 0.5 + 0.4 * albedo[..., 3]  # translucent: the second layer shows
    return {
        "tris": torch.as_tensor(surface.faces, dtype=torch.int64),
        "uvs": torch.as_tensor(surface.uvs, dtype=torch.float32),
        "uv_faces": torch.as_tensor(surface.uv_faces, dtype=torch.int64),
        "positions": positions,
        "normals": normals.float(),
        "colours": torch.rand(len(positions), 3, generator=gen),
        "cameras": cameras,
        "light": light,
        "background": torch.rand(views, res, res, 3, generator=gen),
        "albedo": albedo,
        "normal_map": 0.5 + 0.25 * torch.rand(tex_res // 2, tex_res // 2, 3, generator=gen),
        "weights": torch.randn(views, res, res, 3, generator=gen),
        "resolution": res,
    }


def _triangle_image(layers, shape) -> Tensor:
    """[L,B,H,W] int64 triangle per pixel and layer (-1 where uncovered), on the CPU."""
    out = []
    for frags in layers:
        img = torch.full((math.prod(shape),), -1, dtype=torch.int64)
        img[frags.pixel.cpu()] = frags.triangle.cpu()
        out.append(img.view(shape))
    return torch.stack(out)


def _agreement(ref_layers, cand_layers, shape) -> tuple[float, Tensor]:
    """(fraction of pixels whose triangle differs in some layer, [B,H,W] bool mask of the
    pixels whose 3x3 neighbourhood agrees everywhere)."""
    differ = (_triangle_image(ref_layers, shape) != _triangle_image(cand_layers, shape)).any(0)
    near = F.max_pool2d(differ[:, None].double(), 3, stride=1, padding=1)[:, 0] > 0
    return float(differ.double().mean()), ~near


def _run_twice(
    forward: Callable[[str, torch.dtype], tuple[Tensor, list, dict[str, Tensor]]],
    weights: Tensor,
    device: str,
    reference_device: str,
    reference_dtype: torch.dtype,
):
    """Forward both runs, compare triangles, backward the same masked loss in both.

    ``forward(device, dtype)`` returns (image [B,H,W,C], fragments of every layer, leaves).
    Returns (disagreement, mask, (ref image, ref grads), (cand image, cand grads)).
    """
    ref_image, ref_layers, ref_leaves = forward(reference_device, reference_dtype)
    cand_image, cand_layers, cand_leaves = forward(device, torch.float32)
    disagreement, mask = _agreement(ref_layers, cand_layers, tuple(ref_image.shape[:3]))
    results = []
    for image, leaves, where, dtype in (
        (ref_image, ref_leaves, reference_device, reference_dtype),
        (cand_image, cand_leaves, device, torch.float32),
    ):
        w = (weights * mask[..., None]).to(device=where, dtype=dtype)
        (image * w).sum().backward()
        results.append((image.detach(), {k: v.grad for k, v in leaves.items()}))
    return disagreement, mask, results[0], results[1]


def _raster_forward(inputs: dict[str, Any], where: str, dtype: torch.dtype):
    """The four primitives chained: [B,H,W,3] image, [fragments], leaves."""
    res = inputs["resolution"]
    tris = inputs["tris"].to(where)
    uv_faces = inputs["uv_faces"].to(where)
    clip32 = transform(inputs["positions"], inputs["cameras"].clip_matrix)
    leaves = {
        "clip positions": _leaf(clip32, where, dtype),
        "vertex colours": _leaf(inputs["colours"], where, dtype),
        "uvs": _leaf(inputs["uvs"], where, dtype),
        "texture": _leaf(inputs["albedo"], where, dtype),
    }
    clip = leaves["clip positions"]
    frags = rasterize_fragments(clip, tris, res)
    uv = interpolate(leaves["uvs"], frags, uv_faces)
    uv_da = interpolate_derivatives(leaves["uvs"], frags, uv_faces, clip, tris)
    texel = texture(leaves["texture"], uv, uv_da=uv_da, filter="linear-mipmap-linear")
    colour = interpolate(leaves["vertex colours"], frags, tris)
    shaded = texel[:, :3] * colour + texel[:, 3:4] * 0.25
    image = frags.scatter(shaded, fill=0.3)
    image = antialias(image, frags, clip, tris, edge_neighbours(tris))
    return image, [frags], leaves


def check_raster(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
) -> list[Row]:
    """``rasterize_fragments`` -> ``interpolate`` (UVs, vertex colours) ->
    ``interpolate_derivatives`` + trilinear ``texture`` -> ``antialias`` over a constant
    background, B views of H x W pixels: triangle agreement, the [B,H,W,3] image and the
    gradients w.r.t. the clip positions [B,V,4], the colours [V,3], the UVs [T,2] and the
    texture [h,w,4]."""
    inputs = _scene_views(seed, small)
    disagreement, mask, (ref_image, ref_grads), (cand_image, cand_grads) = _run_twice(
        functools.partial(_raster_forward, inputs),
        inputs["weights"],
        device,
        reference_device,
        reference_dtype,
    )
    return _image_rows(
        "raster",
        disagreement,
        mask,
        ref_image,
        cand_image,
        ref_grads,
        cand_grads,
        _label(reference_device, reference_dtype),
        "RASTER_IMAGE_TOL",
        "RASTER_GRAD_TOL",
    )


def _image_rows(
    check, disagreement, mask, ref_image, cand_image, ref_grads, cand_grads, reference, image_tol,
    grad_tol,
) -> list[Row]:  # fmt: skip
    rows = _Rows(check, reference)
    rows.add(
        "triangle disagreement",
        "fraction of pixels whose triangle differs in some layer (1 - agreement)",
        disagreement,
        "RASTER_TRIANGLE_DISAGREEMENT_TOL",
    )
    rows.add("image", REL_MASKED, _relative_max(ref_image, cand_image, mask), image_tol)
    for name, ref_grad in ref_grads.items():
        rows.add(
            f"d loss / d {name}", REL_GRAD, _relative_max(ref_grad, cand_grads[name]), grad_tol
        )
    return rows


def _render_forward(inputs: dict[str, Any], where: str, dtype: torch.dtype):
    """``render`` with two layers, a light and a normal map: [B,H,W,3], fragments, leaves."""
    leaves = {
        name: _leaf(inputs[name], where, dtype)
        for name in ("positions", "normals", "albedo", "normal_map")
    }
    tris = inputs["tris"].to(where)
    mesh = RenderMesh(
        positions=leaves["positions"],
        normals=leaves["normals"],
        tris=tris,
        uvs=inputs["uvs"].to(device=where, dtype=dtype),
        uv_faces=inputs["uv_faces"].to(where),
        albedo=leaves["albedo"],
        normal_map=leaves["normal_map"],
        neighbours=edge_neighbours(tris),
    )
    out = render(
        mesh,
        inputs["cameras"].to(where, dtype),
        inputs["resolution"],
        inputs["background"].to(device=where, dtype=dtype),
        light_pos=inputs["light"].to(device=where, dtype=dtype),
        layers=2,
        filter="linear-mipmap-linear",
        ambient=0.1,
    )
    return out.image, out.layers, leaves


def check_render(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
) -> list[Row]:
    """``render`` (2 depth-peeled layers of a translucent albedo, point light, normal map,
    trilinear lookups, antialiasing): triangle agreement in both layers, the [B,H,W,3] image
    and the gradients w.r.t. the positions [V,3], normals [V,3], albedo [h,w,4] and normal map
    [h',w',3]."""
    inputs = _scene_views(seed, small)
    disagreement, mask, (ref_image, ref_grads), (cand_image, cand_grads) = _run_twice(
        functools.partial(_render_forward, inputs),
        inputs["weights"],
        device,
        reference_device,
        reference_dtype,
    )
    return _image_rows(
        "render",
        disagreement,
        mask,
        ref_image,
        cand_image,
        ref_grads,
        cand_grads,
        _label(reference_device, reference_dtype),
        "RENDER_IMAGE_TOL",
        "RENDER_GRAD_TOL",
    )


# ----------------------------------------------------------------------------------------------
# (c) One generate iteration
# ----------------------------------------------------------------------------------------------


def shipped_guidance(device: str) -> ClipGuidance:
    """``ClipGuidance`` over the shipped offline model (``offline-shapes``: a small open_clip
    CLIP in the package, nothing downloaded) on ``device``; the generate check's default."""
    return ClipGuidance([ModelSpec("offline-shapes", None)], device=device)


def _generate_once(
    device: str, seed: int, small: bool, guidance: ClipGuidance
) -> tuple[float, list[Tensor], list[Tensor]]:
    """One iteration of ``generate`` on ``device``: (loss, parameters before, after), the
    parameters (control vertices, albedo, normal map) as float32 CPU tensors."""
    config = Config(
        iterations=1,
        batch=2 if small else 4,
        render_res=32 if small else 64,
        texture_res=16 if small else 64,
        laplacian_start=1.0,
        device=device,
        seed=seed,
        progress_every=1,
        checkpoint_every=1,
        # Off the CPU the noise backgrounds are drawn on the device (other numbers by design:
        # optim/loop.py); white ones keep the two runs' views the same.
        backgrounds=False,
    )
    obj = template_sphere()
    # The parameters generate starts from: built by the same code from the same seeded rng.
    rng = np.random.default_rng(config.seed)
    before = ObjectState.build(obj, config, torch.device("cpu"), rng).parameters()
    with tempfile.TemporaryDirectory() as folder:
        result = generate(Scene([obj], "a red chair"), config, guidance=guidance,
                          checkpoint_dir=folder)  # fmt: skip
        after = load_checkpoint(Path(folder) / CHECKPOINT_NAME)["params"]
    return result.losses[0], [p.detach() for p in before], [p.cpu() for p in after]


def check_generate(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
    guidance_factory: GuidanceFactory | None = None,
    candidate_guidance_factory: GuidanceFactory | None = None,
) -> list[Row]:
    """One ``generate`` iteration of the template sphere (B views of H x H pixels, a small CLIP):
    its loss and the Adam update of each parameter group.

    ``generate`` is float32-only, so the reference runs in float32 on ``reference_device``
    whatever ``reference_dtype`` says. ``guidance_factory(device)`` makes the guidance of both
    runs (default :func:`shipped_guidance`); ``candidate_guidance_factory`` overrides it for the
    candidate (a test uses it to emulate bf16 autocast on the CPU)."""
    del reference_dtype  # float32 only
    make = guidance_factory or shipped_guidance
    make_candidate = candidate_guidance_factory or make
    ref_loss, ref_before, ref_after = _generate_once(
        reference_device, seed, small, make(reference_device)
    )
    cand_loss, cand_before, cand_after = _generate_once(device, seed, small, make_candidate(device))
    rows = _Rows("generate", _label(reference_device, torch.float32) + " (float32-only)")
    rows.add(
        "loss",
        "|cand - ref| / max(1, |ref|) (the loss is a cosine, scale 1)",
        abs(cand_loss - ref_loss) / max(1.0, abs(ref_loss)),
        "GENERATE_LOSS_TOL",
    )
    names = ["control vertices", "albedo", "normal map"]
    for name, rb, ra, cb, ca in zip(names, ref_before, ref_after, cand_before, cand_after,
                                    strict=True):  # fmt: skip
        rows.add(
            f"Adam update of the {name}",
            "1 - cosine(update_cand, update_ref), update = after - before (robust to the "
            "sign flips of a step's +-lr where a gradient is near zero)",
            _cosine_gap(ra.double() - rb.double(), ca.double() - cb.double()),
            "GENERATE_UPDATE_TOL",
        )
    return rows


# ----------------------------------------------------------------------------------------------
# (d) Diffusion prior sampling
# ----------------------------------------------------------------------------------------------


def _same_draws(prior: DiffusionPrior) -> DiffusionPrior:
    """Make a reference prior of another dtype draw the candidate's float32 numbers.

    ``DiffusionPrior._randn`` draws in the model's dtype, and a seeded generator gives other
    numbers in float64 than in float32; drawing float32 on the generator's device and casting
    keeps the reference's noise exactly the candidate's.
    """

    def randn(shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
        where = generator.device if generator is not None else prior.betas.device
        z = torch.randn(shape, generator=generator, device=where, dtype=torch.float32)
        return z.to(device=prior.betas.device, dtype=prior.betas.dtype)

    prior._randn = randn  # type: ignore[method-assign]
    return prior


def check_prior(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
) -> list[Row]:
    """A small random DiffusionPrior (d = 32, depth 2, 64 steps, cosine schedule), 3 texts x 2
    candidates: ``sample_ddim`` with eta 0 (5 steps), with eta 1 and guidance scale 2 (5
    steps), respaced ``sample`` (5 steps) and, unless small, the full 64-step ``sample``; each
    [3,32], each step's conditioning dropped at the sampler's default rate. Every draw (the
    drops too) comes from one CPU generator per sampler, so both runs get the same numbers."""
    cfg = PriorConfig(dim=32, depth=2, dim_head=16, heads=2, timesteps=64)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        base = DiffusionPrior(cfg).eval()
    ref_prior = _same_draws(copy.deepcopy(base).to(device=reference_device, dtype=reference_dtype))
    cand_prior = copy.deepcopy(base).to(device=device)
    gen = torch.Generator().manual_seed(seed + 2)
    text = F.normalize(torch.randn(3, cfg.dim, generator=gen), dim=-1)
    samplers: list[tuple[str, Callable[..., Tensor], dict[str, Any], str]] = [
        ("sample_ddim eta 0, 5 steps", DiffusionPrior.sample_ddim, {"steps": 5},
         "PRIOR_SAMPLE_TOL"),
        ("sample_ddim eta 1, cond_scale 2, 5 steps", DiffusionPrior.sample_ddim,
         {"steps": 5, "eta": 1.0, "cond_scale": 2.0}, "PRIOR_SAMPLE_TOL"),
        ("sample respaced, 5 steps", DiffusionPrior.sample, {"steps": 5}, "PRIOR_SAMPLE_TOL"),
    ]  # fmt: skip
    if not small:
        samplers.append(
            ("sample full chain, 64 steps", DiffusionPrior.sample, {}, "PRIOR_SAMPLE_TOL")
        )
    rows = _Rows("prior", _label(reference_device, reference_dtype))
    for k, (name, method, kwargs, constant) in enumerate(samplers):
        outs = []
        for prior, dtype, where in (
            (ref_prior, reference_dtype, reference_device),
            (cand_prior, torch.float32, device),
        ):
            generator = torch.Generator().manual_seed(seed + 10 + k)
            outs.append(
                method(
                    prior,
                    text.to(device=where, dtype=dtype),
                    generator=generator,
                    num_samples_per_batch=2,
                    **kwargs,
                )
            )
        rows.add(name, REL, _relative_max(outs[0], outs[1]), constant)
    return rows


# ----------------------------------------------------------------------------------------------
# All checks
# ----------------------------------------------------------------------------------------------

#: The checks by name, in the order ``run`` runs them.
CHECKS: dict[str, Callable[..., list[Row]]] = {
    "limit": check_limit,
    "raster": check_raster,
    "render": check_render,
    "generate": check_generate,
    "prior": check_prior,
}


def run(
    device: str = "cuda",
    reference_device: str = "cpu",
    reference_dtype: torch.dtype = torch.float64,
    seed: int = 0,
    small: bool = False,
    *,
    checks: Sequence[str] | None = None,
    guidance_factory: GuidanceFactory | None = None,
) -> dict[str, Any]:
    """Run the checks (all, or the named ones of ``CHECKS``); a JSON-ready report.

    Args:
        device: the candidate device (runs in float32).
        reference_device, reference_dtype: the reference (generate: float32 regardless).
        seed: seeds every input and every random draw.
        small: smaller sizes (a CPU test run): fewer views, pixels, texels and steps.
        checks: names from ``CHECKS``; None for all.
        guidance_factory: device -> ``ClipGuidance`` for the generate check (default: the shipped
            offline model, :func:`shipped_guidance`).

    Returns:
        ``{"passed": bool, "rows": [row, ...], "device", "reference_device",
        "reference_dtype", "seed", "small", "float32_matmul_precision", "cudnn_allow_tf32"}``
        (the last two: torch settings the tolerances assume, see above). A row is
        ``{"check", "quantity", "metric", "error", "tolerance", "constant", "reference",
        "passed"}``, ``error`` None where the candidate was not finite.
    """
    names = list(CHECKS) if checks is None else list(checks)
    unknown = [n for n in names if n not in CHECKS]
    if unknown:
        raise ValueError(f"unknown checks {unknown}; choose from {list(CHECKS)}")
    rows: list[Row] = []
    for name in names:
        kwargs: dict[str, Any] = {}
        if name == "generate":
            kwargs["guidance_factory"] = guidance_factory
        rows.extend(CHECKS[name](device, reference_device, reference_dtype, seed, small, **kwargs))
    return {
        "passed": all(r["passed"] for r in rows),
        "rows": rows,
        "device": str(device),
        "reference_device": str(reference_device),
        "reference_dtype": str(reference_dtype).removeprefix("torch."),
        "seed": seed,
        "small": small,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
        "cudnn_allow_tf32": bool(torch.backends.cudnn.allow_tf32),
    }
