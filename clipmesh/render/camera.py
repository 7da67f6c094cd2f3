"""Cameras: view and projection matrices, the paper's random training views, lights, offsets.

Conventions (docs/RENDERING.md): world right-handed with Z up; a ``view`` matrix maps world to
camera space, where the camera looks down its -Z axis with +Y up in the image and +X to the
right; ``proj`` is an OpenGL projection (clip space, z/w = -1 at the near plane, +1 at the far
plane) from a vertical field of view. Points are transformed as column vectors:
``clip = proj @ view @ [x, y, z, 1]``.

Random views follow docs/METHOD.md ("Cameras"): they orbit the scene centre at a distance
measured in units of the scene's bounding-sphere radius; azimuth uniform in 0-360 deg (0 puts
the camera on the -Y side, the scene's front, looking towards +Y; azimuth grows
counter-clockwise seen from above, so 90 deg is the +X side); elevation 90 deg * Beta(1, 5);
vertical field of view uniform in 30-90 deg; distance uniform in 5-12 radii. All randomness
comes from a caller's ``torch.Generator``, so runs are reproducible.

Two lenses turn a sampled field of view into a projection (``LENSES``). ``"exact"``: the
OpenGL matrix of that field of view. ``"reference"``: the public reference implementation's
(CLIP-Mesh, ``utils/camera.py`` ``persp_proj``), which stores the focal length
``1 / tan(fov / 2)`` in an integer array and so renders with its integer part: 1, 2 or 3 for
30-90 deg (about 61 / 27 / 11 % of views, mean 1.5 against the exact lens's 1.92), so objects
fill less of the image than the sampled field of view says. Those are the images the paper's
results were made from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

__all__ = [
    "LENSES",
    "Cameras",
    "apply_image_offsets",
    "held_out_camera",
    "image_offsets",
    "light_directions",
    "look_at",
    "orbit_eye",
    "perspective",
    "reference_lens_fov",
    "reposition_shifts",
    "sample_cameras",
    "shift_cameras",
    "transform",
    "view_angles",
]

# A right vector |forward x up| shorter than this (unit vectors: the sine of the angle between
# them) means the view direction is parallel to ``up``; the cross product is then mostly rounding
# noise, so another up vector is used (see look_at). 1e-6 rad is far below any sampled camera's
# distance from the pole in float32 (elevation 90 deg needs U = 1 exactly).
_PARALLEL_EPS = 1e-6

TensorLike = torch.Tensor | Sequence[float] | float

#: How a sampled field of view becomes a projection (module docstring): the exact lens, or the
#: reference implementation's integer focal length.
LENSES = ("exact", "reference")


def _as_tensor(x: TensorLike, like: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
    if like is not None:
        kwargs = {"dtype": like.dtype, "device": like.device}
    return torch.as_tensor(x, **kwargs)


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)


def look_at(
    eye: torch.Tensor, target: TensorLike, up: TensorLike = (0.0, 0.0, 1.0)
) -> torch.Tensor:
    """World-to-camera matrices of cameras at ``eye`` looking at ``target``.

    Args:
        eye: [B,3] camera positions (world).
        target: [B,3] or [3] points looked at (world).
        up: [3] or [B,3] world direction that should appear upwards in the image. Only its
            component perpendicular to the view direction matters.

    Returns:
        view: [B,4,4], rows 0-2 the camera's right (+X), up (+Y) and backward (+Z) axes in world
        coordinates, translation ``-R @ eye``. Differentiable in ``eye`` and ``target``.

    When the view direction is parallel to ``up`` (eye straight above or below the target with
    Z up) the image's up is undefined. Then world +Y is used as up instead (or +Z if ``up``
    itself is along Y). With Z up this gives Blender's top view (Numpad 7) from above: +X to the
    right, +Y up in the image; from below +Y is also up and +X is to the left. Note that
    cameras approaching the pole keep the azimuth-dependent roll of ``up``; only the exact pole
    switches, so the fallback is a (measure-zero) discontinuity, not a smooth limit.
    """
    eye = torch.as_tensor(eye)
    target = _as_tensor(target, eye).expand_as(eye)
    up = _as_tensor(up, eye).expand_as(eye)
    forward = _normalize(target - eye)
    right = torch.linalg.cross(forward, up)
    right_norm = torch.linalg.vector_norm(right, dim=-1, keepdim=True)
    up_norm = torch.linalg.vector_norm(up, dim=-1, keepdim=True)
    degenerate = right_norm <= _PARALLEL_EPS * up_norm
    if bool(degenerate.any()):
        unit_up = up / up_norm
        y_axis = eye.new_tensor([0.0, 1.0, 0.0]).expand_as(eye)
        z_axis = eye.new_tensor([0.0, 0.0, 1.0]).expand_as(eye)
        up_is_y = unit_up[..., 1:2].abs() > 1.0 - 1e-6
        fallback = torch.where(up_is_y, z_axis, y_axis)
        right = torch.where(degenerate, torch.linalg.cross(forward, fallback), right)
    right = _normalize(right)
    cam_up = torch.linalg.cross(right, forward)
    rotation = torch.stack([right, cam_up, -forward], dim=-2)  # [B,3,3], rows = camera axes
    translation = -(rotation @ eye.unsqueeze(-1))  # [B,3,1]
    bottom = eye.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*eye.shape[:-1], 1, 4)
    return torch.cat([torch.cat([rotation, translation], dim=-1), bottom], dim=-2)


def perspective(
    fov_y_deg: TensorLike,
    aspect: float = 1.0,
    near: TensorLike = 0.1,
    far: TensorLike = 100.0,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """OpenGL projection matrices (glFrustum / gluPerspective) from a vertical field of view.

    Args:
        fov_y_deg: [B] or a float: full vertical field of view in degrees. For square images it
            equals the horizontal one, as Blender's camera ``angle`` with sensor fit 'AUTO'.
        aspect: image width / height.
        near, far: distances of the clip planes along the view axis (world units), floats or
            [B]; camera-space points at z = -near map to z/w = -1, at z = -far to +1.
        dtype, device: of the result when ``fov_y_deg`` is not a tensor (default float32, CPU);
            otherwise ``fov_y_deg``'s (float32 if it is an integer tensor).

    Returns:
        proj: [B,4,4] ([1,4,4] for a float). ``x_ndc = f / aspect * x / -z``, ``y_ndc = f * y /
        -z`` with the focal length ``f = 1 / tan(fov_y / 2)``, w = -z.
    """
    if isinstance(fov_y_deg, torch.Tensor):
        fov = fov_y_deg if fov_y_deg.is_floating_point() else fov_y_deg.float()
        if dtype is not None or device is not None:
            fov = fov.to(dtype=dtype, device=device)
    else:
        fov = torch.as_tensor(fov_y_deg, dtype=dtype or torch.float32, device=device)
    fov = fov.reshape(-1)
    near = _as_tensor(near, fov).expand_as(fov)
    far = _as_tensor(far, fov).expand_as(fov)
    focal = 1.0 / torch.tan(torch.deg2rad(fov) / 2)
    proj = fov.new_zeros(fov.shape[0], 4, 4)
    proj[:, 0, 0] = focal / aspect
    proj[:, 1, 1] = focal
    proj[:, 2, 2] = (far + near) / (near - far)
    proj[:, 2, 3] = 2 * far * near / (near - far)
    proj[:, 3, 2] = -1.0
    return proj


def reference_lens_fov(fov_deg: torch.Tensor) -> torch.Tensor:
    """The field of view the reference implementation renders for a sampled one, degrees.

    Its projection keeps the integer part of the focal length ``1 / tan(fov / 2)``; the
    returned ``2 atan(1 / f)`` is the field of view of that focal length (36.87 deg for f = 3,
    53.13 for 2, 90 for 1). Wider than 90 deg the reference's focal length would be 0, a
    degenerate image: here it stays at 1 (90 deg).

    Args:
        fov_deg: [B] sampled vertical fields of view, degrees, floating point.

    Returns:
        [B], same dtype and device.
    """
    focal = torch.floor(1.0 / torch.tan(torch.deg2rad(fov_deg) / 2)).clamp_min(1.0)
    return torch.rad2deg(2 * torch.atan(1.0 / focal))


def transform(points: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """Homogeneous transform of 3D points by 4x4 matrices (column-vector convention).

    Args:
        points: [V,3] (shared by all matrices) or [B,V,3].
        matrices: [B,4,4], e.g. ``Cameras.clip_matrix``.

    Returns:
        [B,V,4] = ``(M @ [x, y, z, 1]^T)^T``: clip-space positions for a clip matrix.
        Differentiable in both arguments.
    """
    # p @ M[:, :3]^T + M[:, 3] avoids materializing the homogeneous [B,V,4] input.
    linear = matrices[..., :, :3].transpose(-1, -2)  # [B,3,4]
    return torch.matmul(points, linear) + matrices[..., None, :, 3]


@dataclass
class Cameras:
    """A batch of B pinhole cameras.

    Attributes:
        view: [B,4,4] world -> camera.
        proj: [B,4,4] camera -> clip (OpenGL).
        eye: [B,3] camera positions (world).
        fov_deg: [B] vertical field of view, degrees.
        target: [B,3] the point each camera looks at (the orbit centre), or None for cameras
            built from bare matrices; ``light_directions`` needs it.
    """

    view: torch.Tensor
    proj: torch.Tensor
    eye: torch.Tensor
    fov_deg: torch.Tensor
    target: torch.Tensor | None = None

    @property
    def clip_matrix(self) -> torch.Tensor:
        """[B,4,4] world -> clip, ``proj @ view``."""
        return self.proj @ self.view

    def __len__(self) -> int:
        return self.view.shape[0]

    def __getitem__(self, index) -> Cameras:
        """A sub-batch (an int index keeps the batch dimension)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        target = None if self.target is None else self.target[index]
        return Cameras(
            self.view[index], self.proj[index], self.eye[index], self.fov_deg[index], target
        )

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Cameras:
        """The same cameras with every tensor on ``device`` (and of ``dtype`` if given)."""

        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device=device, dtype=dtype)

        return Cameras(
            move(self.view), move(self.proj), move(self.eye), move(self.fov_deg), move(self.target)
        )


def orbit_eye(
    centre: torch.Tensor,
    distance: torch.Tensor,
    azimuth_deg: torch.Tensor,
    elevation_deg: torch.Tensor,
) -> torch.Tensor:
    """[B,3] camera positions on a sphere around ``centre`` [3] (docs/METHOD.md, "Cameras").

    Azimuth 0 is the -Y side (the front), 90 the +X side (counter-clockwise seen from above);
    elevation 0 is the horizon, 90 straight above. ``distance``, the angles: [B].
    """
    az = torch.deg2rad(azimuth_deg)
    el = torch.deg2rad(elevation_deg)
    direction = torch.stack(
        [torch.cos(el) * torch.sin(az), -torch.cos(el) * torch.cos(az), torch.sin(el)], dim=-1
    )
    return centre + distance[:, None] * direction


def _cameras(
    centre: torch.Tensor,
    eye: torch.Tensor,
    fov_deg: torch.Tensor,
    near: torch.Tensor | float,
    far: torch.Tensor | float,
    dtype: torch.dtype,
    device: torch.device | str | None,
) -> Cameras:
    target = centre.expand_as(eye)
    view = look_at(eye, target)
    proj = perspective(fov_deg, 1.0, near, far)
    return Cameras(view, proj, eye, fov_deg, target.clone()).to(device=device, dtype=dtype)


def sample_cameras(
    n: int,
    *,
    generator: torch.Generator,
    centre: TensorLike = (0.0, 0.0, 0.0),
    radius: float = 1.0,
    azimuth: tuple[float, float] = (0.0, 360.0),
    elevation_max_deg: float = 90.0,
    elevation_beta: float = 5.0,
    fov: tuple[float, float] = (30.0, 90.0),
    distance: tuple[float, float] = (5.0, 12.0),
    near: float = 0.1,
    far: float = 100.0,
    lens: str = "exact",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Cameras:
    """The paper's random training views (docs/METHOD.md, "Cameras"), square images.

    Args:
        n: number of views B.
        generator: the source of all randomness. Samples are drawn on its device, in float64,
            four numbers per camera (azimuth, elevation, fov, distance, in that order, row i for
            camera i), so camera i does not depend on n and the same seed gives the same
            cameras on any target ``device``.
        centre: [3] the point looked at: the bounding-sphere centre of the scene (world).
        radius: the bounding-sphere radius: ``distance``, ``near`` and ``far`` are in units of
            it. The reference's 5-12 is for a "unit-size" object, which we read as radius 1 (the
            reference code scales its template so that its bounding box is [-1, 1]^3; for the
            sphere template that is a bounding-sphere radius of 1).
        azimuth: degrees, uniform in [lo, hi).
        elevation_max_deg, elevation_beta: elevation = max * X with X ~ Beta(1, beta) (degrees
            above the horizon; mean max / (1 + beta) = 15 deg for the defaults). Sampled by
            inverting the CDF 1 - (1 - x)^beta: X = 1 - (1 - U)^(1 / beta), U ~ U[0, 1), which
            uses the generator (torch.distributions.Beta cannot).
        fov: vertical (= horizontal) field of view in degrees, uniform.
        distance: camera distance from ``centre``, uniform, in radii.
        near, far: clip planes, in radii (0.1 and 100 radii: the scene, within one radius of
            the centre, lies between 4 and 13 radii from every camera).
        lens: one of ``LENSES``: ``"exact"`` renders the sampled field of view;
            ``"reference"`` the reference implementation's integer focal length for it
            (:func:`reference_lens_fov`), the same draws either way.
        dtype, device: of the returned tensors.

    Returns:
        Cameras with ``target`` = ``centre`` for every view, up = world +Z; ``fov_deg`` the
        field of view each renders (with the reference lens, not the sampled one).
    """
    if lens not in LENSES:
        raise ValueError(f"lens must be one of {LENSES}, got {lens!r}")
    gen_device = generator.device
    u = torch.rand(n, 4, generator=generator, dtype=torch.float64, device=gen_device)
    centre_t = torch.as_tensor(centre, dtype=torch.float64, device=gen_device).reshape(3)
    azimuth_deg = azimuth[0] + (azimuth[1] - azimuth[0]) * u[:, 0]
    beta = 1.0 - (1.0 - u[:, 1]) ** (1.0 / elevation_beta)
    elevation_deg = elevation_max_deg * beta
    fov_deg = fov[0] + (fov[1] - fov[0]) * u[:, 2]
    if lens == "reference":
        fov_deg = reference_lens_fov(fov_deg)
    dist = radius * (distance[0] + (distance[1] - distance[0]) * u[:, 3])
    eye = orbit_eye(centre_t, dist, azimuth_deg, elevation_deg)
    return _cameras(centre_t, eye, fov_deg, near * radius, far * radius, dtype, device)


def held_out_camera(
    centre: TensorLike = (0.0, 0.0, 0.0),
    radius: float = 1.0,
    elevation_deg: float = 45.0,
    azimuth_deg: float = 0.0,
    fov_deg: float = 60.0,
    distance: float = 10.0,
    *,
    near: float = 0.1,
    far: float = 100.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Cameras:
    """The evaluation view (B = 1): 45 deg elevation (training elevations are mostly below 30).

    Defaults: azimuth 0 (from the front, -Y), fov 60 deg and distance 10 radii, the reference
    configuration's logging camera (``log_fov``, ``log_dist``), whose 30 deg elevation the
    paper's evaluation replaces by 45. ``distance``, ``near``, ``far`` are in units of
    ``radius`` as in :func:`sample_cameras`.
    """
    centre_t = torch.as_tensor(centre, dtype=torch.float64).reshape(3)
    one = torch.ones(1, dtype=torch.float64)
    eye = orbit_eye(centre_t, one * (distance * radius), one * azimuth_deg, one * elevation_deg)
    return _cameras(centre_t, eye, one * fov_deg, near * radius, far * radius, dtype, device)


def _orthonormal_frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors [B,3] completing unit normals n [B,3] to a right-handed frame.

    Duff et al., "Building an orthonormal basis, revisited" (JCGT 2017): branch-free and
    continuous except at n_z = -1 exactly, with no near-parallel cross products.
    """
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=-1)
    s = torch.stack([b, sign + y * y * a, -y], dim=-1)
    return t, s


def light_directions(
    cameras: Cameras, generator: torch.Generator, centre: torch.Tensor | None = None
) -> torch.Tensor:
    """Random point-light positions [B,3] around the cameras (docs/METHOD.md, "Cameras").

    For each camera the light's direction from the centre is drawn from the cosine-weighted
    hemisphere around the unit vector from the centre to the camera (density cos(theta) / pi,
    so E[cos theta] = 2/3 and the light is never behind the object as seen from the camera),
    and the light is put at the camera's distance from the centre. Its power (5 in the paper)
    is the shading code's business.

    Args:
        cameras: B cameras; their ``target`` is the centre unless ``centre`` ([3] or [B,3]) is
            given.
        generator: the randomness (two uniforms per camera, drawn in float64 on its device).

    Returns:
        [B,3] world positions, on the cameras' device and dtype.
    """
    if centre is None:
        if cameras.target is None:
            raise ValueError("light_directions needs the centre: cameras.target or centre=")
        centre = cameras.target
    eye = cameras.eye.to(torch.float64)
    centre = torch.as_tensor(centre, dtype=torch.float64, device=eye.device).expand_as(eye)
    offset = eye - centre
    dist = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
    axis = offset / dist
    u = torch.rand(len(eye), 2, generator=generator, dtype=torch.float64, device=generator.device)
    u = u.to(eye.device)
    # Malley's method: uniform on the unit disc, lifted to the hemisphere.
    r = torch.sqrt(u[:, 0:1])
    phi = 2 * math.pi * u[:, 1:2]
    cos_theta = torch.sqrt(1.0 - u[:, 0:1])
    t, s = _orthonormal_frame(axis)
    direction = r * torch.cos(phi) * t + r * torch.sin(phi) * s + cos_theta * axis
    return (centre + dist * direction).to(cameras.eye.dtype)


def image_offsets(
    n: int,
    generator: torch.Generator,
    max_offset: float,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Random shifts of the object in the image (docs/METHOD.md, "Cameras").

    Returns:
        [B,2] (dx, dy) uniform in [-max_offset, max_offset], in NDC units: 1 is half the image
        width (dx) or height (dy); +dx moves the object right, +dy up (towards row 0).
        Apply with :func:`apply_image_offsets`.
    """
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64, device=generator.device)
    return ((2 * u - 1) * max_offset).to(dtype=dtype, device=device)


def reposition_shifts(
    n: int,
    generator: torch.Generator,
    limit: float,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Random world-space moves of the object (docs/METHOD.md, "Cameras").

    The reference (``utils/camera.py``, ``CameraBatch.__getitem__``) translates the object by
    ``U(-limit, limit)`` along the world's horizontal x axis and its up axis, whatever the
    camera: seen from the side the move is along the view axis and only changes the object's
    size, seen from the front it moves across the image. Our up axis is Z.

    Args:
        n: views B; limit: the largest move along each axis, world units.
        generator: two uniforms per view, drawn in float64 on its device.

    Returns:
        [B,3] moves (dx, 0, dz). Apply with :func:`shift_cameras`.
    """
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64, device=generator.device)
    u = (2 * u - 1) * limit
    shift = torch.stack([u[:, 0], torch.zeros_like(u[:, 0]), u[:, 1]], dim=-1)
    return shift.to(dtype=dtype, device=device)


def shift_cameras(cameras: Cameras, shift: torch.Tensor) -> Cameras:
    """The cameras that see the scene moved by ``shift`` [B,3] (world units): every camera,
    its target and its view moved by ``-shift``, which renders exactly what moving the
    objects would (``view @ translate(shift)``), and keeps them where they are for
    everything else (lights, shading positions)."""
    shift = shift.to(device=cameras.view.device, dtype=cameras.view.dtype)
    translate = torch.eye(4, dtype=shift.dtype, device=shift.device).repeat(len(shift), 1, 1)
    translate[:, :3, 3] = shift
    target = None if cameras.target is None else cameras.target - shift
    return Cameras(
        cameras.view @ translate, cameras.proj, cameras.eye - shift, cameras.fov_deg, target
    )


def apply_image_offsets(clip: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Shift clip-space positions [B,V,4] by NDC offsets [B,2]: x += dx w, y += dy w.

    After the division by w every point moves by exactly (dx, dy) in NDC, whatever its depth:
    the image is translated (as a shifted principal point would do, or a crop of a larger
    image) while perspective, depth and w are untouched. This is not the same as moving the
    object in the world, which would also change how it is seen. Differentiable in both.
    """
    shift = offsets[:, None, :] * clip[..., 3:4]
    return torch.cat([clip[..., :2] + shift, clip[..., 2:]], dim=-1)


def view_angles(cameras: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """(azimuth, elevation) in degrees [B] of each camera seen from its target, as
    :func:`orbit_eye` measures them (azimuth 0 the front, -Y; elevation 90 straight above);
    the inverse of ``orbit_eye`` for cameras built with a target."""
    if cameras.target is None:
        raise ValueError("view_angles needs cameras with a target")
    x, y, z = (cameras.eye - cameras.target).double().unbind(-1)
    azimuth = torch.rad2deg(torch.atan2(x, -y))
    elevation = torch.rad2deg(torch.atan2(z, torch.hypot(x, y)))
    return azimuth, elevation
