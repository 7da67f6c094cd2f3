"""Shading: tangent-space normal mapping, Lambert + ambient, layer compositing.

This is the pixel-shader half of the renderer (docs/RENDERING.md): after ``rasterize`` and
``interpolate`` every pixel has a position, a smooth normal, a tangent frame (``tangents.py``)
and texture samples; these functions turn them into a colour. Everything is pure torch and
works on per-pixel tensors of any leading shape ``[...]``: full images ``[B, H, W, C]`` or
compacted pixel lists ``[N, C]`` (what the optimizer uses, to skip empty pixels).

Conventions (docs/RENDERING.md): world Z up; UV (0, 0) at the bottom-left; tangent-space normal
maps store ``(n + 1) / 2`` in MikkTSpace's frame: T along +u, B along +v, N the normal.

Speed notes. The per-pixel chain is memory bound: at 25 views of 512^2 about 2.3M pixels are
shaded per layer, and one ``[N, 3]`` float32 tensor is then 28 MB. So the code works
channels-last throughout (never a channels-first copy); ``perturb_normals`` and ``diffuse`` are
``autograd.Function``s whose forward runs in place on its own temporaries and whose backward is
written out by hand (plain autograd keeps about twenty intermediates alive and its backward,
through channel slices and cross products, costs several forwards); dot products are two
``addcmul`` on strided channel views (no ``[N, 3]`` product temporary, 3x faster than
``(a * b).sum(-1)`` on CPU); compositing is one ``torch.lerp`` per layer. Measured on the 2-core
CPU, 2 layers x 2.29M pixels, float32, forward + backward (min / median of 10): plain autograd
1.63 / 1.86 s, these functions 0.70 / 0.82 s (forward alone 0.30 and 0.18 s); with
MikkTSpace's pixel formula (no Gram-Schmidt) 0.63 / 0.81 s. A ``torch.compile`` version was
only 20% faster, not worth its compile time here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["composite_layers", "diffuse", "perturb_normals", "two_sided_normals"]

#: Default ambient term (a fraction of the albedo, added to the Lambert term). See ``diffuse``.
DEFAULT_AMBIENT = 0.1
#: Default point-light power, as in the CLIP-Mesh reference configuration.
DEFAULT_LIGHT_POWER = 5.0


# ----------------------------------------------------------------------------------------------
# Small vector helpers on the last dimension (channels-last, any leading shape)
# ----------------------------------------------------------------------------------------------


def _dot(a: Tensor, b: Tensor) -> Tensor:
    """Dot product over the last dimension (size 3), keeping it: [...,3] x [...,3] -> [...,1].

    Written as two ``addcmul`` on channel views: one output allocation and no [...,3] product
    temporary, unlike ``(a * b).sum(-1, keepdim=True)``. Broadcasts like ``a * b``. The views
    come from one ``split`` each, whose backward is one concatenation, where three slices would
    each zero-fill a full-size gradient.
    """
    a0, a1, a2 = a.split(1, dim=-1)
    b0, b1, b2 = b.split(1, dim=-1)
    return torch.addcmul(torch.addcmul(a0 * b0, a1, b1), a2, b2)


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product over the last dimension (size 3)."""
    return torch.linalg.cross(a, b, dim=-1)


def _tiny(x: Tensor) -> float:
    # Clamp for squared lengths before rsqrt: sqrt of the smallest normal number of the dtype
    # (1.1e-19 for float32, 1.5e-154 for float64). A vector shorter than its square root
    # normalizes to a vector shorter than 1 (zero stays zero) instead of NaN. Not the smallest
    # normal number itself: autograd's rsqrt backward cubes 1/sqrt(clamp), which must not
    # overflow (inf * 0 = NaN in the gradient of a zero-length vector).
    return math.sqrt(torch.finfo(x.dtype).tiny)


def _normalize(x: Tensor) -> Tensor:
    """x / |x| over the last dimension; zero (or denormal) vectors give zero, never NaN."""
    return x * torch.rsqrt(_dot(x, x).clamp_min(_tiny(x)))


# ----------------------------------------------------------------------------------------------
# Per-pixel shading
# ----------------------------------------------------------------------------------------------


def _reduce_to(grad: Tensor, like: Tensor) -> Tensor:
    """Sum a gradient over the dimensions its input was broadcast along."""
    return grad if grad.shape == like.shape else grad.sum_to_size(like.shape)


def _tangent_normal(rgb: Tensor) -> Tensor:
    """Stored (n + 1) / 2 -> tangent-space n = 2 rgb - 1, as Blender's Normal Map node reads it."""
    return rgb * 2.0 - 1.0


class _PerturbNormals(torch.autograd.Function):
    """``perturb_normals`` with a hand-derived backward.

    The forward saves, besides the inputs, only the bitangent direction ``c = n x t``, the
    output and its inverse length; the backward is the chain rule written out:

    - ``out = o / |o|``: ``g_o = (g - out (out . g)) / |o|``;
    - ``o = m_x t + s m_y c + m_z n`` with ``c = n x t``: ``g_m = (g_o . t, s g_o . c, g_o . n)``,
      ``g_s = m_y g_o . c``, ``g_t = m_x g_o + h x n``, ``g_n = m_z g_o + t x h`` with
      ``h = s m_y g_o``.
    """

    @staticmethod
    def forward(ctx, normal, tangent, sign, rgb):
        m = _tangent_normal(rgb)
        my = m[..., 1:2] if sign is None else m[..., 1:2] * sign
        c = _cross(normal, tangent)
        o = c * my
        o.addcmul_(tangent, m[..., 0:1]).addcmul_(normal, m[..., 2:3])
        inv_o = _dot(o, o).clamp_min_(_tiny(o)).rsqrt_()
        out = o.mul_(inv_o)
        ctx.save_for_backward(normal, tangent, sign, rgb, c, out, inv_o)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        normal, tangent, sign, rgb, c, out, inv_o = ctx.saved_tensors
        m = _tangent_normal(rgb)
        my = m[..., 1:2] if sign is None else m[..., 1:2] * sign
        g_o = torch.addcmul(grad, out, _dot(out, grad), value=-1.0).mul_(inv_o)

        g_rgb = g_sign = g_normal = g_tangent = None
        if ctx.needs_input_grad[3] or ctx.needs_input_grad[2]:
            g_c = _dot(g_o, c)
            if ctx.needs_input_grad[2]:
                g_sign = _reduce_to(g_c * m[..., 1:2], sign)
            if ctx.needs_input_grad[3]:
                g_y = g_c if sign is None else g_c * sign
                g_rgb = torch.cat([_dot(g_o, tangent), g_y, _dot(g_o, normal)], dim=-1).mul_(2.0)
                g_rgb = _reduce_to(g_rgb, rgb)
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            h = g_o * my
            if ctx.needs_input_grad[1]:
                g_tangent = _reduce_to(_cross(h, normal).addcmul_(g_o, m[..., 0:1]), tangent)
            if ctx.needs_input_grad[0]:
                g_normal = _reduce_to(_cross(tangent, h).addcmul_(g_o, m[..., 2:3]), normal)
        return g_normal, g_tangent, g_sign, g_rgb


def perturb_normals(
    normal: Tensor,
    tangent: Tensor,
    sign: Tensor | None,
    normal_map_rgb: Tensor,
) -> Tensor:
    """Apply a tangent-space normal map as MikkTSpace prescribes (and Blender's Normal Map
    node, glTF viewers and game engines do): unit shading normals.

    With N and T the interpolated vertex normal and tangent, *not* normalized or
    orthogonalized (the frame must be the one the map was baked in, and MikkTSpace's pixel
    shader uses the raw interpolants), ``B = sign * cross(N, T)``, ``n_ts = 2 rgb - 1`` and
    ``result = normalize(n_ts.x T + n_ts.y B + n_ts.z N)``.

    The flat colour (0.5, 0.5, 1) returns ``normalize(normal)`` (up to the rounding of the
    normalization). A perturbed normal of length zero gives zero, not NaN. Differentiable in
    all four inputs (hand-written backward, see ``_PerturbNormals``).

    Args:
        normal: [...,3] interpolated vertex normals.
        tangent: [...,3] interpolated MikkTSpace tangents (``tangents.mikktspace``).
        sign: [...,1] bitangent sign (+-1, broadcastable), or None for +1 everywhere.
        normal_map_rgb: [...,3] normal-map samples in [0,1], stored as (n + 1) / 2.

    Returns:
        [...,3] unit normals (the broadcast shape of the inputs).
    """
    return _PerturbNormals.apply(normal, tangent, sign, normal_map_rgb)


#: Below this cosine between the view direction and the shading normal, the normal bends
#: toward the geometric one (nvdiffmodeling's ``NORMAL_THRESHOLD``).
BEND_THRESHOLD = 0.1


def two_sided_normals(shading: Tensor, geometric: Tensor, to_eye: Tensor) -> Tensor:
    """Shading normals seen from the camera's side, as the reference shades (nvdiffmodeling's
    ``bsdf_prepare_shading_normal`` with ``two_sided_shading=True``).

    A surface whose geometric normal faces away from the camera (the back layer seen through
    a transparent front, the inside of an open mesh) is shaded as its other side: both
    normals flip. Then, where the shading normal turns away from the camera (grazing views,
    strong normal maps), it bends toward the geometric normal:
    ``lerp(geometric, shading, clamp((v . shading) / 0.1, 0, 1))``, not renormalized, as
    the reference.

    Args:
        shading: [...,3] unit shading normals (e.g. from ``perturb_normals``).
        geometric: [...,3] unit face normals of the fragments' triangles.
        to_eye: [...,3] vectors from the fragment to the camera (any length > 0).

    Returns:
        [...,3] normals for ``diffuse`` (length at most 1). Differentiable.
    """
    view = _normalize(to_eye)
    side = torch.where(_dot(geometric, view) > 0, 1.0, -1.0).to(shading.dtype)
    shading = shading * side
    geometric = geometric * side
    weight = (_dot(view, shading) / BEND_THRESHOLD).clamp(0.0, 1.0)
    return torch.lerp(geometric, shading, weight)


class _Diffuse(torch.autograd.Function):
    """``diffuse`` with a hand-derived backward (saves d, 1/|d|, cos and the shade factor).

    With ``d = light - position``, ``r = 1/|d|``, ``c = (n . d) r``, ``lit = max(c, 0) r^q``
    (q = 0, or 2 with falloff), ``out = albedo (k lit + ambient)``, ``k = power / pi``:
    ``g_lit = k (g . albedo)``, ``g_c = g_lit r^q [c > 0]``, ``g_n = g_c r d``,
    ``g_d = g_c r n - (g_c c r^2 + q g_lit max(c, 0) r^(q+2)) d``, ``g_position = -g_d``.
    """

    @staticmethod
    def forward(ctx, albedo, normal, position, light_pos, light_power, ambient, falloff):
        d = light_pos - position
        inv_d = _dot(d, d).clamp_min_(_tiny(d)).rsqrt_()
        cos = _dot(normal, d).mul_(inv_d)
        lit = cos.clamp_min(0.0)
        if falloff:
            lit.mul_(inv_d).mul_(inv_d)
        k = light_power / math.pi
        shade = lit * k
        shade = shade + ambient  # may broadcast to [...,3] for a coloured ambient
        ctx.falloff = falloff
        saved_power = light_power if isinstance(light_power, Tensor) else None
        saved_ambient = ambient if isinstance(ambient, Tensor) else None
        ctx.power = None if isinstance(light_power, Tensor) else light_power
        ctx.save_for_backward(
            albedo, normal, d, inv_d, cos, lit, shade, saved_power, saved_ambient, light_pos,
            position,
        )  # fmt: skip
        return albedo * shade

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        albedo, normal, d, inv_d, cos, lit, shade, power, ambient, light_pos, position = (
            ctx.saved_tensors
        )
        needs = ctx.needs_input_grad
        g_albedo = _reduce_to(grad * shade, albedo) if needs[0] else None
        g_ambient = _reduce_to(grad * albedo, ambient) if needs[5] else None
        g_normal = g_position = g_light = g_power = None
        if needs[1] or needs[2] or needs[3] or needs[4]:
            g_lit = _dot(grad, albedo)
            if needs[4]:
                g_power = _reduce_to(g_lit * lit / math.pi, power)
            g_lit.mul_((ctx.power if power is None else power) / math.pi)
            g_cos = g_lit * (cos > 0)
            if ctx.falloff:
                g_cos.mul_(inv_d).mul_(inv_d)
            if needs[1]:
                g_normal = _reduce_to(d * (g_cos * inv_d), normal)
            if needs[2] or needs[3]:
                # Coefficient of d: g_c c r^2 (+ 2 g_lit lit r^2 with falloff, lit already
                # holding max(c, 0) r^2).
                coef = g_cos * cos
                if ctx.falloff:
                    coef.addcmul_(g_lit, lit, value=2.0)
                coef.mul_(inv_d).mul_(inv_d)
                g_d = torch.mul(normal, g_cos * inv_d).addcmul_(d, coef, value=-1.0)
                if needs[3]:
                    g_light = _reduce_to(g_d, light_pos)
                if needs[2]:
                    g_position = _reduce_to(g_d.neg_(), position)
        return g_albedo, g_normal, g_position, g_light, g_power, g_ambient, None


def diffuse(
    albedo: Tensor,
    normal: Tensor,
    position: Tensor,
    light_pos: Tensor,
    *,
    light_power: float | Tensor = DEFAULT_LIGHT_POWER,
    ambient: float | Tensor = DEFAULT_AMBIENT,
    falloff: bool = False,
) -> Tensor:
    """Lambertian point light plus ambient: ``albedo * (ambient + power / pi * max(N.L, 0))``.

    Light model, following the CLIP-Mesh reference renderer (nvdiffmodeling's ``diffuse``
    BSDF: ``kd * max(N.L, 0) / pi * light_power``, no distance term):

    - **No 1/r^2 falloff by default.** With power 5 the light at full incidence gives
      5 / pi = 1.59 times the albedo, independent of the camera distance (5-12 for a unit
      object): a mid-grey albedo 0.5 peaks at 0.80, and the image brightness does not change
      with the sampled camera distance. A physical 1/r^2 light of power 5 would give
      5 / (pi r^2) = 0.064 at r = 5 and 0.011 at r = 12: nearly black, and 5x darker at the
      far end of the range than at the near end. ``falloff=True`` gives that physical
      light (``power / (pi r^2)``, r in world units) for callers that scale the power.
    - **Ambient** ``DEFAULT_AMBIENT = 0.1`` (a fraction of the albedo): a faint fill so that
      surfaces facing away from the light are dark but not black, and, importantly, the
      albedo still receives gradient there (pure Lambert gives zero gradient wherever
      N.L <= 0).
    - **No clamping of the output to [0, 1].** Bright albedos under the light exceed 1
      (as in the reference). Clamping here would zero the gradient of every saturated pixel
      with respect to albedo, normal and geometry; tone mapping or clamping, if any, belongs
      to whoever turns the final composited image into CLIP input.

    ``normal`` must be unit length (``perturb_normals`` returns unit normals). Back-facing
    light (N.L <= 0) gives exactly ``albedo * ambient``. Differentiable in every tensor
    input (hand-written backward, see ``_Diffuse``).

    Args:
        albedo: [...,3] albedo (linear colour, usually in [0,1]).
        normal: [...,3] unit shading normals.
        position: [...,3] world positions (world units).
        light_pos: [...,3] light positions, broadcastable (e.g. [B,1,1,3] per view).
        light_power: light power, a float or a tensor broadcastable to [...,1].
        ambient: ambient fraction, a float or a tensor broadcastable to [...,1] or [...,3].
        falloff: divide by the squared light distance (physical point light).

    Returns:
        [...,3] shaded colour.
    """
    return _Diffuse.apply(albedo, normal, position, light_pos, light_power, ambient, falloff)


def composite_layers(
    rgb_layers: Tensor | Sequence[Tensor],
    alpha_layers: Tensor | Sequence[Tensor],
    background: Tensor,
) -> Tensor:
    """Over-composite L depth-peeled layers, front (index 0) to back, onto a background.

    ``out = a0 c0 + (1 - a0) (a1 c1 + (1 - a1) (... + (1 - a_{L-1}) background))``, with
    straight (not premultiplied) colours. Evaluated back to front as nested
    ``lerp(behind, c_i, a_i)``, which is the same expression and costs one fused kernel per
    layer. Pixels a layer does not cover must have alpha 0 there (and a finite colour).

    Args:
        rgb_layers: [L,...,3] tensor, or a sequence of L [...,3] tensors (no stacking copy).
        alpha_layers: [L,...,1] (or a sequence), alpha in [0,1].
        background: [...,3], broadcastable to the layer shape (e.g. [B,1,1,3]).

    Returns:
        [...,3] composited colour (broadcast shape of layers and background).
    """
    count = len(rgb_layers)
    if len(alpha_layers) != count:
        raise ValueError(f"{count} colour layers but {len(alpha_layers)} alpha layers")
    out = background
    for i in reversed(range(count)):
        out = torch.lerp(out, rgb_layers[i], alpha_layers[i])
    return out
