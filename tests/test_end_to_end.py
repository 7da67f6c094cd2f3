"""End to end: does a prompt really become that object? (issue 7)

From the paper's template sphere, ``generate`` runs with the shipped ``offline-shapes`` model
guiding, for a few shape-and-colour prompts. Two independent judges then look at the results:

- the other shipped model, ``offline-shapes-eval`` (trained from another seed, as the paper
  evaluates with models other than the generator), ranks all 54 shape x colour captions on
  renders from the held-out pose of the evaluation (``clipmesh.eval.score.held_out_views``:
  45 degrees elevation, eight azimuths), brought to 3 radii so that the object fills its
  64-pixel input as it does a real CLIP's 224 pixels at the paper's 10;
- geometry: the chamfer distance from the generated surface to each primitive of the
  vocabulary (``clipmesh.geometry.primitives``), after normalising position and scale, at
  the best turn about the vertical axis (a cube may come out rotated).

Both must pick the prompt's own answer for most prompts. The runs are a small version of the
draft preset sized for the shipped models: 64-pixel renders (their input size), views framed
closer than the paper's 5-12 radii (which would leave the object a few pixels wide at 64),
a learning rate that starts higher and falls tenfold, so that a few hundred iterations reach
what thousands do at the paper's rate, with a stronger Laplacian to keep those larger steps
smooth, and grey views all along for the shape. The sphere's vertices and texture are
optimized, not its normal map: at this rate on a 64-texel map the normal map turns into
shading noise within a few hundred iterations (tangent-plane normals), which the guide
accepts and the judge reads as holes. About five CPU minutes on two cores.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from meshes import chamfer, sample_surface
from offline_trainer import load_trainer

from clipmesh.eval.score import held_out_views
from clipmesh.guidance import ClipGuidance, ModelSpec
from clipmesh.optim import generate, preset
from clipmesh.optim.preview import render_result
from clipmesh.scene import Scene, template_sphere

pytestmark = pytest.mark.slow

#: The shipped models' vocabulary: shape -> primitive, colours, "a red cube" captions.
VOCABULARY = load_trainer()
CAPTIONS = [VOCABULARY.caption(shape, colour) for shape, colour in VOCABULARY.classes()]
#: prompt -> its shape.
PROMPTS = {
    "a red cube": "cube",
    "a blue cylinder": "cylinder",
    "a yellow cone": "cone",
    "a green pyramid": "pyramid",
    "a purple cube": "cube",
    "a red cylinder": "cylinder",
    "a blue pyramid": "pyramid",
}
ITERATIONS = 600
CONFIG = dict(
    iterations=ITERATIONS,
    batch=8,
    render_res=64,
    texture_res=64,
    lr=0.04,
    lr_decay=1.0 / ITERATIONS,  # lr * 10^(-it / iterations): tenfold lower at the end
    laplacian_start=100.0,  # smooth, large-scale moves at this rate, not creases
    untextured_until=1.0,  # half of every batch grey all along: shape signal throughout
    distance=(3.0, 6.0),
    fov_deg=(30.0, 60.0),
    clip_models=(("offline-shapes", None),),
    device="cpu",
    progress_every=100,
    checkpoint_every=0,
)
JUDGE_DISTANCE = 3.0  # held-out camera distance, in radii of the object's bounding sphere
AZIMUTHS = 8  # as `python -m clipmesh.eval score` does
SURFACE_POINTS = 2000
TURNS_DEG = np.arange(0.0, 90.0, 10.0)  # about the vertical axis; the shapes repeat every 90


@pytest.fixture(scope="module")
def results():
    """prompt -> (scene, the generated object's result), one run per prompt."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(2)
    # Without it, two threads' float sums in another order change a run's shape in a few
    # dozen iterations (the optimization is chaotic): the verdict would vary from run to run.
    torch.use_deterministic_algorithms(True)
    out = {}
    try:
        for seed, prompt in enumerate(PROMPTS):
            sphere = template_sphere()
            sphere.trainable = frozenset({"vertices", "texture"})
            scene = Scene([sphere], prompt)
            out[prompt] = (scene, generate(scene, preset("draft", **CONFIG, seed=seed)).objects[0])
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)
    return out


def _held_out_renders(scene, obj) -> torch.Tensor:
    """[AZIMUTHS,64,64,3] renders of the result from the held-out pose."""
    low, high = obj.vertices.min(0), obj.vertices.max(0)
    centre = (low + high) / 2
    radius = float(np.linalg.norm(obj.vertices - centre, axis=1).max())
    cameras = held_out_views(centre, radius, AZIMUTHS, distance=JUDGE_DISTANCE)
    return render_result(scene, [obj], cameras, res=64)


def test_the_evaluating_model_ranks_the_prompt_first(results):
    judge = ClipGuidance([ModelSpec("offline-shapes-eval", None)], device="cpu")
    with torch.no_grad():
        text = judge.encode_text(CAPTIONS)[0]  # [C,D], unit length
    picked = {}
    for prompt, (scene, obj) in results.items():
        with torch.no_grad():
            images = judge.encode_images(_held_out_renders(scene, obj))[0]  # [A,D]
        picked[prompt] = CAPTIONS[int((images @ text.T).mean(0).argmax())]
    right = sum(picked[p] == p for p in PROMPTS)
    print(f"evaluating model: {right}/{len(PROMPTS)} right: {picked}")
    assert right > len(PROMPTS) / 2, picked


def _normalised(points: torch.Tensor) -> torch.Tensor:
    """Centred on the bounding box, scaled to unit bounding-sphere radius."""
    low, high = points.min(0).values, points.max(0).values
    points = points - (low + high) / 2
    return points / points.norm(dim=1).max()


def _turned(points: torch.Tensor, degrees: float) -> torch.Tensor:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=points.dtype)
    return points @ rotation.T


def _chamfer_to_primitives(points: torch.Tensor) -> dict[str, float]:
    """Chamfer distance from [N,3] surface points to each primitive, normalised, at the best
    turn about the vertical axis."""
    turns = [_normalised(_turned(points, t)) for t in TURNS_DEG]
    return {shape: min(chamfer(t, ref) for t in turns) for shape, ref in _references().items()}


@functools.cache
def _references() -> dict[str, torch.Tensor]:
    """shape -> [SURFACE_POINTS,3] normalised points on its primitive."""
    out = {}
    for shape, make in VOCABULARY.SHAPES.items():
        mesh = make()
        out[shape] = _normalised(sample_surface(mesh.vertices, mesh.faces, SURFACE_POINTS))
    return out


def test_shapes_are_closest_to_their_own_primitive(results):
    closest = {}
    for prompt, (_, obj) in results.items():
        distance = _chamfer_to_primitives(sample_surface(obj.vertices, obj.faces, SURFACE_POINTS))
        closest[prompt] = min(distance, key=distance.get)
    right = sum(closest[p] == shape for p, shape in PROMPTS.items())
    print(f"chamfer: {right}/{len(PROMPTS)} right: {closest}")
    assert right > len(PROMPTS) / 2, closest


@pytest.mark.parametrize("shape", sorted(VOCABULARY.SHAPES))
def test_the_chamfer_judge_knows_each_primitive(shape):
    """The geometric judge itself: a noisy, stretched, turned copy of each primitive is still
    closest to its own."""
    mesh = VOCABULARY.SHAPES[shape]()
    rng = np.random.default_rng(0)
    vertices = mesh.vertices * [1.05, 0.95, 1.05] + 0.02 * rng.standard_normal(mesh.vertices.shape)
    points = _turned(sample_surface(vertices, mesh.faces, SURFACE_POINTS, seed=1), 33.0)
    distance = _chamfer_to_primitives(points)
    assert min(distance, key=distance.get) == shape, distance
