"""Shading (clipmesh/render/shading.py) against independent references.

References are written here from scratch: numpy formulas for Lambert, over-compositing and
MikkTSpace's pixel formula, Rodrigues rotations for normal mapping in orthonormal frames, and
finite differences (gradcheck) for every hand-written backward. The tangent frames themselves
are tested in test_tangents.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clipmesh.render.shading import composite_layers, diffuse, perturb_normals

F64 = torch.float64


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=F64)


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------------------------
# perturb_normals
# ----------------------------------------------------------------------------------------------


def random_frames(n: int, seed: int):
    rng = np.random.default_rng(seed)
    normal = rng.standard_normal((n, 3)) * rng.uniform(0.5, 2.0, (n, 1))  # not unit length
    tangent = rng.standard_normal((n, 3))  # not orthogonal to the normal
    sign = np.where(rng.uniform(size=(n, 1)) < 0.5, -1.0, 1.0)
    return normal, tangent, sign


def orthonormal_frames(n: int, seed: int):
    """Unit normals with unit tangents orthogonal to them: the frames at MikkTSpace's
    vertices, where its pixel formula is a pure rotation of the normal."""
    normal, tangent, sign = random_frames(n, seed)
    normal = unit(normal)
    tangent = unit(tangent - normal * np.sum(normal * tangent, axis=-1, keepdims=True))
    return normal, tangent, sign


def mikktspace_pixel(normal, tangent, sign, rgb):
    """MikkTSpace's pixel shader, in numpy: no normalization of the interpolants."""
    m = 2 * rgb - 1
    b = sign * np.cross(normal, tangent)
    return unit(m[..., :1] * tangent + m[..., 1:2] * b + m[..., 2:] * normal)


def rodrigues(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate v about the unit axis by angle (radians), row-wise."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=-1, keepdims=True) * (1 - c)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_flat_normal_map_is_the_identity(dtype):
    normal, tangent, sign = random_frames(1000, 0)
    flat = np.tile([0.5, 0.5, 1.0], (len(normal), 1))
    args = [torch.as_tensor(x, dtype=dtype) for x in (normal, tangent, sign, flat)]
    out = perturb_normals(*args)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(out.numpy(), unit(normal), atol=tol)
    out_no_sign = perturb_normals(args[0], args[1], None, args[3])
    np.testing.assert_allclose(out_no_sign.numpy(), unit(normal), atol=tol)


def test_tilt_toward_u_rotates_the_normal_toward_the_tangent():
    n, t, sign = orthonormal_frames(500, 1)
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.9, 0.9, (500, 1))  # n_ts = (x, 0, z): tilt toward +-T
    z = rng.uniform(0.1, 1.0, (500, 1))
    rgb = np.concatenate([(x + 1) / 2, np.full_like(x, 0.5), (z + 1) / 2], axis=1)
    out = perturb_normals(t64(n), t64(t), t64(sign), t64(rgb)).numpy()
    angle = np.arctan2(x[:, 0], z[:, 0])  # atan of the ratio
    expected = rodrigues(n, unit(np.cross(n, t)), angle)  # about N x T: N turns toward T
    np.testing.assert_allclose(out, expected, atol=1e-12)
    np.testing.assert_allclose(np.sum(out * n, axis=1), np.cos(angle), atol=1e-12)


def test_tilt_toward_v_follows_the_handedness_sign():
    n, t, sign = orthonormal_frames(500, 4)
    rng = np.random.default_rng(5)
    y = rng.uniform(-0.9, 0.9, (500, 1))
    z = rng.uniform(0.1, 1.0, (500, 1))
    rgb = np.concatenate([np.full_like(y, 0.5), (y + 1) / 2, (z + 1) / 2], axis=1)
    out = perturb_normals(t64(n), t64(t), t64(sign), t64(rgb)).numpy()
    b = sign * np.cross(n, t)
    expected = rodrigues(n, unit(np.cross(n, b)), np.arctan2(y[:, 0], z[:, 0]))
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_perturb_normals_is_mikktspace_pixel_formula_on_raw_interpolants():
    """Interpolated normals and tangents are neither unit nor orthogonal; MikkTSpace (and
    Blender's Normal Map node) use them as they are, so a Gram-Schmidt step would shade in a
    different frame than the one the map was baked in."""
    rng = np.random.default_rng(6)
    normal = rng.standard_normal((2, 4, 5, 3))
    tangent = rng.standard_normal((2, 4, 5, 3))
    rgb = rng.uniform(size=(2, 4, 5, 3))
    sign = np.array([-1.0])  # broadcast to every pixel
    out = perturb_normals(t64(normal), t64(tangent), t64(sign), t64(rgb)).numpy()
    np.testing.assert_allclose(out, mikktspace_pixel(normal, tangent, sign, rgb), atol=1e-12)
    n, t = (
        unit(normal),
        unit(tangent - unit(normal) * np.sum(unit(normal) * tangent, -1)[..., None]),
    )
    assert np.abs(out - mikktspace_pixel(n, t, sign, rgb)).max() > 0.1  # not Gram-Schmidt


def test_map_values_below_half_in_z_bend_past_the_tangent_plane_as_in_blender():
    """Blender's Normal Map node does not clamp: z < 0 points into the surface. (The
    optimizer keeps its maps' z >= 0 instead, ``ObjectState.clamp_maps``.)"""
    n, t, sign = orthonormal_frames(50, 11)
    rng = np.random.default_rng(12)
    rgb = np.concatenate([rng.uniform(0.3, 0.7, (50, 2)), rng.uniform(0.0, 0.45, (50, 1))], 1)
    out = perturb_normals(t64(n), t64(t), t64(sign), t64(rgb)).numpy()
    assert np.all(np.sum(out * n, axis=1) < 0)
    np.testing.assert_allclose(out, mikktspace_pixel(n, t, sign, rgb), atol=1e-12)


def test_perturb_normals_gradients_match_finite_differences():
    normal, tangent, sign = random_frames(6, 8)
    rgb = np.random.default_rng(9).uniform(size=(6, 3))
    args = [t64(x).requires_grad_() for x in (normal, tangent, sign, rgb)]
    torch.autograd.gradcheck(perturb_normals, args)
    torch.autograd.gradcheck(
        lambda n, t, c: perturb_normals(n, t, None, c), [args[0], args[1], args[3]]
    )
    # Broadcast inputs: one tangent and one map colour for all pixels.
    t1 = t64(tangent[:1]).requires_grad_()
    c1 = t64(rgb[:1]).requires_grad_()
    torch.autograd.gradcheck(lambda n, t, c: perturb_normals(n, t, None, c), [args[0], t1, c1])


def test_perturb_normals_parallel_tangent_is_finite():
    normal = t64([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]).requires_grad_()
    tangent = t64([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]).requires_grad_()
    rgb = t64([[0.9, 0.2, 0.8], [0.9, 0.2, 0.8]])
    out = perturb_normals(normal, tangent, None, rgb)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(normal.grad).all()
    assert torch.isfinite(tangent.grad).all()


# ----------------------------------------------------------------------------------------------
# diffuse
# ----------------------------------------------------------------------------------------------


def lambert_numpy(albedo, normal, position, light, power, ambient, falloff=False):
    to_light = light - position
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    cos = np.maximum(np.sum(normal * to_light, axis=-1, keepdims=True) / dist, 0.0)
    if falloff:
        cos = cos / dist**2
    return albedo * (ambient + power / np.pi * cos)


@pytest.mark.parametrize("falloff", [False, True])
def test_diffuse_matches_numpy_lambert(falloff):
    rng = np.random.default_rng(10)
    shape = (3, 6, 7)
    albedo = rng.uniform(size=(*shape, 3))
    normal = unit(rng.standard_normal((*shape, 3)))
    position = rng.uniform(-1, 1, (*shape, 3))
    light = rng.uniform(-10, 10, (3, 1, 1, 3))  # one light per view, broadcast over pixels
    power = rng.uniform(1, 8, (3, 1, 1, 1))
    expected = lambert_numpy(albedo, normal, position, light, power, 0.1, falloff)
    out = diffuse(
        t64(albedo), t64(normal), t64(position), t64(light), light_power=t64(power),
        ambient=0.1, falloff=falloff,
    )  # fmt: skip
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-12, atol=1e-14)
    out32 = diffuse(
        *(torch.tensor(x, dtype=torch.float32) for x in (albedo, normal, position, light)),
        light_power=5.0,
        falloff=falloff,
    )
    np.testing.assert_allclose(
        out32.numpy(), lambert_numpy(albedo, normal, position, light, 5.0, 0.1, falloff), atol=1e-5
    )


def test_back_facing_light_gives_ambient_only():
    rng = np.random.default_rng(11)
    normal = unit(rng.standard_normal((200, 3)))
    position = rng.uniform(-1, 1, (200, 3))
    # Put the light behind every surface point: position - (random distance) * normal.
    light = position - rng.uniform(0.5, 10.0, (200, 1)) * unit(
        normal + 0.3 * rng.uniform(-1, 1, (200, 3))
    )
    assert np.all(np.sum(normal * (light - position), axis=1) < 0)
    albedo = rng.uniform(size=(200, 3))
    ambient = t64([0.05, 0.1, 0.2])  # a coloured ambient
    out = diffuse(t64(albedo), t64(normal), t64(position), t64(light), ambient=ambient)
    np.testing.assert_array_equal(out.numpy(), albedo * ambient.numpy())


def test_default_light_keeps_a_grey_object_in_range():
    # Documented choice: no falloff, power 5 -> a 0.5 albedo peaks at 0.5 (0.1 + 5 / pi).
    for distance in (5.0, 12.0):
        out = diffuse(
            t64([[0.5, 0.5, 0.5]]), t64([[0.0, 0.0, 1.0]]), t64([[0.0, 0.0, 1.0]]),
            t64([[0.0, 0.0, 1.0 + distance]]),
        )  # fmt: skip
        np.testing.assert_allclose(out.numpy(), 0.5 * (0.1 + 5.0 / np.pi), rtol=1e-12)


@pytest.mark.parametrize("falloff", [False, True])
def test_diffuse_gradients_match_finite_differences(falloff):
    rng = np.random.default_rng(12)
    albedo = t64(rng.uniform(size=(2, 5, 3))).requires_grad_()
    normal = t64(unit(rng.standard_normal((2, 5, 3)))).requires_grad_()
    position = t64(rng.uniform(-1, 1, (2, 5, 3))).requires_grad_()
    light = t64(rng.uniform(-4, 4, (2, 1, 3))).requires_grad_()
    power = t64([[[5.0]], [[3.0]]]).requires_grad_()
    ambient = t64([0.1, 0.2, 0.05]).requires_grad_()
    torch.autograd.gradcheck(
        lambda *a: diffuse(*a[:4], light_power=a[4], ambient=a[5], falloff=falloff),
        (albedo, normal, position, light, power, ambient),
    )


# ----------------------------------------------------------------------------------------------
# composite_layers
# ----------------------------------------------------------------------------------------------


def over_numpy(rgb, alpha, background):
    """Front-to-back 'over', accumulating transmittance (independent of the nested form)."""
    out = np.zeros(np.broadcast_shapes(rgb[0].shape, np.shape(background)))
    transmittance = np.ones(alpha[0].shape)
    for c, a in zip(rgb, alpha, strict=True):
        out = out + transmittance * a * c
        transmittance = transmittance * (1 - a)
    return out + transmittance * background


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_composite_matches_over_operations(layers):
    rng = np.random.default_rng(13 + layers)
    rgb = rng.uniform(size=(layers, 2, 4, 4, 3))
    alpha = rng.uniform(size=(layers, 2, 4, 4, 1))
    alpha[:, :, 0, 0] = 0.0  # pixels no layer covers: the background shows
    background = rng.uniform(size=(2, 1, 1, 3))
    out = composite_layers(t64(rgb), t64(alpha), t64(background)).numpy()
    np.testing.assert_allclose(out, over_numpy(rgb, alpha, background), atol=1e-14)
    np.testing.assert_array_equal(out[:, 0, 0], np.broadcast_to(background[:, 0, 0], (2, 3)))
    if layers == 2:  # the nested form written out
        nested = alpha[0] * rgb[0] + (1 - alpha[0]) * (
            alpha[1] * rgb[1] + (1 - alpha[1]) * background
        )
        np.testing.assert_allclose(out, nested, atol=1e-14)
    # A sequence of layers gives the same as the stacked tensor.
    seq = composite_layers(list(t64(rgb)), list(t64(alpha)), t64(background)).numpy()
    np.testing.assert_array_equal(seq, out)


def test_opaque_front_layer_hides_everything_behind():
    rng = np.random.default_rng(20)
    rgb = t64(rng.uniform(size=(2, 50, 3)))
    alpha = t64(np.stack([np.ones((50, 1)), rng.uniform(size=(50, 1))]))
    out = composite_layers(rgb, alpha, t64(rng.uniform(size=(50, 3))))
    np.testing.assert_array_equal(out.numpy(), rgb[0].numpy())


def test_composite_gradients_match_finite_differences():
    rng = np.random.default_rng(21)
    rgb = t64(rng.uniform(size=(2, 3, 4, 3))).requires_grad_()
    alpha = t64(rng.uniform(0.05, 0.95, size=(2, 3, 4, 1))).requires_grad_()
    background = t64(rng.uniform(size=(3, 1, 3))).requires_grad_()
    torch.autograd.gradcheck(composite_layers, (rgb, alpha, background))
