"""tools/render_blender_shapes.py: the rigs of Blender's renders of the offline vocabulary.

The held-out rigs must be set-ups the training rigs never draw (their figures in
docs/OFFLINE_MODEL.md mean "another renderer set-up", not "other draws of the same one"), and
tests/data's sets must be what they draw; the training rigs must cover the views every preset
shows CLIP; a scene is a function of its index alone (so a set is the same whatever the number
of rendering processes); and a render shows the class it is labelled with.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from clipmesh.guidance.shipped import classes
from clipmesh.optim.config import PRESETS, preset

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "render_blender_shapes", ROOT / "tools" / "render_blender_shapes.py"
)
shapes_tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(shapes_tool)

DRAWS = 400
#: The rigs of the sets the models are measured on, never trained on.
HELD_OUT_RIGS = ("held-out", "outdoor")


def _scenes(rig: str, n: int = DRAWS) -> list[dict]:
    pairs = classes()
    return [shapes_tool.draw_scene(rig, i, *pairs[i % len(pairs)]) for i in range(n)]


def _set_up(scene: dict) -> dict[str, set]:
    """What a rig's set-up is made of, beyond the camera and the object."""
    return {
        "lights": {tuple(sorted(light["type"] for light in scene["lights"]))},
        "world": {scene["world"]["kind"]},
        "floor": {None if scene["floor"] is None else scene["floor"]["kind"]},
        "tone": {(scene["view_transform"], scene["look"])},
        "camera": {(scene["camera"]["roll_deg"] != 0.0, tuple(scene["camera"]["shift"]) == (0, 0))},
    }


def _union(scenes: list[dict]) -> dict[str, set]:
    found: dict[str, set] = {}
    for scene in scenes:
        for key, values in _set_up(scene).items():
            found.setdefault(key, set()).update(values)
    return found


@pytest.mark.parametrize("held_out_rig", HELD_OUT_RIGS)
@pytest.mark.parametrize("rig", shapes_tool.TRAINING_RIGS)
def test_the_held_out_rigs_share_no_light_world_floor_or_tone_with_training(rig, held_out_rig):
    train, held_out = _union(_scenes(rig)), _union(_scenes(held_out_rig, 108))
    for key in ("lights", "world", "floor", "tone"):
        assert not train[key] & held_out[key], (key, train[key] & held_out[key])
    # And its camera is rolled and never shifted, where training's is shifted and never rolled.
    assert held_out["camera"] == {(True, True)} and train["camera"] == {(False, False)}


@pytest.mark.parametrize("rig", HELD_OUT_RIGS)
def test_the_shipped_held_out_sets_are_their_rigs_own_scenes(rig):
    """tests/data's sets are what the rig draws today: re-rendering one gives the same scenes."""
    path = ROOT / "tests" / "data" / f"blender_{rig.replace('-', '_')}.npz"
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    assert meta["rig"] == rig and len(meta["scenes"]) == 108
    for scene in meta["scenes"]:
        drawn = shapes_tool.draw_scene(rig, scene["index"], scene["shape"], scene["colour"])
        assert json.loads(json.dumps(drawn)) == scene


def test_the_studio_rig_widens_the_training_rigs_light_floor_and_surfaces():
    """What the studio rig adds: several lights at once, patterned floors, shinier surfaces."""
    train, studio = _scenes("train"), _scenes("studio")
    assert {len(s["lights"]) for s in train} == {1}
    assert {len(s["lights"]) for s in studio} == {2, 3}
    floors = {None if s["floor"] is None else s["floor"]["kind"] for s in studio}
    assert floors == {None, *shapes_tool.FLOOR_PATTERNS}
    assert min(s["roughness"] for s in studio) < 0.1 < 0.25 <= min(s["roughness"] for s in train)
    # Its cameras are the training rig's kind: shifted, never rolled.
    assert _union(studio)["camera"] == {(False, False)}


@pytest.mark.parametrize("rig", shapes_tool.TRAINING_RIGS)
def test_the_training_cameras_cover_every_presets_views(rig):
    cameras = [s["camera"] for s in _scenes(rig)]
    fov = [c["fov_deg"] for c in cameras]
    distance = [c["distance"] for c in cameras]
    elevation = [c["elevation_deg"] for c in cameras]
    for name in PRESETS:
        config = preset(name)
        assert min(fov) < config.fov_deg[0] + 3 and max(fov) > config.fov_deg[1] - 3, name
        assert min(distance) < config.distance[0] + 0.5, name
        assert max(distance) > config.distance[1] - 0.5, name
        assert min(elevation) < 3 and max(elevation) > 55, name


def test_a_scene_depends_on_its_index_alone_and_the_rigs_differ():
    first = shapes_tool.draw_scene("train", 17, "cube", "red")
    # Whatever was drawn before it (another process's share of the set).
    _scenes("train", 50)
    assert shapes_tool.draw_scene("train", 17, "cube", "red") == first
    assert shapes_tool.draw_scene("held-out", 17, "cube", "red") != first
    assert shapes_tool.draw_scene("train", 18, "cube", "red") != first


def test_srgb_decoding_matches_the_standard_formula():
    encoded = np.array([0.0, 0.04045, 0.5, 1.0])
    expected = [0.0, 0.04045 / 12.92, ((0.5 + 0.055) / 1.055) ** 2.4, 1.0]
    assert np.allclose(shapes_tool.srgb_to_linear(encoded), expected)


@pytest.mark.slow(seconds=5)
def test_a_cycles_render_shows_its_class_in_the_middle(tmp_path):
    from PIL import Image

    pytest.importorskip("bpy")
    import bpy

    colours = {}
    for colour in ("red", "blue"):
        scene = shapes_tool.draw_scene("default", 0, "cube", colour)
        scene["camera"]["distance"] = 3.5  # the cube fills the middle of a small image
        path = tmp_path / f"{colour}.png"
        shapes_tool.render_scene(bpy, scene, 32, 4, path)
        with Image.open(path) as png:
            colours[colour] = np.asarray(png.convert("RGB"), dtype=float)[12:20, 12:20].mean((0, 1))
    red, blue = colours["red"], colours["blue"]
    assert red[0] > 2 * max(red[1], red[2]), red
    assert blue[2] > 2 * max(blue[0], blue[1]), blue
