"""Beyond text, end to end: runs guided by a reference image, or pushed from a
negative, with the shipped offline model, judged as the text runs are (clipmesh.eval.judges).

- An image of a primitive, rendered by our renderer in a shape and colour no text names (the
  run has no prompt at all), pulls the template sphere toward that primitive: the chamfer
  judge finds the result closer to it than the template started.
- "a red cube" with the negative "red" ends less red than the same run, same seed, without it:
  a texture-only run on the cube primitive, so that the colour is all that can change.

Each run is the end-to-end settings at fewer iterations: about 30 CPU seconds for the image
run, 10 for each texture run.
"""

from __future__ import annotations

import numpy as np
import pytest

from clipmesh.eval.judges import (
    end_to_end_mode,
    end_to_end_run,
    end_to_end_settings,
    primitive_image,
    shape_distances,
)
from clipmesh.guidance.shipped import SHAPES
from clipmesh.optim import generate, preset
from clipmesh.scene import Scene, SceneObject, template_sphere
from clipmesh.targets import Target

pytestmark = pytest.mark.slow(seconds=35)  # each test

#: Iterations of the image run: enough for the shape to leave the sphere. At 200 its chamfer
#: distance to the cone falls to 0.28 of the template's (0.24 at 300) against the 0.5 asserted,
#: and it lies nearer the cone than the sphere (0.21 against 0.62).
ITERATIONS = 200


def redness(albedo: np.ndarray) -> float:
    """Mean over the texels of how far red stands above the larger of green and blue."""
    return float((albedo[..., 0] - np.maximum(albedo[..., 1], albedo[..., 2])).mean())


def test_an_image_alone_pulls_the_template_toward_the_primitive_it_shows():
    reference = Target(image=primitive_image("cone", "green"), label="green cone")
    with end_to_end_mode():
        _, result = end_to_end_run("", 0, iterations=ITERATIONS, images=[reference])
    before = shape_distances(template_sphere())
    after = shape_distances(result)
    assert after["cone"] < 0.5 * before["cone"], (before, after)
    assert after["cone"] < after["sphere"], after  # it left the sphere it started as


def red_cube_albedo(negatives: list[Target]) -> np.ndarray:
    """The albedo of a texture-only run toward "a red cube" on the cube primitive."""
    mesh = SHAPES["cube"]()
    cube = SceneObject(
        "cube", mesh.vertices, mesh.faces, mesh.uvs, mesh.uv_faces, trainable={"texture"}
    )
    config = preset("offline", **end_to_end_settings(100), seed=0)
    with end_to_end_mode():
        return generate(Scene([cube], "a red cube", negatives=negatives), config).objects[0].albedo


def test_the_negative_red_leaves_a_red_cube_less_red():
    alone = redness(red_cube_albedo([]))
    pushed = redness(red_cube_albedo([Target(text="red", weight=3.0)]))
    assert alone > 0.2  # the prompt alone makes it red ...
    assert pushed < alone - 0.05, (alone, pushed)  # ... the negative holds it back
