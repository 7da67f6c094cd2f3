"""Reference images and negatives as data (clipmesh/targets.py, clipmesh/io/images.py):
checks of a Target, any image prepared as CLIP's input once, files read at their depth.

References: the exact area mean (and PIL's box filter at whole factors) for the shrink,
Blender's colour management (``mathutils.Color``) for the sRGB encoding, and the closed forms
of each conversion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from clipmesh.io import images as image_files
from clipmesh.io.images import read_image
from clipmesh.targets import (
    MAX_IMAGE_SIDE,
    Target,
    parse_weighted,
    prepare_image,
    shrink_image,
    srgb_from_linear,
)


def test_the_area_shrink_is_the_exact_area_mean_and_pils_box_at_whole_factors():
    rng = np.random.default_rng(0)
    # 25 x 15 -> 10 x 6, a factor of 2.5: each output pixel averages 2.5 x 2.5 inputs, which
    # on the grid upsampled twice (every pixel repeated 2 x 2) are whole 5 x 5 blocks.
    image = rng.random((25, 15, 3)).astype(np.float32)
    ours = shrink_image(image, max_side=10)
    doubled = image.repeat(2, axis=0).repeat(2, axis=1)
    exact = doubled.reshape(10, 5, 6, 5, 3).mean(axis=(1, 3))
    assert ours.shape == (10, 6, 3) and np.abs(ours - exact).max() < 1e-6
    # Above MAX_IMAGE_SIDE at a whole factor: PIL's box filter is the same area mean.
    wide = rng.random((4, 2 * MAX_IMAGE_SIDE, 3)).astype(np.float32)
    ours = shrink_image(wide)
    assert ours.shape == (2, MAX_IMAGE_SIDE, 3)
    for c in range(3):
        channel = Image.fromarray(np.ascontiguousarray(wide[..., c]), mode="F")
        theirs = np.asarray(channel.resize((MAX_IMAGE_SIDE, 2), Image.Resampling.BOX))
        assert np.abs(ours[..., c] - theirs).max() < 1e-6
    small = rng.random((20, 30, 4)).astype(np.float32)
    assert shrink_image(small) is small  # within the limit: untouched


def test_the_srgb_encoding_is_blenders():
    pytest.importorskip("bpy")
    from mathutils import Color

    values = np.array([0.0, 0.001, 0.0031308, 0.01, 0.18, 0.5, 0.9, 1.0])
    ours = srgb_from_linear(values)
    blender = [Color((v, v, v)).from_scene_linear_to_srgb()[0] for v in values]
    assert np.abs(ours - np.array(blender)).max() < 1e-4
    assert srgb_from_linear(np.array([-1.0, 3.0])) == pytest.approx([0.0, 1.0])  # clipped first


@pytest.mark.parametrize(
    ("pixels", "expected"),
    [
        (np.full((2, 3), 51, np.uint8), 0.2),  # grey: replicated
        (np.full((2, 3, 1), 13107, np.uint16), 0.2),  # 16-bit: /65535
        (np.full((2, 3, 3), 0.2, np.float32), 0.2),
        (np.ones((2, 3), bool), 1.0),
        (np.dstack([np.full((2, 3), 0.2), np.full((2, 3), 0.5)]), 0.6),  # grey + alpha
        (np.dstack([np.full((2, 3, 3), 0.2), np.zeros((2, 3))]), 1.0),  # transparent: white
    ],
)
def test_any_image_becomes_rgb_srgb_in_unit_range(pixels, expected):
    prepared = prepare_image(pixels)
    assert prepared.shape == (2, 3, 3) and prepared.dtype == np.float32
    assert np.allclose(prepared, expected, atol=1e-6)


def test_linear_pixels_are_encoded_once_and_rows_stay_in_order():
    linear = np.zeros((2, 1, 3), np.float32)
    linear[0], linear[1] = 0.18, 2.0  # the top row; a highlight above 1
    prepared = prepare_image(linear, linear=True)
    assert prepared[0, 0, 0] == pytest.approx(1.055 * 0.18 ** (1 / 2.4) - 0.055, abs=1e-6)
    assert prepared[1, 0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("pixels", "message"),
    [
        (np.zeros((4, 4, 5)), "1 to 4 channels"),
        (np.zeros((4,)), "1 to 4 channels"),
        (np.zeros((0, 4, 3)), "has no pixels"),
        (np.zeros((4, 4, 3), np.int32), "of type int32"),
        (np.full((4, 4, 3), np.nan), "non-finite"),
    ],
)
def test_what_is_no_image_is_refused_by_name(pixels, message):
    with pytest.raises(ValueError, match=f"image 'x.png'.*{message}"):
        prepare_image(pixels, label="x.png")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({}, "give a text or an image"),
        ({"text": "a", "image": np.zeros((1, 1, 3))}, "give a text or an image"),
        ({"text": "  "}, "the text is empty"),
        ({"text": "a", "weight": 0}, "finite number above 0"),
        ({"text": "a", "weight": -1.0}, "finite number above 0"),
        ({"text": "a", "weight": math.inf}, "finite number above 0"),
        ({"text": "a", "weight": math.nan}, "finite number above 0"),
        ({"text": "a", "weight": 1e308}, r"finite number above 0 and at most 1000, got 1e\+308"),
        ({"text": "a", "weight": True}, "finite number above 0"),
        ({"text": "a", "weight": "2"}, "finite number above 0"),
        ({"image": np.zeros((4, 4))}, r"\[H,W,3\] RGB array"),
        ({"image": np.zeros((2, MAX_IMAGE_SIDE + 1, 3))}, "over 1024 pixels a side"),
        ({"image": np.full((2, 2, 3), 1.5)}, r"finite values in \[0, 1\]"),
    ],
)
def test_a_target_refuses_what_it_cannot_be(changes, message):
    with pytest.raises(ValueError, match=message):
        Target(**changes)


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("red", ("red", 1.0)),
        ("red:2", ("red", 2.0)),
        ("red:0.25", ("red", 0.25)),
        ("style: baroque", ("style: baroque", 1.0)),
        ("C:\\art\\concept.png", ("C:\\art\\concept.png", 1.0)),
        ("C:\\art\\concept.png:3", ("C:\\art\\concept.png", 3.0)),
        ("a:b:1e-1", ("a:b", 0.1)),
    ],
)
def test_value_and_weight_read_from_the_last_colon(spec, expected):
    assert parse_weighted(spec) == expected


@pytest.mark.parametrize("spec", ["red:nan", "red:inf", "red:-1", "red:0", ":1", " "])
def test_a_weight_that_is_no_finite_positive_number_is_an_error(spec):
    with pytest.raises(ValueError, match="--negative"):
        parse_weighted(spec, "--negative")


def test_files_are_read_at_their_depth_with_alpha_over_white(tmp_path):
    grey16 = (np.arange(6 * 8).reshape(6, 8) * 1000).astype(np.uint16)
    Image.fromarray(grey16).save(tmp_path / "grey16.png")
    got = read_image(tmp_path / "grey16.png")
    assert np.allclose(got, (grey16 / 65535)[..., None].repeat(3, -1), atol=1e-6)

    palette = Image.new("P", (4, 2))
    palette.putpalette([255, 0, 0, 0, 0, 255] + [0] * 762)
    palette.putpixel((0, 0), 1)
    palette.info["transparency"] = 0  # index 0 (red) transparent: white
    palette.save(tmp_path / "palette.png", transparency=0)
    got = read_image(tmp_path / "palette.png")
    assert np.allclose(got[0, 0], [0, 0, 1]) and np.allclose(got[1, 1], [1, 1, 1])

    Image.new("CMYK", (3, 3), (0, 255, 255, 0)).save(tmp_path / "cmyk.jpg")
    got = read_image(tmp_path / "cmyk.jpg")
    assert got.shape == (3, 3, 3) and got[..., 0].min() > 0.9 and got[..., 1:].max() < 0.1

    int32 = np.array([[0, 255], [32768, 65535]], dtype=np.int32)  # PIL's mode "I" (TIFF)
    Image.fromarray(int32).save(tmp_path / "int32.tif")
    with Image.open(tmp_path / "int32.tif") as opened:
        assert opened.mode == "I"
    got = read_image(tmp_path / "int32.tif")
    assert np.allclose(got[..., 0], int32 / 65535, atol=1e-6)  # 16-bit values, 255 stays dark

    Image.new("RGB", (3000, 30), (0, 128, 255)).save(tmp_path / "wide.png")
    got = read_image(tmp_path / "wide.png")
    assert got.shape == (10, 1024, 3)  # shrunk, not refused
    assert np.allclose(got[0, 0], [0, 128 / 255, 1], atol=1e-6)


def test_missing_unreadable_and_absurd_files_are_errors_naming_them(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match=r"'.*nothere\.png' does not exist"):
        read_image(tmp_path / "nothere.png")
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(ValueError, match=r"cannot read '.*notes\.png' as an image"):
        read_image(tmp_path / "notes.png")
    Image.new("RGB", (64, 64)).save(tmp_path / "big.png")
    monkeypatch.setattr(image_files, "MAX_PIXELS", 1000)
    with pytest.raises(ValueError, match="64x64, over 1000 pixels: too large to read"):
        read_image(tmp_path / "big.png")
