"""The map fill (clipmesh/maps): UV coverage, islands and seams against independent numpy
references, pull-push, the bake margin (its reach, plain dilation, the sample across a seam),
and what a short optimizer run exports with it."""

import numpy as np
import pytest
import torch
import xatlas
from devices import device_params
from small_runs import small_config, small_sphere

from clipmesh.geometry import uv_sphere
from clipmesh.maps import (
    TexelFill,
    island_mask,
    margin_width,
    pull_push,
    seam_edges,
    uv_coverage,
    uv_islands,
)
from clipmesh.optim.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from clipmesh.optim.loop import _Loop, generate
from clipmesh.optim.state import ObjectState
from clipmesh.render.augment import gaussian_blur
from clipmesh.scene import Scene, SceneObject, initial_albedo


def centres_uv(height: int, width: int) -> np.ndarray:
    """[H,W,2] UV of the texel centres, row 0 at the top (docs/RENDERING.md)."""
    j, i = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([(j + 0.5) / width, 1.0 - (i + 0.5) / height], axis=-1)


def barycentrics_np(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[3,2] triangle, [N,2] points -> [N,3] barycentrics, by Cramer's rule in float64."""
    a, b, c = tri
    m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    w12 = np.linalg.solve(m, (points - a).T).T
    return np.column_stack([1.0 - w12.sum(1), w12])


def bilinear_np(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[H,W,C] map sampled bilinearly at [N,2] UV (edge texels repeat)."""
    h, w = tex.shape[:2]
    x, y = uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def at(yy, xx):
        return tex[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]

    return (
        (1 - fx) * (1 - fy) * at(y0, x0)
        + fx * (1 - fy) * at(y0, x0 + 1)
        + (1 - fx) * fy * at(y0 + 1, x0)
        + fx * fy * at(y0 + 1, x0 + 1)
    )


def footprint_spread(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[N,C] max - min of the four texels ``bilinear_np`` reads at each [N,2] UV."""
    h, w = tex.shape[:2]
    x0 = np.floor(uv[:, 0] * w - 0.5).astype(int)
    y0 = np.floor((1.0 - uv[:, 1]) * h - 0.5).astype(int)
    taps = np.stack([tex[np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)]
                     for dy in (0, 1) for dx in (0, 1)])  # fmt: skip
    return taps.max(0) - taps.min(0)


def t64(array, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor(np.ascontiguousarray(array), dtype=dtype)


# --- coverage, islands, seams ---------------------------------------------------------------


def test_uv_coverage_matches_a_point_in_triangle_reference():
    rng = np.random.default_rng(3)
    height, width = 37, 53  # odd and not square: rows and columns cannot be swapped unseen
    uvs = rng.random((3 * 30, 2))
    uv_faces = np.arange(len(uvs)).reshape(-1, 3)
    face, bary = uv_coverage(t64(uvs), t64(uv_faces, torch.int64), height, width)
    points = centres_uv(height, width).reshape(-1, 2)
    inside = np.stack([barycentrics_np(uvs[f], points).min(1) for f in uv_faces], axis=1)
    # Centres within rounding of an edge may fall either way; random UVs put none there.
    clear = (np.abs(inside) > 1e-9).all(1)
    assert clear.mean() > 0.99
    covered = (inside >= 0).any(1)
    top = np.where(inside >= 0, np.arange(len(uv_faces)), -1).max(1)  # the largest index wins
    assert 0.2 < covered.mean() < 0.95
    assert np.array_equal(face.numpy().reshape(-1)[clear], top[clear])
    assert np.array_equal(island_mask(t64(uvs), t64(uv_faces, torch.int64), height, width)
                          .numpy().reshape(-1)[clear], covered[clear])  # fmt: skip
    # The barycentrics rebuild each covered centre from its triangle's corners.
    f = face.numpy().reshape(-1)
    hit = f >= 0
    rebuilt = np.einsum("nk,nkc->nc", bary.numpy().reshape(-1, 3)[hit], uvs[uv_faces[f[hit]]])
    assert np.allclose(rebuilt, points[hit], atol=1e-12)


def test_uv_islands_join_faces_by_shared_uv_edges_not_corners():
    # Two unit squares side by side share an edge (one island, with UV points duplicated by
    # index); a third square touches the second at one corner only (its own island).
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    uvs = np.vstack([square * 0.2, square * 0.2 + [0.2, 0], square * 0.2 + [0.4, 0.2]])
    quads = np.arange(12).reshape(3, 4)
    uv_faces = np.vstack([[[q[0], q[1], q[2]], [q[0], q[2], q[3]]] for q in quads])
    labels = uv_islands(t64(uvs), t64(uv_faces, torch.int64)).numpy()
    assert labels.tolist() == [0, 0, 0, 0, 4, 4]
    # An xatlas atlas: as many islands as it made charts.
    mesh = uv_sphere(12, 8)
    atlas = xatlas.Atlas()
    atlas.add_mesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    atlas.generate()
    _, indices, atlas_uvs = atlas.get_mesh(0)
    found = uv_islands(t64(atlas_uvs), t64(indices.astype(np.int64), torch.int64))
    assert len(torch.unique(found)) == atlas.chart_count > 1


def test_seam_edges_of_the_uv_sphere():
    # The equirectangular map cuts the sphere along the meridian at u = 0 / 1, and every pole
    # triangle has a pole UV point of its own, so each edge to a pole is a seam too.
    segments, rings = 12, 8
    mesh = uv_sphere(segments, rings)
    north, south = (rings - 1) * segments, (rings - 1) * segments + 1

    def ring(r, s):
        return r * segments + s % segments

    expected = {tuple(sorted((north, ring(0, s)))) for s in range(segments)}
    expected |= {tuple(sorted((south, ring(rings - 2, s)))) for s in range(segments)}
    expected |= {(ring(r, 0), ring(r + 1, 0)) for r in range(rings - 2)}
    found = seam_edges(t64(mesh.faces, torch.int64), t64(mesh.uvs), t64(mesh.uv_faces, torch.int64))
    assert {tuple(e) for e in found.tolist()} == expected


# --- pull-push ------------------------------------------------------------------------------


def test_pull_push_fills_a_hole_with_the_one_colour_around_it_exactly():
    rng = np.random.default_rng(0)
    h, w = 45, 38
    rows, cols = np.mgrid[:h, :w]
    hole = (rows - 20) ** 2 + (cols - 17) ** 2 < 12**2
    colour = np.array([0.25, 0.625, 0.75, 1.0])  # dyadic: its sums and averages are exact
    tex = np.where(hole[..., None], rng.random((h, w, 4)) * 9, colour)
    out = pull_push(t64(tex, torch.float32), t64(~hole, torch.bool)).numpy()
    assert np.array_equal(out[hole], np.broadcast_to(colour, out[hole].shape).astype(np.float32))
    # Valid texels of any colour come back bit for bit; the filled ones lie between them.
    tex = rng.random((h, w, 3)).astype(np.float32)
    valid = rng.random((h, w)) < 0.05
    out = pull_push(torch.tensor(tex), torch.tensor(valid)).numpy()
    assert np.array_equal(out[valid], tex[valid])
    assert out.min() >= tex[valid].min() and out.max() <= tex[valid].max()
    # Nothing valid: nothing to fill from, the map as it was.
    out = pull_push(torch.tensor(tex), torch.zeros(h, w, dtype=torch.bool)).numpy()
    assert np.array_equal(out, tex)


# --- the margin -----------------------------------------------------------------------------


def test_margin_width_scales_blenders_16_texels_at_1024():
    assert [margin_width(s) for s in (16, 64, 256, 512, 1024, 2048)] == [1, 1, 4, 8, 16, 32]


def square_chart(low: float, side: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(faces, uvs, uv_faces) of one quad (two triangles) over a UV square: one island whose
    four edges are mesh boundary edges."""
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float) * side + low
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return faces, uvs, faces.copy()


def test_margin_reaches_exactly_n_texels_and_copies_the_nearest_island_texel():
    size, n = 40, 5
    faces, uvs, uv_faces = square_chart(0.31, 0.27)
    fill = TexelFill.build(t64(faces, torch.int64), t64(uvs), t64(uv_faces, torch.int64),
                           size, size, margin=n)  # fmt: skip
    island = fill.island.numpy()
    # Chessboard distance of every texel to the island, by brute force.
    ir, ic = np.nonzero(island)
    rows, cols = np.mgrid[:size, :size]
    chess = np.maximum(np.abs(rows[..., None] - ir), np.abs(cols[..., None] - ic)).min(-1)
    assert np.array_equal(fill.band.numpy(), chess <= n)
    assert (chess == n).any() and (chess == n + 1).any()
    rng = np.random.default_rng(1)
    tex = np.where(island[..., None], rng.random((size, size, 3)), 7.0).astype(np.float32)
    out = fill(torch.tensor(tex)).numpy()
    assert not fill.across.any()  # mesh boundary edges only: plain dilation
    euclid = np.hypot(rows[..., None] - ir, cols[..., None] - ic)
    for r, c in zip(*np.nonzero((chess > 0) & (chess <= n)), strict=True):
        nearest = np.flatnonzero(euclid[r, c] == euclid[r, c].min())
        assert any(np.array_equal(out[r, c], tex[ir[k], ic[k]]) for k in nearest), (r, c)
    # Beyond the margin no texel keeps its garbage: the fill lies between the island colours.
    far = chess > n
    assert out[far].min() >= tex[island].min() and out[far].max() <= tex[island].max()


def two_charts(mirrored: bool):
    """Two triangles sharing the mesh edge (0, 1) in two UV charts: A = face (0, 1, 2) and
    B = face (1, 0, 3), whose UVs are a known similarity M of the unfolded twin (A's edge with
    a third point below it): rotated 90 degrees, scaled 1.25, moved right, and for
    ``mirrored`` reflected as well. So the point across the seam from UV z is M(z).
    Returns (faces, uvs, uv_faces, M)."""
    a0, a1, a2, k = (0.15, 0.30), (0.45, 0.30), (0.30, 0.55), (0.32, 0.08)

    def m(z: np.ndarray) -> np.ndarray:
        c = z[..., 0] + 1j * z[..., 1] - (0.3 + 0.3j)
        # Mirrored, B would reach back toward A: it goes further right.
        out = (0.95 + 0.45j + 1.25j * np.conj(c)) if mirrored else (0.70 + 0.45j + 1.25j * c)
        return np.stack([out.real, out.imag], axis=-1)

    unfolded = np.array([a0, a1, k])
    uvs = np.vstack([[a0, a1, a2], m(unfolded)])  # B's corners: v0, v1, v3
    faces = np.array([[0, 1, 2], [1, 0, 3]])
    uv_faces = np.array([[0, 1, 2], [4, 3, 5]])
    return faces, uvs, uv_faces, m


@pytest.mark.parametrize("mirrored", [False, True], ids=["same-orientation", "mirrored"])
def test_margin_beside_a_seam_holds_the_colour_across_it(mirrored):
    size, n = 64, 6
    faces, uvs, uv_faces, m = two_charts(mirrored)
    fill = TexelFill.build(t64(faces, torch.int64), t64(uvs), t64(uv_faces, torch.int64),
                           size, size, margin=n)  # fmt: skip
    points = centres_uv(size, size)

    def linear(uv):  # a texture linear in UV: bilinear sampling reproduces it exactly
        return np.stack([0.2 + 0.5 * uv[..., 0], 0.3 + 0.4 * uv[..., 1],
                         0.6 - 0.3 * uv[..., 0] + 0.2 * uv[..., 1]], axis=-1)  # fmt: skip

    inside_a = barycentrics_np(uvs[uv_faces[0]], points.reshape(-1, 2)).min(1).reshape(size, size)
    inside_b = barycentrics_np(uvs[uv_faces[1]], points.reshape(-1, 2)).min(1).reshape(size, size)
    rng = np.random.default_rng(2)
    tex = np.full((size, size, 3), 9.0)  # garbage outside the islands
    tex[inside_a >= 0] = rng.random(((inside_a >= 0).sum(), 3))  # A's colours do not matter
    tex[inside_b >= 0] = linear(points[inside_b >= 0])
    out = fill(t64(tex, torch.float32)).numpy()
    # The margin texels beside the seam: below A's edge (v < 0.3), over its span, nearer to it
    # than to A's other edges and within the margin, outside both triangles, and with their
    # corresponding point on B (B is one triangle here: past its other edges there is no
    # surface to continue, and the fill dilates A instead).
    u, v = points[..., 0], points[..., 1]
    depth = (0.30 - v) * size  # texels below the edge's line
    to_left = np.hypot(u - 0.15, v - 0.30) * size  # past the edge's ends, the nearest corner
    to_right = np.hypot(u - 0.45, v - 0.30) * size
    beside = (depth > 0) & (depth <= n) & (u > 0.15 + 1 / size) & (u < 0.45 - 1 / size)
    beside &= (inside_a < 0) & (inside_b < 0) & (depth < to_left) & (depth < to_right)
    on_b = barycentrics_np(uvs[uv_faces[1]], m(points).reshape(-1, 2)).min(1) >= 0
    beside &= on_b.reshape(size, size)
    assert beside.sum() > 50
    rows = np.flatnonzero(beside.reshape(-1))
    index = {t: i for i, t in enumerate(fill.target.tolist())}
    assert fill.across.numpy()[[index[t] for t in rows]].all()
    there = m(points[beside])  # the corresponding points in B
    expected = linear(there)
    # Where all four bilinear taps of the point lie on B, exactly (float32 rounding); where
    # some fall outside B (near its other edges), B's taps alone (renormalized), within the
    # colour one texel step of the linear texture changes by.
    x, y = there[:, 0] * size - 0.5, (1 - there[:, 1]) * size - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    tap_in_b = np.stack([inside_b[yy, xx] >= 0 for yy in (y0, y0 + 1) for xx in (x0, x0 + 1)], 1)
    full = tap_in_b.all(1)
    assert full.sum() > 20
    error = np.abs(out[beside] - expected).max(1)
    assert error[full].max() < 1e-5
    step = np.abs(np.array([[0.5, 0.0, -0.3], [0.0, 0.4, 0.2]])).sum(0).max() / size
    assert error.max() <= 1.5 * step


def test_fill_keeps_trusted_texels_and_replaces_every_other():
    mesh = uv_sphere(12, 8)
    size = 48
    fill = TexelFill.build(t64(mesh.faces, torch.int64), t64(mesh.uvs),
                           t64(mesh.uv_faces, torch.int64), size, size)  # fmt: skip
    island = fill.island.numpy()
    rng = np.random.default_rng(4)
    seen = rng.random((size, size)) < 0.5
    tex = np.where((island & seen)[..., None], rng.random((size, size, 4)), 5.0)
    out = fill(t64(tex, torch.float32), torch.tensor(seen)).numpy()
    trusted = island & seen
    assert np.array_equal(out[trusted], tex[trusted].astype(np.float32))
    assert out.max() <= 1.0  # no texel keeps the garbage 5.0
    # Trusting every texel keeps the whole island.
    out = fill(t64(tex, torch.float32)).numpy()
    assert np.array_equal(out[island], tex[island].astype(np.float32))


@pytest.mark.parametrize("device", device_params(include_cpu=False))
def test_the_fill_on_an_accelerator_matches_the_cpu(device):
    mesh = uv_sphere(12, 8)
    size = 64
    arrays = (t64(mesh.faces, torch.int64), t64(mesh.uvs), t64(mesh.uv_faces, torch.int64))
    rng = np.random.default_rng(7)
    tex = torch.tensor(rng.random((size, size, 4)), dtype=torch.float32)
    seen = torch.tensor(rng.random((size, size)) < 0.5)
    here = TexelFill.build(*arrays, size, size)
    there = TexelFill.build(*(a.to(device) for a in arrays), size, size)
    out = there(tex.to(device), seen.to(device)).cpu()
    if device == "mps":  # no float64 there: the set-up may decide a tie otherwise
        assert (out - here(tex, seen)).abs().mean() < 1e-3
        return
    # The same lookups (the set-up's decisions are comparisons in float64), so the same map
    # to rounding.
    assert torch.equal(there.island.cpu(), here.island)
    assert torch.equal(there.target.cpu(), here.target)
    assert torch.equal(there.source.cpu(), here.source)
    assert torch.allclose(out, here(tex, seen), atol=1e-6)


# --- the optimizer --------------------------------------------------------------------------


def test_result_maps_blur_then_fill_what_the_blur_drew_from_unseen_texels():
    config = small_config(texture_res=32)
    state = ObjectState.build(small_sphere(), config, torch.device("cpu"), np.random.default_rng(0))
    rng = np.random.default_rng(5)

    # Seen in 8 x 8 blocks, as views see patches: some blur footprints lie wholly inside.
    def blocks():
        return torch.tensor(np.kron(rng.random((4, 4)) < 0.6, np.ones((8, 8))) > 0)

    state.albedo_seen.copy_(blocks())
    state.normal_seen.copy_(blocks())
    with torch.no_grad():
        state.normal_map.copy_(torch.tensor(rng.uniform(-1, 1, (32, 32, 3)), dtype=torch.float32))
    albedo, normal_map = state.result_maps(config)
    raw_albedo, raw_normal = state.albedo.detach(), state.normal_map.detach()
    fill = TexelFill.build(state.faces, state.uvs, state.uv_faces, 32, 32)

    def trusted(seen):  # texels whose 5 x 5 blur read seen texels only
        out = seen.clone()
        padded = torch.nn.functional.pad(seen[None, None].float(), (2, 2, 2, 2), value=1.0)
        for dy in range(5):
            for dx in range(5):
                out &= padded[0, 0, dy : dy + 32, dx : dx + 32] > 0
        return out

    blurred = gaussian_blur(raw_albedo, 5, 3.0)
    assert torch.equal(albedo, fill(blurred, trusted(state.albedo_seen)))
    expected = fill((gaussian_blur(raw_normal, 5, 3.0) + 1) * 0.5, trusted(state.normal_seen))
    assert torch.equal(normal_map, expected)
    # Every texel a view sampled (its blur read seen texels only) is as the guidance saw it.
    keep = trusted(state.albedo_seen) & fill.island
    assert keep.any() and torch.equal(albedo[keep], blurred[keep])
    # What the renderer sees is still the blur of the raw parameters.
    assert torch.equal(state.render_maps(config)[0], gaussian_blur(raw_albedo, 5, 3.0))
    # A frozen object's maps come back as they are.
    painted = np.random.default_rng(6).random((8, 8, 4))
    frozen = small_sphere(albedo=painted, trainable=frozenset())
    state = ObjectState.build(frozen, config, torch.device("cpu"), np.random.default_rng(0))
    assert state.albedo_seen is None and state.normal_seen is None
    albedo, _ = state.result_maps(config)
    assert torch.equal(albedo, torch.tensor(painted, dtype=torch.float32))


def test_note_seen_marks_every_texel_any_gradient_reached():
    config = small_config(texture_res=16)
    state = ObjectState.build(small_sphere(), config, torch.device("cpu"), np.random.default_rng(0))
    for texel in ((3, 4), (10, 2)):
        state.albedo.grad = torch.zeros_like(state.albedo)
        state.albedo.grad[(*texel, 3)] = 1e-30  # alpha alone, and tiny, still counts
        state.note_seen()
    assert torch.nonzero(state.albedo_seen).tolist() == [[3, 4], [10, 2]]
    assert not state.normal_seen.any()  # no gradient on it yet: nothing marked


def start_loop(guidance, config, checkpoint_dir):
    """A run's loop resumed from ``checkpoint_dir`` (the optimizer's own start-up)."""
    scene = Scene([small_sphere()], "a lamp")
    return _Loop.start(scene, config, torch.device("cpu"), False, guidance, None,
                       checkpoint_dir, True)  # fmt: skip


def test_seen_masks_survive_a_checkpoint_resume_and_old_checkpoints_still_load(guidance, tmp_path):
    # Bilinear lookups into a 128^2 map reach about three quarters of it in four iterations.
    config = small_config(iterations=6, texture_res=128, texture_filter="linear")
    generate(
        Scene([small_sphere()], "a lamp"),
        config,
        guidance=guidance,
        on_progress=lambda progress: progress.iteration == 4,
        checkpoint_dir=tmp_path,
    )
    saved = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    albedo_seen, normal_seen = saved["seen"][0]
    assert albedo_seen.any() and not albedo_seen.all()
    state = start_loop(guidance, config, tmp_path).ctx.states[0]
    assert torch.equal(state.albedo_seen, albedo_seen)
    assert torch.equal(state.normal_seen, normal_seen)
    # A checkpoint from before the masks were kept: every texel counts as seen, so the fill
    # overwrites nothing inside the islands that the first run may have painted.
    del saved["seen"]
    save_checkpoint(tmp_path / CHECKPOINT_NAME, saved)
    loop = start_loop(guidance, config, tmp_path)
    state = loop.ctx.states[0]
    assert state.albedo_seen.all() and state.normal_seen.all()
    assert len(loop.params) == 3  # the masks are no parameters
    assert all(p.dtype.is_floating_point for g in loop.optimizer.param_groups for p in g["params"])


def padded_atlas(mesh, size: int, padding: int) -> tuple[np.ndarray, np.ndarray]:
    """(uvs, uv_faces) of an xatlas atlas of exactly size x size texels whose charts lie at
    least ``padding`` texels apart (one texel of the atlas is one of the map)."""
    atlas = xatlas.Atlas()
    atlas.add_mesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    options = xatlas.PackOptions()
    options.padding, options.resolution, options.texels_per_unit = padding, size, 40.0
    atlas.generate(pack_options=options)
    assert atlas.atlas_count == 1 and (atlas.width, atlas.height) == (size, size)
    vmapping, indices, uvs = atlas.get_mesh(0)
    assert np.array_equal(vmapping[indices], mesh.faces)  # the mesh's own faces, re-indexed
    return uvs.astype(np.float64), indices.astype(np.int64)


def seam_texels(faces, uvs, uv_faces, island):
    """The texels just outside an island at a seam, and the corresponding points across it.

    Independent of clipmesh.maps' lookups: seams from a dict of edges; for every texel outside
    the islands with an island texel among its 8 neighbours, the nearest UV boundary edge by
    brute force; where that is a seam edge (over its inner 90 %, away from corners), the
    point across is z -> b0 + (z - a0) (b1 - b0) / (a1 - a0) in complex numbers (the
    similarity taking this side's copy of the edge onto the twin's), with conj(z - a0) and
    conj(a1 - a0) where the two faces' UV triangles have opposite orientations (one chart
    mirrored).
    Returns (rows, cols, [N,2] UV across)."""
    h, w = island.shape
    e1, e2 = uvs[uv_faces[:, 1]] - uvs[uv_faces[:, 0]], uvs[uv_faces[:, 2]] - uvs[uv_faces[:, 0]]
    orientation = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    edges = {}
    for f, face in enumerate(faces):
        for k in range(3):
            edges.setdefault(frozenset((face[k], face[(k + 1) % 3])), []).append((f, k))
    boundary, seams = [], {}
    for halves in edges.values():
        for f, k in halves:
            v0, v1 = faces[f, k], faces[f, (k + 1) % 3]
            mine = uvs[[uv_faces[f, k], uv_faces[f, (k + 1) % 3]]]
            if len(halves) == 2:
                g = halves[1][0] if halves[0][0] == f else halves[0][0]
                theirs = uvs[[uv_faces[g, list(faces[g]).index(v)] for v in (v0, v1)]]
                if np.array_equal(mine, theirs):
                    continue
                seams[len(boundary)] = (theirs, orientation[f] != orientation[g])
            boundary.append(mine)
    boundary = np.array(boundary)
    padded = np.pad(island, 1)
    near = np.zeros_like(island)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
    rows, cols = np.nonzero(near & ~island)
    z = centres_uv(h, w)[rows, cols]
    a, b = boundary[None, :, 0], boundary[None, :, 1]
    scale = np.array([w, h])  # distances in texels
    ab, az = (b - a) * scale, (z[:, None] - a) * scale
    t = np.clip((az * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    nearest = np.linalg.norm(az - t[..., None] * ab, axis=-1).argmin(1)
    keep = [i for i, e in enumerate(nearest) if e in seams and 0.05 < t[i, e] < 0.95]
    across = []
    for i in keep:
        theirs, flipped = seams[nearest[i]]
        (za, zb), (wa, wb) = boundary[nearest[i]] @ [1, 1j], theirs @ [1, 1j]
        dz, edge = complex(*z[i]) - za, zb - za
        if flipped:
            dz, edge = dz.conjugate(), edge.conjugate()
        q = wa + dz * (wb - wa) / edge
        across.append([q.real, q.imag])
    return rows[keep], cols[keep], np.array(across)


def test_a_short_run_leaves_no_random_start_outside_the_islands_and_seams_agree(guidance):
    """The issue's end-to-end property. The start is the optimizer's random start
    (``initial_albedo``) outside the UV islands and, inside, a smooth colour of the 3D point
    (so that both sides of a seam start alike); the atlas leaves gutters wider than the
    margin plus the blur's reach, so what a seam texel shows comes from its own two charts."""
    mesh = uv_sphere(12, 8)
    size, lr, iterations = 256, 1e-3, 4
    uvs, uv_faces = padded_atlas(mesh, size, padding=8)
    e1, e2 = uvs[uv_faces[:, 1]] - uvs[uv_faces[:, 0]], uvs[uv_faces[:, 2]] - uvs[uv_faces[:, 0]]
    orientation = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert 0 < (orientation > 0).sum() < len(uv_faces)  # xatlas mirrors some charts
    face, bary = (t.numpy() for t in uv_coverage(t64(uvs), t64(uv_faces, torch.int64), size, size))
    island = face >= 0
    point = np.einsum("hwk,hwkc->hwc", bary, mesh.vertices[mesh.faces[face.clip(0)]])
    start = initial_albedo(size, np.random.default_rng(1), None)  # RGBA uniform noise
    start[island] = np.column_stack([0.85 + 0.1 * point[island], np.ones(island.sum())])
    obj = SceneObject("sphere", mesh.vertices, mesh.faces, uvs, uv_faces, albedo=start,
                      trainable=frozenset({"texture"}))  # fmt: skip
    config = small_config(iterations=iterations, lr=lr)
    albedo = generate(Scene([obj], "a red cube"), config, guidance=guidance).objects[0].albedo

    # Tolerances. Adam moves a texel by about lr a step (exactly lr on the first), each side
    # of a seam on its own: drift. The start's colour changes by at most `step` between
    # neighbouring texels of one island (~0.0026: 0.1 per unit over 40 texels a unit); the
    # blur is exact on a linear colour, and what the seam, the triangles' kinks, the
    # renormalized bilinear taps at the twin's edge and the similarity's approximation of the
    # 3D unfolding add stays within about 3 such steps.
    drift = iterations * lr
    labels = np.where(island, uv_islands(t64(uvs), t64(uv_faces, torch.int64)).numpy()[face], -1)
    step = max(
        np.abs(start[:, 1:, :3] - start[:, :-1, :3])[(labels[:, 1:] == labels[:, :-1])
                                                     & island[:, 1:]].max(),
        np.abs(start[1:, :, :3] - start[:-1, :, :3])[(labels[1:] == labels[:-1])
                                                     & island[1:]].max(),
    )  # fmt: skip
    assert step < 0.004

    # No texel outside the islands holds the random start: every one is made from the
    # islands' texels alone. Scramble the outside of the result and fill again, trusting its
    # island texels: the outside comes back bit for bit.
    fill = TexelFill.build(t64(mesh.faces, torch.int64), t64(uvs), t64(uv_faces, torch.int64),
                           size, size)  # fmt: skip
    scrambled = torch.tensor(albedo, dtype=torch.float32)
    scrambled[torch.tensor(~island)] = torch.rand(int((~island).sum()), 4)
    refilled = fill(scrambled).numpy()
    assert np.array_equal(refilled[~island], albedo[~island].astype(np.float32))
    assert np.abs(albedo[~island] - start[~island]).mean() > 0.1

    # Across every seam, the texel just outside one chart shows what the other chart holds at
    # the corresponding point.
    rows, cols, across = seam_texels(mesh.faces, uvs, uv_faces, island)
    assert len(rows) > 500
    # To within the filter's blur: the margin texel is a blend of the twin chart's own
    # texels there, the bilinear sample of the result also reads the twin's margin (a copy
    # of this side), so the two differ by at most the spread of the sample's footprint, where
    # the colour is smooth by at most the start's steps and the drift. The result's texels
    # are blurred from the start as the guidance saw it, so edge texels within the blur's
    # reach of the outside carry some of its noise: the spread bounds what that adds.
    error = np.abs(albedo[rows, cols, :3] - bilinear_np(albedo, across)[:, :3])
    spread = footprint_spread(albedo, across)[:, :3]
    strict = 3 * step + 2 * drift
    print(f"{len(rows)} seam texels: error median {np.median(error):.2e}, max {error.max():.3f}, "
          f"above {strict:.3f}: {np.mean(error.max(1) > strict):.1%}")  # fmt: skip
    assert np.all(error <= spread + 3 * step + 2 * drift)
    assert np.median(error) <= 3 * step + 2 * drift
