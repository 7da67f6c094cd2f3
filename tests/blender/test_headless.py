"""scripts/generate.py: a whole headless run with plain Python and the bpy module.

The script runs in a subprocess of this interpreter (the bpy module), with the tiny model and
the main environment's worker; its .blend is read back here and its .glb re-imported with
Blender's own glTF importer, the reference for what a game engine would load. Its arguments
and how they land on the scene's settings are checked in-process, against the engine's presets.
"""

import importlib
import importlib.util
import re
import subprocess
import sys

import numpy as np
import pytest
from extension import ROOT

EXT_NAME = "clipmesh_extension_headless_test"
REGISTER = True
pytestmark = pytest.mark.blender


@pytest.fixture
def scene_file(bpy, tmp_path):
    """A .blend with a sphere to optimize and a cube for context."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, location=(0, 0, 0.5))
    bpy.context.view_layer.objects.active.name = "Ball"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, -1))
    bpy.context.view_layer.objects.active.name = "Stand"
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def _generate(scene_file, tiny_model, worker_python, tmp_path, *extra):
    command = [
        sys.executable,
        str(ROOT / "scripts" / "generate.py"),
        "--scene", str(scene_file),
        "--prompt", "a red ball",
        "--iterations", "4", "--batch", "2", "--render-res", "32", "--texture-res", "16",
        "--update-every", "2", "--device", "cpu",
        "--clip", tiny_model,
        "--python", worker_python,
        "--offline",
        *extra,
    ]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)


@pytest.mark.slow
def test_headless_run_writes_the_blend_and_a_glb_blender_reads_back(
    bpy, extension, scene_file, tiny_model, worker_python, tmp_path
):
    out, glb = tmp_path / "out" / "result.blend", tmp_path / "out" / "result.glb"
    preview = tmp_path / "out" / "result.png"
    result = _generate(
        scene_file, tiny_model, worker_python, tmp_path,
        "--objects", "Ball", "--frozen", "Stand", "--out", str(out), "--glb", str(glb),
        "--preview", str(preview),
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Finished after 4 iterations" in result.stdout
    assert out.is_file() and glb.is_file()

    image = bpy.data.images.load(str(preview))
    assert tuple(image.size) == (256, 256)
    rgb = np.empty(256 * 256 * 4, np.float32)
    image.pixels.foreach_get(rgb)
    rgb = rgb.reshape(256, 256, 4)[..., :3]
    background = rgb[-1, 0]  # the top-left corner: the grey world
    assert (np.abs(rgb - background).max(-1) > 0.05).mean() > 0.05  # the objects are in view

    bpy.ops.wm.open_mainfile(filepath=str(out))
    ball = bpy.data.objects["Ball"]
    assert ball.clipmesh.original_mesh is not None and ball.data != ball.clipmesh.original_mesh
    vertices = len(ball.data.vertices)
    images = {n.image.name for n in ball.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"}
    assert len(images) == 2
    assert all(bpy.data.images[name].packed_file is not None for name in images)
    stand = bpy.data.objects["Stand"]
    assert stand.clipmesh.original_mesh is None and len(stand.data.vertices) == 8

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(glb), merge_vertices=True)
    imported = [o for o in bpy.data.objects if o.type == "MESH"]
    assert [o.name for o in imported] == ["Ball"]
    assert len(imported[0].data.vertices) == vertices
    material = imported[0].data.materials[0]
    nodes = material.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    assert bsdf.inputs["Base Color"].is_linked
    normal_map = bsdf.inputs["Normal"].links[0].from_node
    assert normal_map.type == "NORMAL_MAP"
    textures = [n.image for n in nodes if n.type == "TEX_IMAGE"]
    assert len(textures) == 2 and all(t.size[0] == 16 for t in textures)
    pixels = np.empty(16 * 16 * 4, np.float32)
    textures[0].pixels.foreach_get(pixels)
    assert pixels.reshape(-1, 4)[:, :3].std() > 1e-3  # a real texture, not a blank


def _vertices(obj) -> np.ndarray:
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


@pytest.mark.slow
def test_headless_mixed_scene_by_score_distillation(
    bpy, extension, tiny_model, tiny_diffusion, worker_python, tmp_path
):
    """An optimized ball with a prompt of its own and a painted box, both by SDS (a tiny
    random Stable-Diffusion-architecture model), on a frozen floor: the box and the floor keep
    their meshes exactly, the box gets painted maps."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, location=(0, 0, 0.5))
    bpy.context.view_layer.objects.active.name = "Ball"
    bpy.data.objects["Ball"].clipmesh.prompt = "a red apple"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(1.5, 0, 0))
    bpy.context.view_layer.objects.active.name = "Box"
    bpy.ops.mesh.primitive_plane_add(size=6.0, location=(0, 0, -1))
    bpy.context.view_layer.objects.active.name = "Floor"
    scene = tmp_path / "mixed.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene))
    before = {name: _vertices(bpy.data.objects[name]) for name in ("Box", "Floor")}
    out = tmp_path / "out" / "mixed.blend"
    result = _generate(
        scene, tiny_model, worker_python, tmp_path,
        "--objects", "Ball", "--paint", "Box", "--frozen", "Floor", "--out", str(out),
        "--guidance", "sds", "--diffusion", tiny_diffusion,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    for name, vertices in before.items():
        assert np.array_equal(_vertices(bpy.data.objects[name]), vertices), name
    assert bpy.data.objects["Floor"].clipmesh.original_mesh is None
    box = bpy.data.objects["Box"]
    nodes = box.data.materials[0].node_tree.nodes
    images = [n.image for n in nodes if n.type == "TEX_IMAGE"]
    assert images and all(image.packed_file is not None for image in images)
    ball = bpy.data.objects["Ball"]
    assert ball.clipmesh.original_mesh is not None and ball.data != ball.clipmesh.original_mesh


@pytest.mark.slow
def test_headless_run_guided_by_a_reference_image_alone_finishes(
    bpy, scene_file, tiny_model, worker_python, tmp_path
):
    """An empty prompt, a reference image and negatives: the worker takes the start message
    and runs to the end."""
    reference = _png(bpy, tmp_path / "reference.png", (0.9, 0.2, 0.1, 1.0), size=(8, 8))
    out = tmp_path / "guided.blend"
    result = _generate(
        scene_file, tiny_model, worker_python, tmp_path,
        "--prompt", "", "--image", f"{reference}:0.5", "--negative", "blurry",
        "--negative", "low detail:2", "--negative-image", f"{reference}:0.25",
        "--objects", "Ball", "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Finished after 4 iterations" in result.stdout
    assert out.is_file()


@pytest.mark.slow
def test_headless_run_names_a_missing_object_and_exits_2(
    scene_file, tiny_model, worker_python, tmp_path
):
    result = _generate(
        scene_file, tiny_model, worker_python, tmp_path,
        "--objects", "Nope", "--out", str(tmp_path / "x.blend"),
    )  # fmt: skip
    assert result.returncode == 2
    assert "'Nope'" in result.stderr
    assert not (tmp_path / "x.blend").exists()


@pytest.mark.slow
def test_headless_failure_exits_nonzero_with_the_reason(
    scene_file, tiny_model, worker_python, tmp_path
):
    result = _generate(
        scene_file, "local-dir:" + str(tmp_path / "no-such-model"), worker_python, tmp_path,
        "--objects", "Ball", "--out", str(tmp_path / "x.blend"),
    )  # fmt: skip
    assert result.returncode == 1, result.stdout + result.stderr
    assert "Generation failed" in result.stderr and "no-such-model" in result.stderr


@pytest.fixture(scope="module")
def script(extension):
    """scripts/generate.py as a module (its main() does not run)."""
    spec = importlib.util.spec_from_file_location(
        "clipmesh_generate_script", ROOT / "scripts" / "generate.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_options_land_on_the_scene_settings(bpy, extension, script):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    assert script.engine_presets() is config.PRESETS  # the enabled (here: the test's) extension
    bpy.ops.wm.read_factory_settings(use_empty=True)
    settings = bpy.context.scene.clipmesh
    argv = ["generate.py", "--prompt", "a red cube", "--out", "x.blend", "--preset", "offline"]
    script.configure(settings, script.parse_args(argv, config.PRESETS), config)
    offline = config.preset("offline")
    assert settings.preset == "offline"
    assert (settings.iterations, settings.batch, settings.render_res) == (
        offline.iterations,
        offline.batch,
        offline.render_res,
    )
    assert tuple(settings.camera_distance) == pytest.approx(offline.distance)
    assert tuple(settings.camera_fov) == pytest.approx(offline.fov_deg)
    assert (settings.clip_model, settings.clip_tag) == ("offline-shapes", "")
    assert settings.alpha == "AUTO"
    argv += ["--distance", "2.5", "4", "--fov", "20", "45", "--clip", "ViT-B-32:openai"]
    argv += ["--alpha", "blend"]
    script.configure(settings, script.parse_args(argv, config.PRESETS), config)
    assert settings.alpha == "BLEND"
    assert tuple(settings.camera_distance) == (2.5, 4.0)
    assert tuple(settings.camera_fov) == (20.0, 45.0)
    assert (settings.clip_model, settings.clip_tag) == ("ViT-B-32", "openai")


def test_the_guidance_method_options_land_on_the_scene_settings(bpy, extension, script, tmp_path):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    settings = bpy.context.scene.clipmesh
    argv = ["generate.py", "--prompt", "a red cube", "--out", "x.blend"]
    script.configure(settings, script.parse_args(argv, config.PRESETS), config)
    assert (settings.guidance, settings.diffusion_model) == ("clip", "sd-1.5")
    (tmp_path / "sd").mkdir()
    argv += ["--guidance", "sds", "--diffusion", str(tmp_path / "sd"), "--guidance-scale", "30"]
    script.configure(settings, script.parse_args(argv, config.PRESETS), config)
    assert (settings.guidance, settings.guidance_scale) == ("sds", 30.0)
    assert settings.diffusion_model == str((tmp_path / "sd").resolve())
    argv[-3] = "org/model"  # a hub id stays as it is
    script.configure(settings, script.parse_args(argv, config.PRESETS), config)
    assert settings.diffusion_model == "org/model"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (("--distance", "6", "3"), "argument --distance: MIN must not exceed MAX, got 6 3"),
        (("--distance", "0", "3"), "argument --distance: MIN and MAX must be positive"),
        (("--fov", "30", "180"), "argument --fov: MAX must be below 180, got 180"),
        (("--fov", "30"), "argument --fov: expected 2 arguments"),
        (("--preset", "fast"), "argument --preset: invalid choice: 'fast'"),
        (
            ("--image", "a.png:nan"),
            "argument --image: image 'a.png:nan': the weight 'nan' is not a finite number above 0",
        ),
        (
            ("--negative", "blurry:-1"),
            "argument --negative: negative 'blurry:-1': the weight '-1' is not a finite number",
        ),
        (("--negative-image", "b.png:inf"), "argument --negative-image: image 'b.png:inf'"),
    ],
)
def test_bad_options_are_usage_errors(extension, script, capsys, options, message):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    argv = ["generate.py", "--prompt", "x", "--out", "x.blend", *options]
    with pytest.raises(SystemExit) as exit_info:
        script.parse_args(argv, config.PRESETS)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_the_prompt_may_be_left_out_only_with_an_image(extension, script, capsys):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    args = script.parse_args(["generate.py", "--image", "ref.png", "--out", "x"], config.PRESETS)
    assert args.prompt is None and args.image == [("ref.png", 1.0)]
    with pytest.raises(SystemExit) as exit_info:
        script.parse_args(["generate.py", "--negative", "blurry", "--out", "x"], config.PRESETS)
    assert exit_info.value.code == 2
    assert "give a --prompt, an --image, or both" in capsys.readouterr().err


def _png(bpy, path, rgba, size=(3, 2)):
    """An 8-bit PNG at ``path`` of one colour, written by Blender."""
    image = bpy.data.images.new(path.stem, *size, alpha=True)
    image.pixels.foreach_set(np.tile(np.asarray(rgba, np.float32), size[0] * size[1]))
    image.filepath_raw, image.file_format = str(path), "PNG"
    image.save()
    bpy.data.images.remove(image)
    return path


def test_the_guidance_options_reach_the_start_request(bpy, extension, script, tmp_path):
    """--image, --negative (repeated) and --negative-image land on the scene's rows, and the
    request Generate builds from them carries them to the worker, weights and pixels."""
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ref = _png(bpy, tmp_path / "ref.png", (1.0, 0.0, 0.0, 1.0), size=(4, 3))
    bad = _png(bpy, tmp_path / "bad.png", (0.0, 0.0, 1.0, 1.0))
    argv = [
        "generate.py", "--out", "x.blend", "--image", f"{ref}:0.5", "--negative", "blurry",
        "--negative", "style: baroque:2", "--negative-image", str(bad), "--image", str(ref),
    ]  # fmt: skip
    args = script.parse_args(argv, config.PRESETS)
    settings = bpy.context.scene.clipmesh
    settings.negative_prompt = "from the .blend"  # replaced by the command line's
    script.configure(settings, args, config)
    script.set_guidance(settings, args)
    assert settings.prompt == ""
    assert (settings.negative_prompt, settings.negative_weight) == ("blurry", 1.0)
    assert [(r.text, r.weight) for r in settings.negative_prompts] == [("style: baroque", 2.0)]
    assert [(r.image.name, r.weight, r.negative) for r in settings.image_targets] == [
        ("ref.png", 0.5, False), ("ref.png", 1.0, False), ("bad.png", 1.0, True)
    ]  # fmt: skip
    assert settings.image_targets[0].image == settings.image_targets[1].image  # loaded once

    bpy.ops.clipmesh.add_template()
    request = scene_objects.start_request(bpy.context, [bpy.context.view_layer.objects.active])
    assert request.prompt == ""
    assert [(t.label, t.weight, t.image.shape) for t in request.images] == [
        ("ref.png", 0.5, (3, 4, 3)), ("ref.png", 1.0, (3, 4, 3))
    ]  # fmt: skip
    np.testing.assert_allclose(request.images[0].image, np.tile([1.0, 0.0, 0.0], (3, 4, 1)))
    texts = [(t.text, t.weight) for t in request.negatives if t.text is not None]
    assert texts == [("blurry", 1.0), ("style: baroque", 2.0)]
    (pushed,) = [t for t in request.negatives if t.image is not None]
    assert pushed.label == "bad.png" and pushed.image.shape == (2, 3, 3)


def test_guidance_the_command_line_does_not_name_stays_as_the_blend_has_it(
    bpy, extension, script, tmp_path
):
    """Only --negative given: the .blend's image rows stay; only --image given: its negative
    prompts stay."""
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    settings = bpy.context.scene.clipmesh
    kept = bpy.data.images.load(str(_png(bpy, tmp_path / "kept.png", (0.0, 1.0, 0.0, 1.0))))
    settings.image_targets.add().image = kept
    settings.negative_prompt, settings.negative_weight = "from the .blend", 2.0
    args = script.parse_args(["generate.py", "--prompt", "x", "--out", "x", "--negative", "red"],
                             config.PRESETS)  # fmt: skip
    script.set_guidance(settings, args)
    assert [r.image for r in settings.image_targets] == [kept]
    assert settings.negative_prompt == "red"
    settings.negative_prompt, settings.negative_weight = "from the .blend", 2.0
    new = _png(bpy, tmp_path / "new.png", (1.0, 0.0, 0.0, 1.0))
    args = script.parse_args(["generate.py", "--out", "x", "--image", str(new)], config.PRESETS)
    script.set_guidance(settings, args)
    assert [r.image.name for r in settings.image_targets] == ["new.png"]
    assert (settings.negative_prompt, settings.negative_weight) == ("from the .blend", 2.0)


def test_an_image_file_that_cannot_be_read_is_named(bpy, extension, script, tmp_path):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    settings = bpy.context.scene.clipmesh
    (tmp_path / "notes.png").write_text("not an image")
    _png(bpy, tmp_path / "ok.png", (1.0, 1.0, 1.0, 1.0))
    cases = {
        ("--image", str(tmp_path / "missing.png")): "--image '{}': no such file",
        ("--negative-image", str(tmp_path / "notes.png")): "--negative-image '{}': not an image",
        ("--image", f"{tmp_path / 'ok.png'}:0.001"): "--image '{}': the weight 0.001 is below",
    }
    images = len(bpy.data.images)
    for (flag, spec), message in cases.items():
        args = script.parse_args(["generate.py", "--prompt", "x", "--out", "x", flag, spec],
                                 config.PRESETS)  # fmt: skip
        path = spec.rsplit(":", 1)[0] if spec.endswith(":0.001") else spec
        with pytest.raises(ValueError, match="^" + re.escape(message.format(path))):
            script.set_guidance(settings, args)
    assert len(bpy.data.images) == images  # the unreadable file's datablock is not left over


def test_a_missing_image_file_exits_2_before_anything_runs(tmp_path):
    """The script itself: the message on stderr, exit code 2, no worker started, no file."""
    out = tmp_path / "x.blend"
    command = [
        sys.executable, str(ROOT / "scripts" / "generate.py"), "--image", "nowhere.png:2",
        "--out", str(out), "--python", str(tmp_path / "no-such-python"),
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "error: --image 'nowhere.png': no such file" in result.stderr
    assert not out.exists()


# The script run as Blender runs it (as __main__), with --help: it stops after parsing.
HELP = """
import runpy, sys
sys.argv = [sys.argv[1], "--help"]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as end:
    print("exit", end.code, "torch" in sys.modules)
"""


def test_the_script_offers_the_engine_presets_without_torch(tmp_path):
    """With no extension enabled, the script reads the engine's presets from its folder's
    copy of the extension (pure Python, no torch) before anything else runs."""
    script_path = str(ROOT / "scripts" / "generate.py")
    result = subprocess.run(
        [sys.executable, "-c", HELP, script_path],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("exit 0 False"), result.stdout + result.stderr
    assert "{draft,offline,paper,standard}" in result.stdout
    assert "--distance MIN MAX" in result.stdout and "--fov MIN MAX" in result.stdout
