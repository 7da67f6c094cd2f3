"""The quality benchmark's plumbing (clipmesh/bench/quality.py), on a few iterations: its
prompts cover the vocabulary, its JSON has its keys and consistent counts, the command prints
JSON alone on stdout, and the torch flags it sets are restored. The figures themselves are
measured by ``python -m clipmesh.bench quality --json`` (docs/BENCHMARKS.md)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from clipmesh.bench import quality
from clipmesh.bench.__main__ import main
from clipmesh.guidance.shipped import COLOURS, SHAPES, caption, classes

#: A new user's default scene in Blender, rendered by tools/render_blender_shapes.py.
DEFAULT_SCENE = Path(__file__).resolve().parent / "data" / "blender_default.npz"

#: The end-to-end test's prompts (tests/test_end_to_end.py), which the benchmark avoids.
END_TO_END_PROMPTS = {
    "a red cube",
    "a blue cylinder",
    "a yellow cone",
    "a green pyramid",
    "a purple cube",
    "a red cylinder",
    "a blue pyramid",
}
COUNTS = ("caption_right", "shape_right", "colour_right")


def test_the_prompts_are_every_shape_twice_none_of_the_end_to_end_tests():
    assert len(quality.PROMPTS) == 12
    assert Counter(shape for shape, _ in quality.PROMPTS) == dict.fromkeys(SHAPES, 2)
    assert [shape for shape, _ in quality.PROMPTS[:6]] == list(SHAPES)  # --prompts 6: one each
    assert all(colour in COLOURS for _, colour in quality.PROMPTS)
    prompts = {caption(*p) for p in quality.PROMPTS}
    assert len(prompts) == 12 and not prompts & END_TO_END_PROMPTS


def _check(result: dict, n: int) -> None:
    assert result["benchmark"] == "quality"
    assert result["n"] == n == len(result["prompts"])
    for key in COUNTS:
        assert 0 <= result[key] <= n
        assert result[key] == sum(row[key] for row in result["prompts"])
    assert result["caption_right"] <= result["colour_right"]
    assert result["seconds"] > 0 and result["threads"] == 1
    pairs = zip(result["prompts"], quality.PROMPTS[:n], strict=True)
    for seed, (row, (shape, colour)) in enumerate(pairs):
        assert row["prompt"] == caption(shape, colour) and row["seed"] == seed
        assert caption(row["picked_shape"], row["picked_colour"]) == row["picked_caption"]
        assert row["picked_caption"] == row["top3"][0]
        assert set(row["chamfer"]) == set(SHAPES) and row["closest_shape"] in SHAPES
        assert row["caption_right"] == (row["picked_caption"] == row["prompt"])
        assert row["colour_right"] == (row["picked_colour"] == colour)
        assert row["shape_right"] == (row["closest_shape"] == shape)
        assert (row["prompt_caption_rank"] == 1) >= row["caption_right"]


def test_a_short_run_reports_consistent_counts_and_restores_the_flags():
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    result = quality.run(prompts=2, iterations=2)
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic
    _check(result, 2)
    assert result["settings"]["iterations"] == 2
    json.dumps(result)  # serialisable as it is


def test_the_command_prints_json_alone_on_stdout(capsys):
    assert main(["quality", "--json", "--prompts", "1", "--iterations", "1"]) == 0
    out = capsys.readouterr().out
    result = json.loads(out)  # nothing else on stdout
    _check(result, 1)


def test_references_are_each_prompts_own_render_and_the_run_has_no_text(monkeypatch):
    images = quality.reference_images(DEFAULT_SCENE)
    assert set(images) == set(classes())  # every class of the vocabulary has its render
    with np.load(DEFAULT_SCENE) as data:
        first_red_cube = list(data["labels"]).index(classes().index(("cube", "red")))
        expected = data["images"][first_red_cube] / np.float32(255)
    assert np.array_equal(images["cube", "red"], expected)

    seen = []
    real_run = quality.end_to_end_run

    def spy(prompt, seed, **kwargs):
        seen.append((prompt, kwargs["images"]))
        return real_run(prompt, seed, **kwargs)

    monkeypatch.setattr(quality, "end_to_end_run", spy)
    result = quality.run(prompts=1, iterations=1, references=DEFAULT_SCENE)
    _check(result, 1)
    assert result["references"] == DEFAULT_SCENE.name
    ((prompt, targets),) = seen
    shape, colour = quality.PROMPTS[0]
    assert prompt == "" and len(targets) == 1
    assert np.array_equal(targets[0].image, images[shape, colour])
