"""Blender's renders of the shipped models' vocabulary: the training set and the held-out sets.

The shipped offline CLIP models (docs/OFFLINE_MODEL.md) learn "a red cube" from two renderers:
the project's own (``clipmesh.training.offline_renders``) and Blender's Cycles, rendered here
through the ``bpy`` module the project already installs. Each image is one of the vocabulary's
54 shape-colour classes (``clipmesh.guidance.shipped.classes``) in a scene drawn at random from
a *rig*: how camera, lights, world, floor, material, geometry and view transform vary.

- ``train``: what the models learn from. One light (sun, point or area), a flat world colour,
  half the time a plain floor, Standard / Filmic / AgX, cameras as wide as every preset's
  (a quarter at the paper's distances and fields of view, the rest framed closer) with image
  offsets up to 0.25 NDC, roughness and specular varied, objects stretched, bevelled or
  subdivided.
- ``studio``: more of what photographs and other set-ups vary, for the training too: two or
  three tinted lights of those kinds at once, a world of a stronger tint, a patterned floor
  (noise, bricks or waves) three times in four, surfaces from mirror-like to matte (roughness
  0.05-0.9), exposure +-0.6; the cameras and objects as ``train``'s. It keeps clear of the
  held-out rig's set-up: no spot light, no gradient world, no checker, none of its looks.
- ``held-out``: a set-up the training never used, for measuring. A turntable camera (35 or
  50 mm lens, rolled a little, no offset) at 256 px, two spot lights, a gradient world, a
  checker floor, Khronos PBR Neutral or a contrast look.
- ``outdoor``: a second set-up the training never used, made after the training rigs were
  chosen (the held-out set had shown what they lacked, so it no longer measures a set-up
  nobody looked at). Long lenses (70 or 85 mm) near the ground, rolled a little, no offset, at
  256 px; a daylight sky (Preetham) the only light; a cellular floor; AgX Medium High
  Contrast, Filmic Medium Low Contrast or Khronos PBR Neutral.
- ``default``: the scene a new user makes: Principled BSDF at its defaults in the colour, a sun,
  a grey world, Blender's default view transform (AgX), the startup camera's direction, lens and
  distance to the startup cube, 256 px.

Every image's scene comes from its own seed (the set's seed and the image's index), so a set is
the same whatever the number of worker processes. Images are stored 8-bit sRGB as Blender writes
them (the view transform applied), [N, size, size, 3], row 0 at the top.

Usage (the project's .venv has bpy):
    python tools/render_blender_shapes.py train --views-per-class 64 --out train.npz
    python tools/render_blender_shapes.py held-out --views-per-class 2 --out held_out.npz
    python tools/render_blender_shapes.py outdoor --views-per-class 2 --out outdoor.npz
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from clipmesh.guidance.shipped import COLOURS, SHAPES, classes  # noqa: E402
from clipmesh.targets import shrink_image  # noqa: E402

_logger = logging.getLogger("render_blender_shapes")

RIGS = ("train", "studio", "held-out", "outdoor", "default")
#: The rigs the models learn from.
TRAINING_RIGS = ("train", "studio")
#: Seed of each rig's scenes: the held-out and default sets share no draw with training.
RIG_SEEDS = {"train": 11, "held-out": 22, "default": 33, "studio": 44, "outdoor": 55}
#: Pixels rendered per image side, then stored at the set's size (area-averaged).
RENDER_SIZE = {"train": 128, "studio": 128, "held-out": 256, "outdoor": 256, "default": 256}
SAMPLES = {"train": 8, "studio": 8, "held-out": 16, "outdoor": 16, "default": 16}
#: The studio rig's patterned floors (``_floor_object``).
FLOOR_PATTERNS = ("noise", "brick", "wave")
#: The shapes with sharp edges (bevelled) and the smooth ones (subdivided).
SHARP_SHAPES = ("cube", "cylinder", "cone", "pyramid")


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear: a colour a user picks by eye in Blender's colour picker."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _tint(rng: np.random.Generator, level: float, saturation: float) -> tuple[float, ...]:
    """A linear RGBA colour of brightness ``level``, tinted at random by up to ``saturation``."""
    hue = rng.uniform(0.0, 1.0, 3)
    rgb = level * (1.0 - saturation + 2.0 * saturation * hue)
    return (*np.clip(rgb, 0.0, 1.0).tolist(), 1.0)


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _training_camera(rng: np.random.Generator) -> dict:
    """A training rig's camera: a quarter at the paper preset's ranges, the rest framed closer,
    shifted up to 0.25 NDC, never rolled."""
    optimizer_like = rng.random() < 0.25
    if optimizer_like:  # the paper preset's ranges
        fov = rng.uniform(30.0, 90.0)
        distance = rng.uniform(5.0, 12.0)
        elevation = 90.0 * rng.beta(1.0, 5.0)
    else:
        fov = rng.uniform(30.0, 60.0)
        distance = rng.uniform(3.0, 7.0)
        elevation = rng.uniform(0.0, 60.0)
    return {
        "fov_deg": float(fov),
        "distance": float(distance),
        "elevation_deg": float(elevation),
        "azimuth_deg": float(rng.uniform(0.0, 360.0)),
        "shift": (rng.uniform(-0.125, 0.125, 2)).tolist(),  # 0.25 NDC at most
        "roll_deg": 0.0,
    }


def _train_set_up(rng: np.random.Generator) -> dict:
    """The ``train`` rig's lights, world, floor and tone: one light, half the time a plain floor."""
    kind = ["SUN", "POINT", "AREA"][int(rng.integers(3))]
    light = {
        "type": kind,
        "direction": _direction(rng.uniform(0, 360), rng.uniform(15, 80)).tolist(),
        "colour": _tint(rng, 1.0, 0.15)[:3],
        "distance": float(rng.uniform(4.0, 8.0)),
        "strength": float(rng.uniform(0.5, 1.6)),
    }
    world = {"kind": "flat", "colour": _tint(rng, rng.uniform(0.02, 0.6), 0.3)}
    floor = (
        {
            "kind": "plain",
            "colour": _tint(rng, rng.uniform(0.05, 0.8), 0.2),
            "roughness": float(rng.uniform(0.3, 1.0)),
        }
        if rng.random() < 0.5
        else None
    )
    return {
        "lights": [light],
        "world": world,
        "floor": floor,
        "view_transform": ["Standard", "Filmic", "AgX"][int(rng.integers(3))],
        "look": "None",
        "exposure": float(rng.uniform(-0.3, 0.3)),
    }


def _studio_set_up(rng: np.random.Generator) -> dict:
    """The ``studio`` rig's lights, world, floor and tone (module doc): a key light and one or
    two others, each of its own kind and tint, so that a grey object takes a hue of the light's."""
    lights = []
    for k in range(int(rng.integers(2, 4))):
        lights.append(
            {
                "type": ["SUN", "POINT", "AREA"][int(rng.integers(3))],
                "direction": _direction(rng.uniform(0, 360), rng.uniform(10, 80)).tolist(),
                "colour": _tint(rng, 1.0, 0.3)[:3],
                "distance": float(rng.uniform(4.0, 8.0)),
                "strength": float(rng.uniform(0.6, 1.4) if k == 0 else rng.uniform(0.15, 0.7)),
            }
        )
    floor = None
    if rng.random() < 0.75:
        floor = {
            "kind": FLOOR_PATTERNS[int(rng.integers(len(FLOOR_PATTERNS)))],
            "colour": _tint(rng, rng.uniform(0.03, 0.5), 0.3),
            "colour2": _tint(rng, rng.uniform(0.2, 0.9), 0.3),
            "scale": float(rng.uniform(2.0, 12.0)),
            "roughness": float(rng.uniform(0.2, 1.0)),
        }
    world = {"kind": "flat", "colour": _tint(rng, rng.uniform(0.02, 0.5), 0.45)}
    return {
        "lights": lights,
        "world": world,
        "floor": floor,
        "view_transform": ["Standard", "Filmic", "AgX"][int(rng.integers(3))],
        "look": "None",
        "exposure": float(rng.uniform(-0.6, 0.6)),
    }


def _turntable(
    rng: np.random.Generator,
    shape: str,
    stretch: np.ndarray,
    roughness: tuple[float, float],
    fovs: tuple[float, ...],
    fill: tuple[float, float],
    elevations: tuple[float, ...],
    max_roll_deg: float,
) -> dict:
    """A held-out rig's object and camera: every sharp shape bevelled and every smooth one
    subdivided; one of ``fovs`` (degrees) at the distance where the object's radius is a
    ``fill`` share of the image's half-width, one of ``elevations``, any azimuth, no offset,
    rolled up to ``max_roll_deg``."""
    scene = {
        "stretch": stretch.tolist(),
        "roughness": float(rng.uniform(*roughness)),
        "specular": 0.5,
        "bevel": 0.03 if shape in SHARP_SHAPES else 0.0,
        "subdivide": shape not in SHARP_SHAPES,
    }
    fov = fovs[int(rng.integers(len(fovs)))]
    share = rng.uniform(*fill)
    scene["camera"] = {
        "fov_deg": fov,
        "distance": float(1.0 / (share * math.tan(math.radians(fov) / 2))),
        "elevation_deg": float(elevations[int(rng.integers(len(elevations)))]),
        "azimuth_deg": float(rng.uniform(0.0, 360.0)),
        "shift": [0.0, 0.0],
        "roll_deg": float(rng.uniform(-max_roll_deg, max_roll_deg)),
    }
    return scene


def draw_scene(rig: str, index: int, shape: str, colour: str) -> dict:
    """The random scene of image ``index`` of ``rig``: plain numbers, so it can be logged."""
    rng = np.random.default_rng([RIG_SEEDS[rig], index])
    base = np.clip(np.asarray(COLOURS[colour]) + rng.uniform(-0.06, 0.06, 3), 0.0, 1.0)
    scene: dict = {"shape": shape, "colour": colour, "index": index}
    scene["base_colour"] = srgb_to_linear(base).tolist()
    scene["object_azimuth_deg"] = float(rng.uniform(0.0, 360.0))
    stretch = rng.uniform(0.85, 1.15, 3)
    if shape in ("sphere", "cube", "torus"):
        stretch[1] = stretch[0]  # their identity is their symmetry
    if rig in TRAINING_RIGS:
        scene["stretch"] = stretch.tolist()
        studio = rig == "studio"
        scene["roughness"] = float(rng.uniform(0.05, 0.9) if studio else rng.uniform(0.25, 0.9))
        scene["specular"] = float(rng.uniform(0.2, 0.8) if studio else rng.uniform(0.2, 0.7))
        scene["bevel"] = float(rng.uniform(0.02, 0.08)) if rng.random() < 0.5 else 0.0
        scene["subdivide"] = bool(rng.random() < 0.5)
        scene["camera"] = _training_camera(rng)
        if studio:
            scene.update(_studio_set_up(rng))
        else:
            scene.update(_train_set_up(rng))
    elif rig == "held-out":
        lenses = (39.6, 54.4)  # 50 and 35 mm on Blender's 36 mm sensor
        elevations = (10.0, 25.0, 40.0)
        scene.update(
            _turntable(rng, shape, stretch, (0.1, 0.5), lenses, (0.55, 0.7), elevations, 8.0)
        )
        key_azimuth = rng.uniform(0, 360)
        scene["lights"] = [
            {
                "type": "SPOT",
                "direction": _direction(key_azimuth, rng.uniform(30, 60)).tolist(),
                "colour": [1.0, 0.93, 0.85],
                "distance": 6.0,
                "strength": 1.4,
            },
            {
                "type": "SPOT",
                "direction": _direction(key_azimuth + 150, 20).tolist(),
                "colour": [0.85, 0.92, 1.0],
                "distance": 6.0,
                "strength": 0.5,
            },
        ]
        scene["world"] = {
            "kind": "gradient",
            "colour": _tint(rng, rng.uniform(0.05, 0.2), 0.2),
            "top": _tint(rng, rng.uniform(0.3, 0.7), 0.3),
        }
        scene["floor"] = {
            "kind": "checker",
            "colour": _tint(rng, rng.uniform(0.1, 0.3), 0.1),
            "colour2": _tint(rng, rng.uniform(0.4, 0.7), 0.1),
            "roughness": 0.6,
        }
        scene["view_transform"] = ["Khronos PBR Neutral", "AgX", "Filmic"][int(rng.integers(3))]
        scene["look"] = {
            "Khronos PBR Neutral": "None",
            "AgX": "AgX - Punchy",
            "Filmic": "High Contrast",
        }[scene["view_transform"]]
        scene["exposure"] = 0.0
    elif rig == "outdoor":
        lenses = (23.9, 28.8)  # 85 and 70 mm
        elevations = (5.0, 15.0, 30.0)
        scene.update(
            _turntable(rng, shape, stretch, (0.2, 0.7), lenses, (0.5, 0.65), elevations, 5.0)
        )
        scene["lights"] = []  # the sky's sun and the sky light the object
        scene["world"] = {
            "kind": "sky",
            "sun_elevation_deg": float(rng.uniform(15.0, 60.0)),
            "sun_azimuth_deg": float(rng.uniform(0.0, 360.0)),
            "strength": float(rng.uniform(0.6, 1.2)),
        }
        scene["floor"] = {
            "kind": "voronoi",
            "colour": _tint(rng, rng.uniform(0.1, 0.3), 0.15),
            "colour2": _tint(rng, rng.uniform(0.3, 0.6), 0.15),
            "scale": float(rng.uniform(20.0, 60.0)),
            "roughness": 0.8,
        }
        scene["view_transform"], scene["look"] = [
            ("AgX", "AgX - Medium High Contrast"),
            ("Filmic", "Medium Low Contrast"),
            ("Khronos PBR Neutral", "None"),
        ][int(rng.integers(3))]
        scene["exposure"] = 0.0
    else:  # default
        scene["stretch"] = [1.0, 1.0, 1.0]
        scene["roughness"] = 0.5
        scene["specular"] = 0.5
        scene["bevel"] = 0.0
        scene["subdivide"] = False
        # The startup scene's camera at (7.36, -6.93, 4.96) looking at the origin, 50 mm lens.
        scene["camera"] = {
            "fov_deg": 39.6,
            # The startup cube (bounding-sphere radius sqrt 3) at its distance, 11.26.
            "distance": 11.26 / math.sqrt(3.0),
            "elevation_deg": math.degrees(math.atan2(4.96, math.hypot(7.36, 6.93))),
            "azimuth_deg": math.degrees(math.atan2(-6.93, 7.36)),
            "shift": [0.0, 0.0],
            "roll_deg": 0.0,
        }
        scene["lights"] = [
            {
                "type": "SUN",
                "direction": _direction(30.0, 50.0).tolist(),
                "colour": [1.0, 1.0, 1.0],
                "distance": 6.0,
                "strength": 1.0,
            }
        ]
        scene["world"] = {"kind": "flat", "colour": (0.05, 0.05, 0.05, 1.0)}
        scene["floor"] = None
        scene["view_transform"] = "AgX"
        scene["look"] = "None"
        scene["exposure"] = 0.0
    return scene


# --------------------------------------------------------------------------------------------
# Building and rendering a scene (bpy).

# Light power at strength 1: a sun's irradiance (W/m^2), and a point, area or spot light's
# power (W) at its distance, chosen so that each lights the object about as brightly as a
# strength-3 sun.
SUN_STRENGTH = 3.0
LOCAL_POWER_PER_M2 = 3.0 * 4.0 * math.pi
SPOT_SIZE_DEG = 45.0
# The sky's Background strength at a rig strength of 1: Blender's default, under which the
# Preetham sky lights an object about as brightly as the other rigs' lights do theirs.
SKY_STRENGTH = 1.0


def _look_at(obj, eye: np.ndarray, target=(0.0, 0.0, 0.0), roll_deg: float = 0.0) -> None:
    import mathutils

    obj.location = mathutils.Vector(eye.tolist())
    direction = mathutils.Vector(target) - obj.location
    rotation = direction.to_track_quat("-Z", "Y")
    if roll_deg:
        rotation = rotation @ mathutils.Quaternion((0.0, 0.0, 1.0), math.radians(roll_deg))
    obj.rotation_euler = rotation.to_euler()


def _shape_object(bpy, scene_spec: dict):
    """The primitive as a Blender object: bounding-box centre at the origin, bounding-sphere
    radius 1 (as the optimizer frames a scene), stretched, smooth-shaded with its sharp edges
    kept, bevelled or subdivided, turned about Z."""
    mesh_arrays = SHAPES[scene_spec["shape"]]()
    v = mesh_arrays.vertices * np.asarray(scene_spec["stretch"])
    v = v - (v.min(0) + v.max(0)) / 2
    v = v / np.linalg.norm(v, axis=1).max()
    mesh = bpy.data.meshes.new("shape")
    mesh.from_pydata(v.tolist(), [], mesh_arrays.faces.tolist())
    mesh.update()
    mesh.shade_smooth()
    mesh.set_sharp_from_angle(angle=math.radians(40.0))
    obj = bpy.data.objects.new("shape", mesh)
    if scene_spec["bevel"] > 0 and scene_spec["shape"] in SHARP_SHAPES:
        bevel = obj.modifiers.new("bevel", "BEVEL")
        bevel.width = scene_spec["bevel"]
        bevel.segments = 2
        bevel.limit_method = "ANGLE"
    elif scene_spec["subdivide"] and scene_spec["shape"] not in SHARP_SHAPES:
        obj.modifiers.new("subdivide", "SUBSURF").levels = 1
    obj.rotation_euler = (0.0, 0.0, math.radians(scene_spec["object_azimuth_deg"]))
    material = bpy.data.materials.new("shape")
    if material.node_tree is None:
        material.use_nodes = True
    bsdf = material.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*scene_spec["base_colour"], 1.0)
    bsdf.inputs["Roughness"].default_value = scene_spec["roughness"]
    bsdf.inputs["Specular IOR Level"].default_value = scene_spec["specular"]
    mesh.materials.append(material)
    return obj, float(v[:, 2].min())


def _floor_object(bpy, spec: dict, height: float):
    bpy.ops.mesh.primitive_plane_add(size=60.0, location=(0.0, 0.0, height))
    floor = bpy.context.active_object
    material = bpy.data.materials.new("floor")
    if material.node_tree is None:
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = spec["roughness"]
    if spec["kind"] == "checker":
        checker = nodes.new("ShaderNodeTexChecker")
        checker.inputs["Color1"].default_value = spec["colour"]
        checker.inputs["Color2"].default_value = spec["colour2"]
        checker.inputs["Scale"].default_value = 40.0
        links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    elif spec["kind"] == "brick":
        bricks = nodes.new("ShaderNodeTexBrick")
        bricks.inputs["Color1"].default_value = spec["colour"]
        bricks.inputs["Color2"].default_value = spec["colour2"]
        bricks.inputs["Mortar"].default_value = spec["colour"]
        bricks.inputs["Scale"].default_value = spec["scale"]
        links.new(bricks.outputs["Color"], bsdf.inputs["Base Color"])
    elif spec["kind"] in ("noise", "wave", "voronoi"):  # a scalar pattern between two colours
        node, output = {
            "noise": ("ShaderNodeTexNoise", "Fac"),
            "wave": ("ShaderNodeTexWave", "Fac"),
            "voronoi": ("ShaderNodeTexVoronoi", "Distance"),
        }[spec["kind"]]
        pattern = nodes.new(node)
        pattern.inputs["Scale"].default_value = spec["scale"]
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = spec["colour"]
        ramp.color_ramp.elements[1].color = spec["colour2"]
        links.new(pattern.outputs[output], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = spec["colour"]
    floor.data.materials.append(material)
    return floor


def _world(bpy, spec: dict):
    world = bpy.data.worlds.new("world")
    if world.node_tree is None:
        world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    background = nodes["Background"]
    if spec["kind"] == "gradient":  # bottom colour at the horizon and below, top at the zenith
        coords = nodes.new("ShaderNodeTexCoord")
        separate = nodes.new("ShaderNodeSeparateXYZ")
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = spec["colour"]
        ramp.color_ramp.elements[1].color = spec["top"]
        links.new(coords.outputs["Generated"], separate.inputs["Vector"])
        links.new(separate.outputs["Z"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], background.inputs["Color"])
    elif spec["kind"] == "sky":  # a daylight sky with its sun, the scene's only light
        sky = nodes.new("ShaderNodeTexSky")
        sky.sky_type = "PREETHAM"
        direction = _direction(spec["sun_azimuth_deg"], spec["sun_elevation_deg"])
        sky.sun_direction = direction.tolist()
        sky.turbidity = 3.0
        links.new(sky.outputs["Color"], background.inputs["Color"])
        background.inputs["Strength"].default_value = spec["strength"] * SKY_STRENGTH
    else:
        background.inputs["Color"].default_value = spec["colour"]
    return world


def _light(bpy, spec: dict):
    data = bpy.data.lights.new("light", spec["type"])
    direction = np.asarray(spec["direction"])
    data.color = spec["colour"]
    if spec["type"] == "SUN":
        data.energy = SUN_STRENGTH * spec["strength"]
        data.angle = math.radians(2.0)
    else:
        data.energy = LOCAL_POWER_PER_M2 * spec["distance"] ** 2 * spec["strength"]
        if spec["type"] == "AREA":
            data.size = 2.0
            data.energy /= 4.0  # an area light emits into a hemisphere, a point light a sphere
        elif spec["type"] == "SPOT":
            data.spot_size = math.radians(SPOT_SIZE_DEG)
            data.spot_blend = 0.3
        data.shadow_soft_size = 0.3
    obj = bpy.data.objects.new("light", data)
    _look_at(obj, direction * spec["distance"])
    return obj


def render_scene(bpy, spec: dict, size: int, samples: int, path: Path) -> None:
    """Build ``spec`` in an empty scene and render it with Cycles to the PNG ``path``."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    shape, bottom = _shape_object(bpy, spec)
    scene.collection.objects.link(shape)
    if spec["floor"] is not None:
        _floor_object(bpy, spec["floor"], bottom)
    for light in spec["lights"]:
        scene.collection.objects.link(_light(bpy, light))
    scene.world = _world(bpy, spec["world"])
    camera_spec = spec["camera"]
    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit = "AUTO"
    camera.angle = math.radians(camera_spec["fov_deg"])
    camera.shift_x, camera.shift_y = camera_spec["shift"]
    camera.clip_end = 200.0
    camera_obj = bpy.data.objects.new("camera", camera)
    eye = _direction(camera_spec["azimuth_deg"], camera_spec["elevation_deg"])
    _look_at(camera_obj, eye * camera_spec["distance"], roll_deg=camera_spec["roll_deg"])
    scene.collection.objects.link(camera_obj)
    scene.camera = camera_obj

    render = scene.render
    render.engine = "CYCLES"
    render.resolution_x = render.resolution_y = size
    render.resolution_percentage = 100
    render.film_transparent = False
    render.use_compositing = False
    render.use_sequencer = False
    render.threads_mode = "FIXED"
    render.threads = 1
    render.image_settings.file_format = "PNG"
    render.image_settings.color_mode = "RGB"
    render.image_settings.color_depth = "8"
    render.filepath = str(path)
    view = scene.view_settings
    scene.display_settings.display_device = "sRGB"
    view.view_transform = spec["view_transform"]
    view.look = spec["look"]
    view.exposure = spec["exposure"]
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.seed = spec["index"]
    cycles.max_bounces = 4
    bpy.ops.render.render(write_still=True)


def render_part(rig: str, views_per_class: int, size: int, part: int, parts: int) -> dict:
    """Images ``part``, ``part + parts``, ... of the set: {"images", "labels", "scenes"}."""
    import bpy
    from PIL import Image

    pairs = classes()
    indices = range(part, len(pairs) * views_per_class, parts)
    images, labels, scenes = [], [], []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "render.png"
        for index in indices:
            label = index % len(pairs)
            spec = draw_scene(rig, index, *pairs[label])
            render_scene(bpy, spec, RENDER_SIZE[rig], SAMPLES[rig], path)
            with Image.open(path) as png:
                pixels = np.asarray(png.convert("RGB"))
            # The area mean of whole blocks (the render a multiple of ``size``), rounded.
            images.append(np.round(shrink_image(pixels, size)).astype(np.uint8))
            labels.append(label)
            scenes.append(spec)
    return {"images": np.stack(images), "labels": np.asarray(labels), "scenes": scenes}


def _save(out: Path, rig: str, parts: Sequence[dict], seconds: float) -> None:
    import bpy

    images = np.concatenate([p["images"] for p in parts])
    labels = np.concatenate([p["labels"] for p in parts])
    scenes = [s for p in parts for s in p["scenes"]]
    order = np.argsort([s["index"] for s in scenes], kind="stable")
    meta = {
        "rig": rig,
        "blender": bpy.app.version_string,
        "render_size": RENDER_SIZE[rig],
        "samples": SAMPLES[rig],
        "seconds": round(seconds, 1),
        "classes": [f"{s} {c}" for s, c in classes()],
        "scenes": [scenes[i] for i in order],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial.npz")
    np.savez_compressed(
        partial, images=images[order], labels=labels[order], meta=np.asarray(json.dumps(meta))
    )
    partial.replace(out)


def render_set(rig: str, views_per_class: int, size: int, out: Path, workers: int = 2) -> Path:
    """Render the set with ``workers`` processes (one Cycles thread each) into ``out`` (.npz:
    ``images`` uint8 [N, size, size, 3], ``labels`` [N] class indices, ``meta`` JSON)."""
    if RENDER_SIZE[rig] % size:
        raise ValueError(f"size must divide {RENDER_SIZE[rig]}, got {size}")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        procs = []
        for part in range(workers):
            part_out = Path(folder) / f"part{part}.npz"
            command = [
                sys.executable,
                __file__,
                rig,
                "--views-per-class",
                str(views_per_class),
                "--size",
                str(size),
                "--part",
                f"{part}/{workers}",
                "--out",
                str(part_out),
            ]
            procs.append((subprocess.Popen(command, stdout=subprocess.DEVNULL), part_out))
        parts = []
        for proc, part_out in procs:
            if proc.wait() != 0:
                raise RuntimeError(
                    f"rendering part {part_out.stem} failed (exit {proc.returncode})"
                )
            with np.load(part_out) as data:
                meta = json.loads(str(data["meta"]))
                parts.append(
                    {"images": data["images"], "labels": data["labels"], "scenes": meta["scenes"]}
                )
    _save(out, rig, parts, time.perf_counter() - started)
    _logger.info(
        "rendered %s (%d images) in %.1f s",
        out,
        sum(len(p["labels"]) for p in parts),
        time.perf_counter() - started,
    )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rig", choices=RIGS)
    parser.add_argument("--views-per-class", type=int, required=True)
    parser.add_argument("--size", type=int, default=128, help="stored pixels per side")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--workers", type=int, default=2, help="rendering processes")
    parser.add_argument("--part", default=None, help=argparse.SUPPRESS)  # K/N: one worker's share
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.part is None:
        render_set(args.rig, args.views_per_class, args.size, args.out, args.workers)
        return 0
    part, parts = (int(x) for x in args.part.split("/"))
    started = time.perf_counter()
    result = render_part(args.rig, args.views_per_class, args.size, part, parts)
    _save(args.out, args.rig, [result], time.perf_counter() - started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
