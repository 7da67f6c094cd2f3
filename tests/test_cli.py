"""The command lines: `python -m clipmesh limit-surface` (checked with Blender's OBJ importer)
and `python -m clipmesh.bench subdivision --json`."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from glb import read_glb
from gltf_validator import assert_valid
from PIL import Image

from clipmesh.geometry import LimitSurface, triangulate_loops
from clipmesh.io import read_obj

ROOT = Path(__file__).resolve().parents[1]

CUBE = ROOT / "tests" / "data" / "cube.obj"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


@pytest.mark.blender
def test_limit_surface_command_writes_what_blender_reads(tmp_path):
    import bpy

    source, out = CUBE, tmp_path / "cube_limit.obj"
    result = run("-m", "clipmesh", "limit-surface", str(source), "--levels", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "98 limit-surface vertices, 192 triangles" in result.stderr

    # What the file should hold, from the engine directly.
    cube = read_obj(source)
    tris = triangulate_loops(cube.loop_vertices, cube.loop_totals, cube.vertices)
    surface = LimitSurface(tris.faces, 8, 2, dtype=torch.float64)
    expected = surface(torch.from_numpy(cube.vertices)).numpy()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(out), forward_axis="Y", up_axis="Z")
    mesh = bpy.context.selected_objects[0].data
    positions = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", positions)
    assert len(mesh.vertices) == surface.n_points and len(mesh.polygons) == len(surface.faces)
    assert np.allclose(
        np.sort(positions.reshape(-1, 3), axis=0), np.sort(expected, axis=0), atol=1e-5
    )
    assert mesh.uv_layers, "the UVs were written"
    uvs = np.empty(len(mesh.loops) * 2)
    mesh.uv_layers[0].data.foreach_get("uv", uvs)
    assert uvs.min() >= 0.0 and uvs.max() <= 1.0 and len(np.unique(uvs.round(6))) > 4


def test_limit_surface_command_reports_bad_meshes(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 1 1 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n")
    result = run("-m", "clipmesh", "limit-surface", str(bad), "--out", str(tmp_path / "x.obj"))
    assert result.returncode == 2
    assert "edge (0, 1) is shared by 3 faces" in result.stderr
    assert "Traceback" not in result.stderr
    missing = run("-m", "clipmesh", "limit-surface", str(tmp_path / "none.obj"), "--out", "x.obj")
    assert missing.returncode == 2 and "No such file" in missing.stderr
    assert not (tmp_path / "x.obj").exists()


def test_read_obj_handles_negative_indices_and_reports_lines(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    mesh = read_obj(path)
    assert mesh.loop_vertices.tolist() == [0, 1, 2] and mesh.uvs is None
    path.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(ValueError, match=r"m.obj:3: index 7 is out of range"):
        read_obj(path)


def test_subdivision_benchmark_prints_its_json_schema():
    result = run(
        "-m", "clipmesh.bench", "subdivision", "--json", "--repeats", "3", "--large-segments", "40"
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    cases = [(r["case"], r["level"]) for r in report["results"]]
    assert cases == [("sphere600", k) for k in range(4)] + [("mesh50k", 1)]
    for row in report["results"]:
        assert {"case", "level", "vertices", "build_s", "apply_ms"} <= row.keys()
        assert row["build_s"] > 0 and row["apply_ms"] > 0
    assert report["results"][0]["vertices"] == 610
    assert report["threads"] == 1


def test_generate_writes_a_textured_result_and_resumes(tmp_path):
    """The whole command in-process, with the tiny model saved as a local weights file (the
    same loading path as real models): OBJ + MTL + PNG maps, a .glb the Khronos validator
    passes, config, preview, checkpoint."""
    from safetensors.torch import save_file
    from small_runs import small_run_flags
    from tiny_clip import TINY_MODEL_NAME, make_tiny_clip

    from clipmesh.__main__ import main

    model, _ = make_tiny_clip(seed=0)
    weights = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(weights))
    out = tmp_path / "run"
    args = [
        "generate",
        "--prompt",
        "a red cube",
        "--out",
        str(out),
        "--clip",
        f"{TINY_MODEL_NAME}:{weights}",
        *small_run_flags(checkpoint_every=2),
    ]
    assert main(args) == 0
    for name in (
        "sphere.obj",
        "sphere.mtl",
        "sphere_albedo.png",
        "sphere_normal.png",
        "sphere.glb",
        "config.json",
        "run.json",
        "preview.png",
        "checkpoint.pt",
    ):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["prompt"] == "a red cube" and config["iterations"] == 4
    first = (out / "sphere.obj").read_text()
    assert first.count("\nv ") == 642 and "mtllib sphere.mtl" in first
    report = assert_valid(out / "sphere.glb")
    assert report.counts == {"error": 0, "warning": 0, "info": 0, "hint": 0}, report.describe()
    # The template's alpha (0.85) has not left (0.5, 0.99] in 4 iterations: a mask, in the
    # .glb and in the MTL, whose map_d is the albedo's alpha binarized at the cutoff.
    (material,) = read_glb(out / "sphere.glb").doc["materials"]
    assert (material["alphaMode"], material["alphaCutoff"]) == ("MASK", 0.5)
    assert "map_d sphere_albedo.png" in (out / "sphere.mtl").read_text().splitlines()
    with Image.open(out / "sphere_albedo.png") as picture:
        assert set(np.unique(np.asarray(picture)[..., 3]).tolist()) <= {0, 255}
    # Resuming a finished run changes nothing.
    assert main(["generate", "--resume", str(out)]) == 0
    assert (out / "sphere.obj").read_text() == first
    # Resuming with --alpha blend exports the same result with its alpha blended.
    assert main(["generate", "--resume", str(out), "--alpha", "blend"]) == 0
    assert (out / "sphere.obj").read_text() == first
    assert_valid(out / "sphere.glb")
    (material,) = read_glb(out / "sphere.glb").doc["materials"]
    assert material["alphaMode"] == "BLEND" and "alphaCutoff" not in material
    assert "# alpha: blended (map_d)" in (out / "sphere.mtl").read_text().splitlines()


def test_generate_paints_a_mesh_and_keeps_its_geometry(tmp_path):
    """--paint: the maps are made, the mesh's vertices, faces and UVs come back as written."""
    from small_runs import small_run_flags

    from clipmesh.__main__ import main
    from clipmesh.geometry import uv_sphere
    from clipmesh.io import read_obj
    from clipmesh.io.obj import write_obj

    mesh = uv_sphere(12, 8)
    write_obj(
        tmp_path / "ball.obj", mesh.vertices, mesh.faces, uvs=mesh.uvs, uv_faces=mesh.uv_faces
    )
    out = tmp_path / "run"
    args = [
        "generate", "--prompt", "a red ball", "--paint", str(tmp_path / "ball.obj"),
        "--out", str(out), "--clip", _tiny_clip_flag(tmp_path), *small_run_flags(),
    ]  # fmt: skip
    assert main(args) == 0
    given, painted = read_obj(tmp_path / "ball.obj"), read_obj(out / "ball.obj")
    assert np.array_equal(painted.vertices, given.vertices)
    assert np.array_equal(painted.loop_vertices, given.loop_vertices)
    assert np.array_equal(painted.uvs, given.uvs)
    with Image.open(out / "ball_albedo.png") as picture:
        assert np.asarray(picture)[..., :3].std() > 0  # painted, not blank
    assert json.loads((out / "run.json").read_text())["painted"] == [
        str((tmp_path / "ball.obj").resolve())
    ]


def test_generate_without_the_weights_says_what_to_fetch_once(tmp_path):
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf"),
        "HF_HUB_CACHE": str(tmp_path / "hf" / "hub"),
    }
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "clipmesh",
            "generate",
            "--prompt",
            "a chair",
            "--preset",
            "draft",
            "--out",
            str(tmp_path / "out"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("Cannot load CLIP model 'ViT-B-32'") == 1, result.stderr
    assert "timm/vit_base_patch32_clip_224.openai" in result.stderr
    assert "Traceback" not in result.stderr and "Retry" not in result.stderr


def test_clip_specs_keep_hub_names_whole():
    from clipmesh.cli.generate import parse_clip_spec

    assert parse_clip_spec("ViT-B-32") == ("ViT-B-32", None)
    assert parse_clip_spec("ViT-L-14:laion2b_s32b_b82k") == ("ViT-L-14", "laion2b_s32b_b82k")
    assert parse_clip_spec("ViT-B-32:/w/model.safetensors") == ("ViT-B-32", "/w/model.safetensors")
    hub = "hf-hub:laion/CLIP-ViT-B-32-laion2B-s34B-b79K"
    assert parse_clip_spec(hub) == (hub, None)


def _generate_args(*options: str):
    import argparse

    from clipmesh.cli import generate

    parser = argparse.ArgumentParser(prog="clipmesh")
    generate.add_parser(parser.add_subparsers())
    return generate.config_from_args(parser.parse_args(["generate", *options]))


def test_generate_options_set_the_camera_framing():
    from clipmesh.optim.config import PRESETS

    offline = _generate_args("--preset", "offline")
    assert offline.distance == PRESETS["offline"]["distance"]
    assert offline.fov_deg == PRESETS["offline"]["fov_deg"]
    config = _generate_args("--preset", "offline", "--distance", "2.5", "4", "--fov", "20", "45")
    assert config.distance == (2.5, 4.0) and config.fov_deg == (20.0, 45.0)
    assert config.iterations == PRESETS["offline"]["iterations"]  # the rest is the preset's
    assert _generate_args("--fov", "50", "50").fov_deg == (50.0, 50.0)  # one value: MIN = MAX


def test_generate_options_choose_and_tune_the_guidance(tmp_path):
    default = _generate_args()
    assert (default.guidance, default.diffusion_model, default.view_prompts) == (
        "clip", "sd-1.5", True,
    )  # fmt: skip
    config = _generate_args(
        "--guidance", "clip+sds", "--diffusion", "sd-2.1-base", "--guidance-scale", "7.5",
        "--sds-weight", "0.5", "--sds-t-min", "0.05", "--sds-t-max", "0.9",
        "--sds-t-max-end", "0.3", "--no-view-prompts",
    )  # fmt: skip
    assert (config.guidance, config.diffusion_model) == ("clip+sds", "sd-2.1-base")
    assert (config.guidance_scale, config.sds_weight) == (7.5, 0.5)
    assert (config.sds_t_min, config.sds_t_max, config.sds_t_max_end) == (0.05, 0.9, 0.3)
    assert config.view_prompts is False and config.uses_clip and config.uses_sds
    # A folder is taken whole (the worker may run elsewhere); a hub id as it is.
    (tmp_path / "model").mkdir()
    folder = _generate_args("--guidance", "sds", "--diffusion", str(tmp_path / "model"))
    assert folder.diffusion_model == str((tmp_path / "model").resolve()) and not folder.uses_clip
    assert _generate_args("--diffusion", "org/model").diffusion_model == "org/model"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (("--distance", "6", "3"), "argument --distance: MIN must not exceed MAX, got 6 3"),
        (("--distance", "0", "3"), "argument --distance: MIN and MAX must be positive"),
        (("--distance", "-1", "3"), "argument --distance: MIN and MAX must be positive"),
        (("--fov", "30", "180"), "argument --fov: MAX must be below 180, got 180"),
        (("--fov", "nan", "60"), "argument --fov: MIN and MAX must be positive"),
        (("--fov", "30"), "argument --fov: expected 2 arguments"),
    ],
)
def test_a_bad_camera_range_is_a_usage_error(capsys, options, message):
    from clipmesh.__main__ import main

    with pytest.raises(SystemExit) as exit_info:
        main(["generate", "--prompt", "a cube", "--out", "unused", *options])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_generate_offline_never_downloads(tmp_path, monkeypatch, caplog):
    """``--offline`` means what the headless script's does (HF_HUB_OFFLINE=1): weights missing
    from the cache are an offline error at once, and nothing tries the network."""
    import socket

    from clipmesh.__main__ import main

    monkeypatch.setenv("HF_HUB_OFFLINE", "0")  # downloads allowed; restored after the test
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "hf"))
    attempts = []

    def connect(sock, address):
        attempts.append(address)
        raise OSError("no network in this test")

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect)
    out = tmp_path / "out"
    args = ["generate", "--offline", "--prompt", "a chair", "--preset", "draft", "--out", str(out)]
    with caplog.at_level(logging.ERROR, logger="clipmesh"):
        assert main(args) == 2
    assert attempts == []
    (error,) = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert "Cannot load CLIP model 'ViT-B-32'" in error
    assert "(HF_HUB_OFFLINE=1 is set)" in error


def _tiny_clip_flag(tmp_path: Path) -> str:
    """--clip's value for the tiny model saved as a local weights file."""
    from safetensors.torch import save_file
    from tiny_clip import TINY_MODEL_NAME, make_tiny_clip

    model, _ = make_tiny_clip(seed=0)
    weights = tmp_path / "tiny.safetensors"
    if not weights.exists():
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(weights))
    return f"{TINY_MODEL_NAME}:{weights}"


def test_generate_takes_reference_images_and_negatives_and_resumes_with_them(tmp_path, caplog):
    """An image alone (no --prompt), a text and an image negative with weights: the run logs
    what its views are scored against, run.json keeps the targets (absolute paths, weights
    written out), and --resume reads them back into the same scene."""
    from small_runs import small_run_flags

    from clipmesh.__main__ import main

    caplog.set_level(logging.INFO)
    grey16 = (np.arange(24 * 32).reshape(24, 32) * 80).astype(np.uint16)
    Image.fromarray(grey16).save(tmp_path / "concept.png")  # a 16-bit grey reference
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 255, 128
    Image.fromarray(rgba).save(tmp_path / "avoid:2.png")  # a name that ends like a weight
    out = tmp_path / "run"
    args = ["generate", "--image", str(tmp_path / "concept.png") + ":0.5", "--negative",
            "blurry:2", "--negative-image", str(tmp_path / "avoid:2.png") + ":1.5",
            "--out", str(out), "--clip", _tiny_clip_flag(tmp_path),
            *small_run_flags(checkpoint_every=2)]  # fmt: skip
    assert main(args) == 0
    assert (out / "sphere.glb").is_file() and (out / "preview.png").is_file()
    saved = json.loads((out / "run.json").read_text())
    assert saved["prompt"] == ""
    assert saved["targets"] == {
        "images": [f"{tmp_path / 'concept.png'}:0.5"],
        "negatives": ["blurry:2.0"],
        "negative_images": [f"{tmp_path / 'avoid:2.png'}:1.5"],
    }
    described = "toward image concept.png (32x24) x0.5; away from 'blurry' x2, image avoid:2.png"
    assert any(described in r.getMessage() for r in caplog.records)
    caplog.clear()
    assert main(["generate", "--resume", str(out)]) == 0
    assert any(described in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--image", "missing.png"], f"reference image '{ROOT / 'missing.png'}' does not exist"),
        (["--image", "tests/data/cube.obj"], f"cannot read '{CUBE}' as an image"),
        (["--prompt", "a", "--negative", "red:nan"], "the weight 'nan' is not a finite number"),
        (["--prompt", "a", "--negative", "red:0"], "the weight '0' is not a finite number"),
        (["--prompt", "a", "--image", "x.png:-1"], "the weight '-1' is not a finite number"),
        (["--prompt", "a", "--negative", ":2"], "--negative ':2' is empty"),
        ([], "--prompt (or --image) and --out are needed"),
    ],
)
def test_a_bad_image_or_weight_stops_before_anything_is_written(
    tmp_path, caplog, monkeypatch, flags, message
):
    from clipmesh.__main__ import main

    monkeypatch.chdir(ROOT)
    out = tmp_path / "never"
    assert main(["generate", *flags, "--out", str(out)]) == 2
    assert any(message in r.getMessage() for r in caplog.records), caplog.text
    assert not out.exists()
