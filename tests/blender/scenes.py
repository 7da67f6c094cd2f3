"""Test scenes: an empty scene set up for a run at test size, and materials whose Principled
BSDF Base Color is an image or a colour (the two looks a frozen object's colour is read from,
``clipmesh_addon.scene_arrays.base_color``)."""

import numpy as np


def _principled(bpy, name: str):
    """(material, its Principled BSDF node)."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender 4.2; 5.0 always has one (and deprecates use_nodes)
        material.use_nodes = True
    bsdf = next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    return material, bsdf


def image_material(bpy, name: str, pixels: np.ndarray):
    """A material whose Base Color is a new image ``name`` of ``pixels`` [h,w,4]."""
    height, width = pixels.shape[:2]
    image = bpy.data.images.new(name, width, height, alpha=True)
    image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).reshape(-1))
    material, bsdf = _principled(bpy, name)
    texture = material.node_tree.nodes.new("ShaderNodeTexImage")
    texture.image = image
    material.node_tree.links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def color_material(bpy, name: str, rgba: tuple[float, float, float, float]):
    """A material whose Base Color is the linear colour ``rgba``."""
    material, bsdf = _principled(bpy, name)
    bsdf.inputs["Base Color"].default_value = rgba
    return material


def textured_floor(bpy, size: float, z: float):
    """A frozen plane "Floor" of side ``size`` at height ``z``, an 8x8 random image (seed 1) for
    its Base Color."""
    bpy.ops.mesh.primitive_plane_add(size=size, location=(0.0, 0.0, z))
    plane = bpy.context.view_layer.objects.active
    plane.name = "Floor"
    pixels = np.random.default_rng(1).random((8, 8, 4))
    plane.data.materials.append(image_material(bpy, "floor", pixels))
    plane.clipmesh.role = "FROZEN"
    return plane


def small_run_scene(bpy, tiny_model: str, prompt: str, **settings):
    """A fresh empty scene whose run settings are at test size (6 iterations of 2 views at 32
    pixels, 16-pixel maps, on the CPU, guided by ``tiny_model``), then ``settings``."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    values = {
        "prompt": prompt, "iterations": 6, "batch": 2, "render_res": 32, "texture_res": 16,
        "clip_model": tiny_model, "clip_tag": "", "device": "cpu", **settings,
    }  # fmt: skip
    for name, value in values.items():
        setattr(bpy.context.scene.clipmesh, name, value)
    return bpy.context.scene
