"""The optimizer end to end with a tiny CLIP made in-process (random weights, no download)."""

import contextlib
import itertools
import logging
import math

import numpy as np
import pytest
import torch
from devices import device_params
from meshes import chamfer
from small_runs import small_config, small_sphere
from tiny_clip import make_tiny_guidance

from clipmesh.geometry import grid, uv_sphere
from clipmesh.maps import island_mask
from clipmesh.optim import Config
from clipmesh.optim import loop as loop_module
from clipmesh.optim.loop import NumericalError, OutOfMemory, generate
from clipmesh.optim.losses import laplacian_weight
from clipmesh.optim.preview import render_result
from clipmesh.optim.state import ObjectState
from clipmesh.render import (
    Cameras,
    RenderMesh,
    light_directions,
    look_at,
    perspective,
    random_backgrounds,
    render,
    sample_cameras,
)
from clipmesh.render.augment import gaussian_blur
from clipmesh.render.camera import orbit_eye
from clipmesh.scene import TRAINABLE, Scene, SceneObject, template_sphere


def textured_plane() -> SceneObject:
    plane = grid(2, 2, size=3.0)
    albedo = np.random.default_rng(5).random((8, 8, 4))
    albedo[..., 3] = 1.0
    transform = np.eye(4)
    transform[2, 3] = -1.2  # below the sphere
    return SceneObject(
        "plane",
        plane.vertices,
        plane.faces,
        plane.uvs,
        plane.uv_faces,
        albedo=albedo,
        transform=transform,
        trainable=frozenset(),
    )


@pytest.mark.parametrize(
    "trainable",
    [frozenset(c) for n in (1, 2, 3) for c in itertools.combinations(sorted(TRAINABLE), n)],
    ids=lambda t: "+".join(sorted(t)),
)
def test_every_trainable_combination_runs_and_moves_only_its_parts(guidance, trainable):
    start = small_sphere(trainable=trainable)
    before = generate(
        Scene([start], "a red cube"), small_config(iterations=0), guidance=guidance
    ).objects[0]
    result = generate(
        Scene([small_sphere(trainable=trainable)], "a red cube"), small_config(), guidance=guidance
    )
    after = result.objects[0]
    assert len(result.losses) == 4 and all(math.isfinite(x) for x in result.losses)
    for part, field in (
        ("vertices", "control_vertices"),
        ("texture", "albedo"),
        ("normal_map", "normal_map"),
    ):
        same = np.array_equal(getattr(before, field), getattr(after, field))
        assert same != (part in trainable), f"{field} {'moved' if same else 'frozen'} wrongly"
    assert 0.0 <= after.albedo.min() and after.albedo.max() <= 1.0


def test_results_carry_the_maps_as_rendered(guidance):
    """The result's maps are the blurred ones the guidance saw (the paper's kernel 5, sigma
    3), not the raw parameters with their random start's texel noise. Before any iteration
    no texel was seen and none inside the islands is filled: wherever the blur reads only
    island texels, the result is the blurred start (nearer the islands' edges it reads the
    bake margin, tests/test_maps.py)."""
    config = small_config(iterations=0)
    result = generate(Scene([small_sphere()], "a red cube"), config, guidance=guidance).objects[0]
    # The same start, built as generate builds it from the run's seed.
    state = ObjectState.build(small_sphere(), config, torch.device("cpu"), np.random.default_rng(0))
    raw = state.albedo.detach().numpy()
    blurred = gaussian_blur(state.albedo.detach(), 5, 3.0).numpy()
    island = island_mask(state.uvs, state.uv_faces, *raw.shape[:2]).numpy()
    # Texels whose 5 x 5 blur footprint lies inside the islands (the map's edge reflects).
    padded = np.pad(island, 2, mode="reflect")
    inner = np.ones_like(island)
    for dy, dx in itertools.product(range(5), range(5)):
        inner &= padded[dy : dy + island.shape[0], dx : dx + island.shape[1]]
    assert inner.sum() > island.size // 2
    assert np.allclose(result.albedo[inner], blurred[inner], atol=1e-6)
    assert not np.allclose(result.albedo, raw, atol=1e-2)
    assert result.albedo[..., :3].std() < 0.5 * raw[..., :3].std()  # the noise is smoothed


def test_two_objects_with_a_frozen_textured_plane(guidance):
    plane = textured_plane()
    result = generate(
        Scene([small_sphere(), plane], "a ball on a table"), small_config(), guidance=guidance
    )
    sphere_out, plane_out = result.objects
    # The frozen plane comes back as the user gave it, bit for bit.
    assert np.array_equal(plane_out.control_vertices, plane.vertices)
    assert np.array_equal(plane_out.vertices, plane.vertices)
    assert np.array_equal(plane_out.albedo, plane.albedo)
    assert not np.array_equal(
        sphere_out.control_vertices, small_sphere().vertices.astype(np.float32)
    )


def test_same_seed_same_result_and_another_seed_differs(guidance):
    runs = [
        generate(Scene([small_sphere()], "a chair"), small_config(seed=s), guidance=guidance)
        for s in (3, 3, 4)
    ]
    assert runs[0].losses == runs[1].losses
    assert np.array_equal(runs[0].objects[0].vertices, runs[1].objects[0].vertices)
    assert runs[0].losses != runs[2].losses


def test_the_nan_fill_of_new_tensors_is_off_for_a_run_and_changes_no_bit(guidance, monkeypatch):
    # A deterministic run leaves torch's NaN fill of every new tensor off and restores it.
    # No kernel of a run reads memory it has not written, so the same run with the fill on
    # gives the same bits (a read of unwritten memory would read NaN there).
    during = []

    def note(progress) -> None:
        during.append(torch.utils.deterministic.fill_uninitialized_memory)

    def run():
        return generate(
            Scene([small_sphere()], "a chair"), small_config(), guidance=guidance, on_progress=note
        )

    fast = run()
    assert during and not any(during)
    assert torch.utils.deterministic.fill_uninitialized_memory
    deterministic = loop_module._deterministic

    @contextlib.contextmanager
    def filling(enabled, device):
        with deterministic(enabled, device):
            torch.utils.deterministic.fill_uninitialized_memory = True
            yield

    monkeypatch.setattr(loop_module, "_deterministic", filling)
    filled = run()
    assert all(during[len(during) // 2 :])
    assert fast.losses == filled.losses
    for field in ("control_vertices", "albedo", "normal_map"):
        assert np.array_equal(getattr(fast.objects[0], field), getattr(filled.objects[0], field))


@pytest.mark.parametrize("device", device_params())
def test_resume_from_a_checkpoint_equals_the_uninterrupted_run(guidance, tmp_path, device):
    # The checkpoint holds the CPU generator (cameras, lights, backgrounds and, off the CPU,
    # the seeds of the device's noise): a resumed run replays the draws. On the CPU the result
    # is bit-identical; off it the renderer's atomic sums are not reproducible bit for bit, so
    # the losses agree closely.
    if device != "cpu":
        guidance = make_tiny_guidance(seed=0, device=device)
    config = small_config(iterations=6, device=device)
    whole = generate(Scene([small_sphere()], "a lamp"), config, guidance=guidance)
    part = generate(
        Scene([small_sphere()], "a lamp"),
        config,
        guidance=guidance,
        on_progress=lambda progress: progress.iteration == 4,
        checkpoint_dir=tmp_path,
    )
    assert part.stopped and part.iterations == 4
    resumed = generate(
        Scene([small_sphere()], "a lamp"),
        config,
        guidance=guidance,
        checkpoint_dir=tmp_path,
        resume=True,
    )
    assert resumed.iterations == 6 and resumed.losses[:4] == part.losses
    if device != "cpu":
        assert np.allclose(resumed.losses, whole.losses, rtol=1e-2)
        assert np.isfinite(resumed.objects[0].vertices).all()
        return
    assert resumed.losses == whole.losses
    for a, b in zip(resumed.objects, whole.objects, strict=True):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.albedo, b.albedo)


class FlakyGuidance:
    """Wraps guidance; its loss is NaN on the calls listed."""

    def __init__(self, inner, bad_calls):
        self.inner, self.bad_calls, self.calls = inner, set(bad_calls), 0
        self.input_sizes = inner.input_sizes

    def __getattr__(self, name):  # embedding the targets: the inner guidance's
        return getattr(self.inner, name)

    def loss(self, images, prompts=None, **targets):
        self.calls += 1
        value = self.inner.loss(images, prompts, **targets)
        return value * float("nan") if self.calls in self.bad_calls else value


def test_a_non_finite_loss_restores_and_is_reported(guidance, caplog):
    caplog.set_level(logging.WARNING)
    result = generate(
        Scene([small_sphere()], "a vase"), small_config(), guidance=FlakyGuidance(guidance, {3})
    )
    assert result.iterations == 4 and all(math.isfinite(x) for x in result.losses)
    assert any("restored the last good state" in r.getMessage() for r in caplog.records)
    assert np.isfinite(result.objects[0].vertices).all()


class ExhaustedGuidance:
    """Wraps guidance; its loss raises ``error`` from call ``at`` on."""

    def __init__(self, inner, at, error):
        self.inner, self.at, self.error, self.calls = inner, at, error, 0
        self.input_sizes = inner.input_sizes

    def __getattr__(self, name):  # embedding the targets: the inner guidance's
        return getattr(self.inner, name)

    def loss(self, images, prompts=None, **targets):
        self.calls += 1
        if self.calls >= self.at:
            raise self.error
        return self.inner.loss(images, prompts, **targets)


@pytest.mark.parametrize(
    "error",
    [
        torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"),
        RuntimeError("MPS backend out of memory (MPS allocated: 17.5 GB)"),
        RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 1 GB"),
        MemoryError(),
    ],
    ids=["cuda", "mps", "cpu", "numpy"],
)
def test_out_of_memory_stops_with_the_last_good_state_and_what_to_lower(guidance, error):
    config = small_config(iterations=6)
    whole = generate(Scene([small_sphere()], "a vase"), config, guidance=guidance)
    with pytest.raises(OutOfMemory) as caught:
        generate(
            Scene([small_sphere()], "a vase"),
            config,
            guidance=ExhaustedGuidance(guidance, 4, error),
        )
    message = str(caught.value)
    assert message.startswith("out of memory on cpu rendering 2 views of 32x32 px")
    assert "lower Views (batch)" in message
    # Iteration 4 failed: the state is the last one reported (iteration 2), not a partial step.
    result = caught.value.result
    assert result.stopped and result.iterations == 2 and result.losses == whole.losses[:2]
    stopped = generate(
        Scene([small_sphere()], "a vase"),
        config,
        guidance=guidance,
        on_progress=lambda progress: progress.iteration == 2,
    )
    assert np.array_equal(result.objects[0].vertices, stopped.objects[0].vertices)


def test_other_errors_pass_through_unchanged(guidance):
    with pytest.raises(RuntimeError, match=r"^a bug$"):
        generate(
            Scene([small_sphere()], "a vase"),
            small_config(),
            guidance=ExhaustedGuidance(guidance, 2, RuntimeError("a bug")),
        )


def test_a_step_taken_again_after_a_non_finite_one_decays_the_laplacian_once(guidance, monkeypatch):
    """The Laplacian weight of every iteration is the schedule's, whatever was undone: the
    step taken again after a non-finite one uses that iteration's weight, and the run ends at
    the weight of its last iteration (one decay per iteration, as the reference's loop)."""
    weights = []
    losses = loop_module._losses

    def recording(ctx, mesh, it, laplacian):
        weights.append((it, laplacian))
        return losses(ctx, mesh, it, laplacian)

    monkeypatch.setattr(loop_module, "_losses", recording)
    config = small_config(laplacian_decay=0.05)
    result = generate(
        Scene([small_sphere()], "a vase"), config, guidance=FlakyGuidance(guidance, {3})
    )
    expected, weight = [], config.laplacian_start
    for it in range(result.iterations):
        weight = laplacian_weight(weight, it, config.laplacian_min, config.laplacian_decay)
        expected.append(weight)
    # One attempt per iteration but the one undone, which is tried twice at the same weight.
    assert len(weights) == result.iterations + 1
    assert [w for it, w in weights] == [expected[it] for it, _ in weights]


def test_three_non_finite_steps_in_a_row_stop_with_the_last_good_state(guidance):
    with pytest.raises(NumericalError, match="numerically unstable") as caught:
        generate(
            Scene([small_sphere()], "a vase"),
            small_config(),
            guidance=FlakyGuidance(guidance, {3, 4, 5}),
        )
    partial = caught.value.result
    assert partial.iterations == 2 and np.isfinite(partial.objects[0].vertices).all()


def _mesh(vertices, normals, mesh, albedo) -> RenderMesh:
    return RenderMesh(
        torch.tensor(vertices, dtype=torch.float32),
        torch.tensor(normals, dtype=torch.float32),
        torch.from_numpy(mesh.faces),
        torch.from_numpy(mesh.uvs).float(),
        torch.from_numpy(mesh.uv_faces),
        albedo,
    )


def _centred(guidance, probe: torch.Tensor):
    """A random model's embeddings share one dominant direction (cosines near 1 between any
    two images). Subtracting its mean over typical renders from the final LayerNorm's bias
    leaves an embedding that depends on the image: a usable stand-in for a trained CLIP."""
    for member in guidance.members:
        pooled: list[torch.Tensor] = []
        norm = member.model.visual.ln_post
        hook = norm.register_forward_hook(
            lambda module, args, out, pooled=pooled: pooled.append(out[:, 0])
        )
        with torch.no_grad():
            guidance.encode_images(probe)
            hook.remove()
            norm.bias -= pooled[-1].mean(0)
    return guidance


@pytest.mark.slow
def test_optimization_moves_toward_its_objective():
    """The text target replaced by the tiny model's embedding of renders of a known target (a
    red ellipsoid): from the red template sphere, optimizing its shape lowers the loss on fixed
    views and brings the shape closer to the target."""
    sphere = uv_sphere(24, 16)
    stretch = np.array([1.5, 0.7, 0.7])
    target_vertices = sphere.vertices * stretch
    red = np.zeros((16, 16, 4))
    red[..., 0], red[..., 3] = 0.9, 1.0
    target = _mesh(target_vertices, sphere.vertices / stretch, sphere, torch.tensor(red).float())
    template = template_sphere()
    start = SceneObject(
        "sphere",
        template.vertices,
        template.faces,
        template.uvs,
        template.uv_faces,
        albedo=red,
        trainable=frozenset({"vertices"}),
    )
    scene = Scene([start], "a red ellipsoid")
    res, close = 48, dict(distance=(2.5, 3.5), fov=(40.0, 50.0))

    generator = torch.Generator().manual_seed(1)
    probe_cameras = sample_cameras(16, generator=generator, **close)
    probe_mesh = _mesh(template.vertices, template.vertices, template, torch.rand(16, 16, 4))
    with torch.no_grad():
        probe = torch.cat(
            [
                render(
                    m,
                    probe_cameras,
                    res,
                    random_backgrounds(16, res, res, generator),
                    light_pos=light_directions(probe_cameras, generator),
                ).image
                for m in (target, probe_mesh)
            ]
        )
    guidance = _centred(make_tiny_guidance(seed=0), probe)

    views = 8
    eye = orbit_eye(
        torch.zeros(3),
        torch.full((views,), 3.0),
        torch.arange(views) * 45.0,
        torch.full((views,), 15.0),
    )
    cameras = Cameras(
        look_at(eye, torch.zeros(3)),
        perspective(torch.full((views,), 45.0)),
        eye,
        torch.full((views,), 45.0),
    )
    white = torch.ones(1, res, res, 3)
    with torch.no_grad():
        embedding = [
            e.mean(0)
            for e in guidance.encode_images(
                render(target, cameras, res, white, light_pos=eye).image
            )
        ]

    config = Config(
        iterations=80,
        batch=8,
        render_res=res,
        texture_res=16,
        device="cpu",
        clip_weight=0.0,
        prior_weight=1.0,
        laplacian_start=2.0,
        lr=0.01,
        progress_every=80,
        checkpoint_every=0,
        distance=close["distance"],
        fov_deg=close["fov"],
        reposition_limit=0.04,  # about 0.1 of the image at these distances
        backgrounds=False,
        untextured_until=0.0,
        seed=2,
    )
    result = generate(scene, config, guidance=guidance, prior=lambda prompt: embedding)

    def fixed_view_loss(objects) -> float:
        with torch.no_grad():
            images = render_result(scene, objects, cameras, res)
            return guidance.loss(images, targets=embedding).item()

    initial = generate(
        scene, config.replace(iterations=0), guidance=guidance, prior=lambda prompt: embedding
    ).objects
    loss_before, loss_after = fixed_view_loss(initial), fixed_view_loss(result.objects)
    chamfer_before = chamfer(template.vertices, target_vertices)
    chamfer_after = chamfer(result.objects[0].control_vertices, target_vertices)
    print(
        f"fixed-view loss {loss_before:.4f} -> {loss_after:.4f}, "
        f"chamfer {chamfer_before:.4f} -> {chamfer_after:.4f}"
    )
    assert loss_after < loss_before
    assert chamfer_after < 0.95 * chamfer_before


@pytest.mark.parametrize("switch", ["limit_surface", "backgrounds", "reposition", "high_res"])
def test_each_ablation_switch_runs(guidance, switch):
    result = generate(
        Scene([small_sphere()], "a cup"), small_config(**{switch: False}), guidance=guidance
    )
    assert all(math.isfinite(x) for x in result.losses)
    if switch == "limit_surface":  # the control mesh itself is rendered
        assert np.allclose(result.objects[0].vertices, result.objects[0].control_vertices)


def test_per_object_prompt_adds_views_scored_against_it_and_atlas_without_uvs(guidance):
    plain = uv_sphere(10, 6)
    no_uvs = SceneObject(
        "blob",
        plain.vertices * 0.5,
        plain.faces,
        prompt="a small blue ball",
        transform=np.diag([1.0, 1.0, 1.0, 1.0]),
    )
    seen = []
    generate(
        Scene([small_sphere(), no_uvs], "two balls"),
        small_config(),
        guidance=guidance,
        on_progress=lambda progress: seen.append(set(progress.parts)),
    )
    assert seen and all({"clip", "clip:blob", "laplacian"} <= parts for parts in seen)


def test_iteration_benchmark_reports_its_ratio():
    from tiny_clip import TINY_MODEL_NAME, register_tiny_config

    from clipmesh.bench import iteration

    register_tiny_config()
    report = iteration.run("draft", iterations=4, model=TINY_MODEL_NAME, device="cpu")
    assert {"preset", "device", "iteration_ms", "clip_ms", "overhead_ratio"} <= report.keys()
    assert report["iteration_ms"] > 0 and report["clip_ms"] > 0
    # One ratio per steady iteration (the first is the warm-up), each over the CLIP step timed
    # after it; the reported ratio is their median.
    ratios = report["overhead_ratios"]
    assert len(ratios) == 3 and all(r > 0 for r in ratios)
    assert report["overhead_ratio"] == pytest.approx(sorted(ratios)[1], abs=1e-3)


def test_stray_vertices_far_from_the_faces_neither_frame_nor_break_the_run(guidance):
    """Loose vertices (in no face) far from a tetrahedron: the unit frame and the cameras come
    from the faces' vertices (the tetrahedron fills the views as it would alone), the run
    renders and finishes, and the loose vertices come back exactly where they were, also
    for an object with views of its own."""
    faces = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    tetrahedron = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    loose = np.array([[5.0, 5, 5], [6, 6, 6]])
    alone = Scene([SceneObject("tet", tetrahedron, faces)], "a tetrahedron")
    obj = SceneObject("tet", np.vstack([tetrahedron, loose]), faces, prompt="a pyramid")
    scene = Scene([obj], "a tetrahedron")
    for got, want in zip(scene.bounding_sphere(), alone.bounding_sphere(), strict=True):
        np.testing.assert_array_equal(got, want)
    config = small_config(render_res=64, iterations=3)
    state = ObjectState.build(obj, config, torch.device("cpu"), np.random.default_rng(0))
    assert (
        state.frame_scale
        == ObjectState.build(
            alone.objects[0], config, torch.device("cpu"), np.random.default_rng(0)
        ).frame_scale
    )
    seen = []
    result = generate(scene, config, guidance=guidance, on_progress=seen.append).objects[0]
    assert [p.iteration for p in seen][-1] == 3
    np.testing.assert_array_equal(result.control_vertices[4:], loose)
    assert not np.array_equal(result.control_vertices[:4], tetrahedron)  # the faces moved
