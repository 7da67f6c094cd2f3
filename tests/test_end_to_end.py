"""End to end: does a prompt really become that object? (issue 7)

From the paper's template sphere, ``generate`` runs with the shipped ``offline-shapes`` model
guiding, for a few shape-and-colour prompts, with the end-to-end settings of
``clipmesh.eval.judges`` (``END_TO_END_SETTINGS``: a small draft preset sized for the shipped
models, its reasons in that module's doc), one torch thread and deterministic algorithms, in
two fresh processes at once (``end_to_end_runs``).
Two independent judges of that module then look at the results:

- ``CaptionJudge``: the other shipped model, ``offline-shapes-eval``, ranks all 54
  shape x colour captions on renders from the held-out pose of the evaluation (45 degrees
  elevation, eight azimuths) at 3 radii;
- ``shape_distances``: the chamfer distance from the generated surface to each primitive of
  the vocabulary, after normalising position and scale, at the best turn about the vertical
  axis.

Both must pick the prompt's own answer for most prompts: one prompt of each of four shapes
and a second cube in another colour. About 7 CPU minutes, four on two idle cores.
``python -m clipmesh.bench quality`` runs the same generation and judges on twelve other
prompts and counts.
"""

from __future__ import annotations

import numpy as np
import pytest

from clipmesh.eval.judges import (
    SURFACE_POINTS,
    CaptionJudge,
    chamfer_to_primitives,
    end_to_end_runs,
    sample_surface,
    shape_distances,
    turned,
)
from clipmesh.guidance.shipped import SHAPES

pytestmark = pytest.mark.slow

#: prompt -> its shape.
PROMPTS = {
    "a red cube": "cube",
    "a blue cylinder": "cylinder",
    "a yellow cone": "cone",
    "a green pyramid": "pyramid",
    "a purple cube": "cube",
}


@pytest.fixture(scope="module")
def results():
    """prompt -> (scene, the generated object's result), one run per prompt (seed: its place
    in PROMPTS), two runs at a time."""
    return dict(zip(PROMPTS, end_to_end_runs(list(PROMPTS), processes=2), strict=True))


@pytest.mark.slow(seconds=400)  # builds `results`: five runs of 80 CPU seconds
def test_the_evaluating_model_ranks_the_prompt_first(results):
    judge = CaptionJudge()
    picked = {prompt: judge.pick(scene, obj) for prompt, (scene, obj) in results.items()}
    right = sum(picked[p] == p for p in PROMPTS)
    print(f"evaluating model: {right}/{len(PROMPTS)} right: {picked}")
    assert right > len(PROMPTS) / 2, picked


def test_shapes_are_closest_to_their_own_primitive(results):
    closest = {}
    for prompt, (_, obj) in results.items():
        distance = shape_distances(obj)
        closest[prompt] = min(distance, key=distance.get)
    right = sum(closest[p] == shape for p, shape in PROMPTS.items())
    print(f"chamfer: {right}/{len(PROMPTS)} right: {closest}")
    assert right > len(PROMPTS) / 2, closest


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_the_chamfer_judge_knows_each_primitive(shape):
    """The geometric judge itself: a noisy, stretched, turned copy of each primitive is still
    closest to its own."""
    mesh = SHAPES[shape]()
    rng = np.random.default_rng(0)
    vertices = mesh.vertices * [1.05, 0.95, 1.05] + 0.02 * rng.standard_normal(mesh.vertices.shape)
    points = turned(sample_surface(vertices, mesh.faces, SURFACE_POINTS, seed=1), 33.0)
    distance = chamfer_to_primitives(points)
    assert min(distance, key=distance.get) == shape, distance
