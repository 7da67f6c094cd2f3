"""Reference images and negatives: from the panel's properties to the worker's start message.

Each image is a datablock with pixels set here; the request is built by
``scene_objects.start_request`` (what Generate runs) and sent through the real wire
(``protocol.encode`` / ``read_message``, ``messages.decode_start``): what the tests read is what
the worker receives. The colour references are independent of the code under test: the sRGB
transfer function written out below (IEC 61966-2-1), and Blender's own colour management
(``Image.save_render`` through the *Standard* view, which is that function, to an 8-bit PNG).
"""

import importlib
import os
from io import BytesIO

import numpy as np
import pytest

EXT_NAME = "clipmesh_extension_image_targets_test"
REGISTER = True
pytestmark = pytest.mark.blender

BYTE = 1 / 255


def _module(name):
    return importlib.import_module(f"{EXT_NAME}.{name}")


def srgb_oetf(linear):
    """IEC 61966-2-1, written out here rather than taken from the engine."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055)


@pytest.fixture
def scene(bpy, extension):
    """An empty scene with Blender's plain sRGB view (no tone curve) and no dither, so that
    ``save_render`` writes the sRGB encoding of linear values."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure, scene.view_settings.gamma = 0.0, 1.0
    scene.render.dither_intensity = 0.0
    return scene


def _sphere(bpy, name):
    bpy.ops.clipmesh.add_template()
    obj = bpy.context.view_layer.objects.active
    obj.name = name
    return obj


def _image(bpy, name, pixels, *, float_buffer=False, colorspace=None):
    """A datablock of ``pixels`` [h,w,4] in Blender's order (row 0 at the bottom)."""
    height, width = pixels.shape[:2]
    image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=float_buffer)
    if colorspace is not None:
        image.colorspace_settings.name = colorspace
    image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).reshape(-1))
    return image


def _stored(image):
    """The image's pixels as Blender holds them, [h,w,4] row 0 at the bottom."""
    width, height = image.size
    out = np.empty(width * height * 4, np.float32)
    image.pixels.foreach_get(out)
    return out.reshape(height, width, 4)


def _blender_srgb(bpy, scene, image, tmp_path):
    """[h,w,4] what Blender's colour management writes for ``image`` as an 8-bit sRGB PNG
    (straight alpha), row 0 at the bottom."""
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.color_mode = "PNG", "8", "RGBA"
    path = tmp_path / f"{image.name}.png"
    image.save_render(str(path), scene=scene)
    saved = bpy.data.images.load(str(path))
    try:
        assert not saved.is_float
        return _stored(saved)
    finally:
        bpy.data.images.remove(saved)


def _add_image(props, image, weight=1.0, negative=False):
    row = props.image_targets.add()
    row.image, row.weight, row.negative = image, weight, negative
    return row


def _received(bpy, objects):
    """The start request of ``objects`` as the worker decodes it from the wire."""
    protocol, messages = _module("clipmesh.protocol"), _module("clipmesh.worker.messages")
    request = _module("clipmesh_addon.scene_objects").start_request(bpy.context, objects)
    frame = protocol.encode("start", *messages.encode_start(request))
    return messages.decode_start(protocol.read_message(BytesIO(frame)))


def test_an_srgb_byte_image_arrives_as_stored_top_row_first(bpy, scene):
    """A byte (8-bit sRGB) image travels at its size with its stored values, its top row (the
    last of Blender's) first; with it, an empty prompt is no error."""
    rng = np.random.default_rng(3)
    pixels = rng.random((3, 5, 4))
    pixels[..., 3] = 1.0
    image = _image(bpy, "sketch", pixels, colorspace="sRGB")
    _add_image(scene.clipmesh, image, weight=0.5)
    scene.clipmesh.prompt = ""
    received = _received(bpy, [_sphere(bpy, "Ball")])

    assert received.prompt == ""
    (target,) = received.images
    assert target.image.shape == (3, 5, 3)  # (height, width) of the 5x3 image
    assert (target.label, target.weight) == ("sketch", 0.5)
    expected = pixels[::-1, :, :3]  # Blender's last row is the top
    np.testing.assert_allclose(target.image, expected, atol=BYTE / 2 + 1e-6)
    # Exactly the stored bytes, not a re-encoding of them.
    np.testing.assert_allclose(target.image, _stored(image)[::-1, :, :3], atol=1e-6)
    assert not received.negatives and not received.objects[0].images


def test_a_linear_float_image_arrives_srgb_encoded(bpy, scene, tmp_path):
    """A float image holds linear light: it arrives as its sRGB encoding, the closed form's
    and Blender's own (its 8-bit PNG through the Standard view), dark values included."""
    linear = np.array(
        [
            [[0.0, 0.001, 0.0031308, 1.0], [0.01, 0.05, 0.18, 1.0], [0.2, 0.5, 0.8, 1.0]],
            [[1.0, 0.9, 0.02, 1.0], [0.4, 0.004, 0.7, 1.0], [1.0, 1.0, 1.0, 1.0]],
        ]
    )
    image = _image(bpy, "render.exr", linear, float_buffer=True)
    assert image.is_float and image.colorspace_settings.name == "Linear Rec.709"
    _add_image(scene.clipmesh, image)
    scene.clipmesh.prompt = "a lamp"
    (target,) = _received(bpy, [_sphere(bpy, "Ball")]).images

    assert target.image.shape == (2, 3, 3)
    np.testing.assert_allclose(target.image, srgb_oetf(linear[::-1, :, :3]), atol=1e-5)
    blender = _blender_srgb(bpy, scene, image, tmp_path)[::-1, :, :3]
    np.testing.assert_allclose(target.image, blender, atol=BYTE)


def test_alpha_is_composited_over_white_and_a_float_image_is_premultiplied(bpy, scene, tmp_path):
    """A byte image's alpha is straight, a float image's premultiplied (as Blender keeps float
    buffers, and as its own PNG writer reads them): both arrive over white."""
    straight = np.array([[[0.2, 0.6, 1.0, 0.5], [0.8, 0.4, 0.0, 0.25]]])
    byte_image = _image(bpy, "cutout", straight, colorspace="sRGB")
    premultiplied = np.array([[[0.1, 0.25, 0.0, 0.5], [0.3, 0.3, 0.3, 1.0]]])
    float_image = _image(bpy, "cutout.exr", premultiplied, float_buffer=True)
    for image in (byte_image, float_image):
        _add_image(scene.clipmesh, image)
    scene.clipmesh.prompt = "a vase"
    by_byte, by_float = _received(bpy, [_sphere(bpy, "Ball")]).images

    alpha = straight[..., 3:]
    np.testing.assert_allclose(
        by_byte.image, straight[..., :3] * alpha + (1 - alpha), atol=BYTE / 2 + 1e-6
    )
    # Blender's PNG of the float image: straight sRGB colour and alpha, composited the same.
    saved = _blender_srgb(bpy, scene, float_image, tmp_path)
    alpha = saved[..., 3:]
    np.testing.assert_allclose(by_float.image, saved[..., :3] * alpha + (1 - alpha), atol=BYTE)
    np.testing.assert_allclose(  # and the closed form of straight colour = stored / alpha
        by_float.image[0, 0], srgb_oetf([0.2, 0.5, 0.0]) * 0.5 + 0.5, atol=1e-5
    )


@pytest.mark.parametrize(
    ("float_buffer", "colorspace", "linear"),
    [
        (False, "Linear Rec.709", True),  # bytes holding linear values
        (False, "Non-Color", False),  # data: as given
        (True, "Non-Color", False),
        (False, "Display P3", False),  # another display encoding: as given
    ],
)
def test_the_colour_space_decides_whether_values_are_encoded(
    bpy, scene, float_buffer, colorspace, linear
):
    values = np.array([[[0.0, 0.002, 0.25, 1.0], [0.5, 0.75, 1.0, 1.0]]])
    image = _image(bpy, "map", values, float_buffer=float_buffer, colorspace=colorspace)
    assert image.colorspace_settings.name == colorspace
    stored = _stored(image)[..., :3]  # bytes quantize; floats are kept
    target = _module("clipmesh_addon.image_targets").image_target(image)
    expected = srgb_oetf(stored) if linear else stored
    np.testing.assert_allclose(target.image, expected[::-1], atol=1e-5)


def test_object_images_and_negatives_reach_only_that_object(bpy, scene):
    """Each object's rows land in its own SceneObject, the scene's in the request, each
    negative row among the negatives; empty rows are skipped."""
    ball, stand = _sphere(bpy, "Ball"), _sphere(bpy, "Stand")
    red = _image(bpy, "red", np.tile([1.0, 0.0, 0.0, 1.0], (2, 2, 1)))
    blue = _image(bpy, "blue", np.tile([0.0, 0.0, 1.0, 1.0], (4, 3, 1)))
    props = ball.clipmesh
    _add_image(props, red, weight=2.0)
    _add_image(props, blue, weight=0.25, negative=True)
    props.image_targets.add()  # no image picked: skipped
    props.negative_prompt, props.negative_weight = "blurry", 0.5
    more = props.negative_prompts.add()
    more.text, more.weight = "text, watermark", 3.0
    props.negative_prompts.add()  # empty: skipped
    scene.clipmesh.prompt = "a ball on a stand"
    scene.clipmesh.negative_prompt = "ugly"
    _add_image(scene.clipmesh, blue, weight=1.5, negative=True)
    received = _received(bpy, [ball, stand])

    assert received.images == []
    assert [(t.text, t.weight) for t in received.negatives[:1]] == [("ugly", 1.0)]
    assert (received.negatives[1].label, received.negatives[1].weight) == ("blue", 1.5)
    by_name = {o.name: o for o in received.objects}
    ball_in, stand_in = by_name["Ball"], by_name["Stand"]
    (image,) = ball_in.images
    assert (image.label, image.weight, image.image.shape) == ("red", 2.0, (2, 2, 3))
    np.testing.assert_allclose(image.image, np.tile([1.0, 0.0, 0.0], (2, 2, 1)))
    texts = [(t.text, t.weight) for t in ball_in.negatives if t.text is not None]
    assert texts == [("blurry", 0.5), ("text, watermark", 3.0)]
    (pushed,) = [t for t in ball_in.negatives if t.image is not None]
    assert (pushed.label, pushed.weight, pushed.image.shape) == ("blue", 0.25, (4, 3, 3))
    assert stand_in.images == [] and stand_in.negatives == []
    assert ball_in.has_own_targets and not stand_in.has_own_targets


def _missing_file_image(bpy, tmp_path, name):
    """An image datablock whose file is gone (a .blend moved without its textures)."""
    path = tmp_path / f"{name}.png"
    source = _image(bpy, name + "-source", np.ones((2, 2, 4)))
    source.filepath_raw, source.file_format = str(path), "PNG"
    source.save()
    image = bpy.data.images.load(str(path))
    image.name = name
    os.remove(path)  # loaded lazily: its pixels are read at the first use
    return image, path


def test_an_image_whose_file_is_missing_is_a_start_error_naming_it(bpy, scene, tmp_path):
    scene_objects = _module("clipmesh_addon.scene_objects")
    scene_image, scene_path = _missing_file_image(bpy, tmp_path, "concept")
    object_image, _ = _missing_file_image(bpy, tmp_path, "detail")
    ball = _sphere(bpy, "Ball")
    _add_image(scene.clipmesh, scene_image)
    _add_image(ball.clipmesh, object_image, negative=True)
    with pytest.raises(scene_objects.StartError) as error:
        scene_objects.start_request(bpy.context, [ball])
    message = str(error.value)
    assert message.startswith("Cannot start: ")
    assert f"the scene: image 'concept' has no pixels: its file {str(scene_path)!r} is missing" in (
        message
    )
    assert "object 'Ball': image 'detail' has no pixels" in message
    # Without a reference image that reads, the empty prompt is not what is reported.
    assert "prompt" not in message


def test_an_empty_prompt_with_no_image_still_says_so(bpy, scene):
    scene_objects = _module("clipmesh_addon.scene_objects")
    scene.clipmesh.prompt = ""
    scene.clipmesh.negative_prompt = "blurry"  # a negative alone is no target
    with pytest.raises(scene_objects.StartError, match="the prompt is empty"):
        scene_objects.start_request(bpy.context, [_sphere(bpy, "Ball")])


def test_the_render_result_is_read_as_the_render_window_shows_it(bpy, scene):
    """The Render Result has no pixels in Python: it is saved through the scene's view (here
    Standard: the sRGB encoding) and read back; nothing of the detour is left behind."""
    image_targets = _module("clipmesh_addon.image_targets")
    colour = (0.18, 0.05, 0.6)
    world = bpy.data.worlds.new("violet")
    if world.node_tree is None:  # Blender 4.2; 5.0 always has one
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    background.inputs["Color"].default_value = (*colour, 1.0)
    background.inputs["Strength"].default_value = 1.0
    scene.world = world
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.engine = "CYCLES"
    # One sample of a plain background is exact; the denoiser would only smear it.
    scene.cycles.samples, scene.cycles.device, scene.cycles.use_denoising = 1, "CPU", False
    scene.render.resolution_x, scene.render.resolution_y = 8, 6
    scene.render.resolution_percentage = 100
    output = scene.render.image_settings  # the scene's own output: kept
    output.file_format, output.color_mode, output.color_depth = "OPEN_EXR", "RGB", "32"
    bpy.ops.render.render()
    result = next(i for i in bpy.data.images if i.type == "RENDER_RESULT")
    before = {i.name for i in bpy.data.images}

    target = image_targets.image_target(result, scene=scene)

    assert target.image.shape == (6, 8, 3)
    np.testing.assert_allclose(target.image, np.broadcast_to(srgb_oetf(colour), (6, 8, 3)),
                               atol=BYTE)  # fmt: skip
    assert {i.name for i in bpy.data.images} == before
    assert (output.file_format, output.color_mode, output.color_depth) == ("OPEN_EXR", "RGB", "32")
    # A scene never rendered has nothing to save: a message, not a traceback.
    unrendered = bpy.data.scenes.new("never rendered")
    with pytest.raises(ValueError, match=r"image 'Render Result' has no pixels yet.*render first"):
        image_targets.image_target(result, scene=unrendered)
    assert {i.name for i in bpy.data.images} == before


def test_the_add_and_remove_buttons_edit_the_named_owner(bpy, scene):
    ball = _sphere(bpy, "Ball")
    assert bpy.ops.clipmesh.target_add(kind="IMAGE") == {"FINISHED"}
    assert bpy.ops.clipmesh.target_add(owner="Ball", kind="IMAGE") == {"FINISHED"}
    assert bpy.ops.clipmesh.target_add(owner="Ball", kind="NEGATIVE_PROMPT") == {"FINISHED"}
    assert len(scene.clipmesh.image_targets) == 1 and len(scene.clipmesh.negative_prompts) == 0
    assert len(ball.clipmesh.image_targets) == 1 and len(ball.clipmesh.negative_prompts) == 1
    ball.clipmesh.negative_prompts[0].text = "blurry"
    assert bpy.ops.clipmesh.target_remove(owner="Ball", kind="NEGATIVE_PROMPT", index=0) == {
        "FINISHED"
    }
    assert len(ball.clipmesh.negative_prompts) == 0
    with pytest.raises(RuntimeError, match=r"No row 3 to remove: object 'Ball' has 1"):
        bpy.ops.clipmesh.target_remove(owner="Ball", kind="IMAGE", index=3)
    with pytest.raises(RuntimeError, match="No object named 'Gone'"):
        bpy.ops.clipmesh.target_add(owner="Gone", kind="IMAGE")
    assert len(ball.clipmesh.image_targets) == 1
