"""``python -m clipmesh.eval``: work units and shards, resumable runs, the ablation rows, the
R-precision metric against hand computations, and ``score`` end to end with tiny models; runs
from reference images (``run --images``) and their image R-precision, against hand
computations and against the shipped primitives themselves."""

import json
import logging

import numpy as np
import pytest
from small_runs import small_run_flags
from tiny_clip import write_tiny_model_dir

import clipmesh.optim.loop as loop
from clipmesh.eval.__main__ import main
from clipmesh.eval.captions import read_captions
from clipmesh.eval.paper import ABLATION_ROWS
from clipmesh.eval.references import REFERENCE_FILE, REFERENCES_FILE, read_references
from clipmesh.eval.run import MARKER, parse_shard, row_configs, shard, work_units
from clipmesh.eval.score import (
    format_tables,
    own_caption_credit,
    own_caption_rank,
    r_precision,
    rank_renders,
)
from clipmesh.io.export import to_uint8, write_png
from clipmesh.io.images import read_image
from clipmesh.optim.config import preset

CAPTIONS = ["a red cube.", "a blue cylinder.", "a yellow cone."]
TINY = small_run_flags(iterations=1, batch=1)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Two tiny open_clip models saved as local-dir: folders: one generates, both evaluate."""
    folder = tmp_path_factory.mktemp("tiny-models")
    return [write_tiny_model_dir(folder / f"seed{s}", seed=s) for s in (0, 1)]


@pytest.fixture(scope="module")
def caption_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("captions") / "captions.txt"
    path.write_text("\n".join(CAPTIONS) + "\n\n")
    return path


@pytest.fixture
def count_generate(monkeypatch):
    """Counts the shapes `run` actually generates (captions, in order)."""
    made = []
    real = loop.generate

    def counting(scene, config, **kwargs):
        made.append(scene.prompt)
        return real(scene, config, **kwargs)

    monkeypatch.setattr(loop, "generate", counting)
    return made


@pytest.fixture(scope="module")
def tiny_run(models, caption_file, tmp_path_factory):
    """3 captions x 2 samples, generated once with the first tiny model."""
    out = tmp_path_factory.mktemp("run")
    args = ["run", "--captions", str(caption_file), "--out", str(out), "--clip", models[0]]
    assert main([*args, *TINY, "--no-preview"]) == 0
    return out


# --------------------------------------------------------------------------------------------
# Units and shards.


@pytest.mark.parametrize("count", [1, 2, 3, 4, 6, 7, 25])
def test_shards_partition_the_units(count):
    units = work_units(CAPTIONS, 2, [None, "baseline"])
    assert len(units) == 12 and len(set(units)) == 12
    shards = [shard(units, k, count) for k in range(count)]
    flat = [u for s in shards for u in s]
    assert sorted(flat, key=units.index) == units, "every unit in exactly one shard"
    assert len(flat) == len(set(flat)) == len(units)
    sizes = [len(s) for s in shards]
    assert max(sizes) - min(sizes) <= 1, "balanced"
    if count > len(units):
        assert sizes.count(0) == count - len(units)


def test_shard_arguments_are_zero_based_and_checked():
    assert parse_shard("0/4") == (0, 4) and parse_shard("3/4") == (3, 4)
    for bad in ("4/4", "-1/3", "1", "a/b", "0/0", "1/"):
        with pytest.raises(ValueError, match="0 <= K < N"):
            parse_shard(bad)


def test_unit_folders_are_distinct_and_sort_by_caption(tmp_path):
    units = work_units(CAPTIONS, 2, ["baseline"])
    folders = [u.folder(tmp_path, len(CAPTIONS)) for u in units]
    assert len(set(folders)) == len(folders)
    assert folders[0] == tmp_path / "baseline" / "000-a_red_cube" / "0"
    assert folders == sorted(folders, key=lambda f: (f.parent.name[:3], f.name))


def test_captions_ship_with_the_package_and_duplicates_are_refused(tmp_path):
    captions = read_captions()
    assert len(captions) == 153 and captions[0] == "a blue bicycle parked by a metal gate."
    twice = tmp_path / "twice.txt"
    twice.write_text("a cat.\na dog.\na cat.\n")
    with pytest.raises(ValueError, match="more than once"):
        read_captions(twice)


# --------------------------------------------------------------------------------------------
# The metric, against hand computations.


def test_r_precision_perfect_worst_and_by_hand():
    assert r_precision(np.eye(4), [0, 1, 2, 3]) == 1.0
    worst = 1.0 - np.eye(3)  # each render's own caption scores lowest
    assert r_precision(worst, [0, 1, 2]) == 0.0
    assert own_caption_rank(worst, [0, 1, 2]).tolist() == [3, 3, 3]
    sim = np.array(
        [
            [0.9, 0.1, 0.2],  # own 0 first: 1
            [0.3, 0.2, 0.1],  # own 1 second: 0
            [0.1, 0.5, 0.4],  # own 2 second: 0
            [0.2, 0.3, 0.7],  # own 2 first: 1
            [0.6, 0.1, 0.2],  # own 1 third: 0
        ]
    )
    targets = [0, 1, 2, 2, 1]
    assert own_caption_credit(sim, targets).tolist() == [1, 0, 0, 1, 0]
    assert r_precision(sim, targets) == pytest.approx(2 / 5)
    assert own_caption_rank(sim, targets).tolist() == [1, 2, 2, 1, 3]


def test_ties_share_the_credit():
    sim = np.array(
        [
            [0.5, 0.5, 0.1],  # own 0 ties with 1 at the top: 1/2
            [0.4, 0.4, 0.4],  # three-way tie: 1/3
            [0.7, 0.7, 0.2],  # tie at the top without the own caption 2: 0
        ]
    )
    credit = own_caption_credit(sim, [0, 1, 2])
    assert credit == pytest.approx([1 / 2, 1 / 3, 0.0])
    assert r_precision(sim, [0, 1, 2]) == pytest.approx((1 / 2 + 1 / 3) / 3)
    assert own_caption_rank(sim, [0, 1, 2]).tolist() == [1, 1, 3]
    with pytest.raises(ValueError, match="NaN"):
        r_precision(np.array([[np.nan, 0.0]]), [0])
    with pytest.raises(ValueError, match="out of range"):
        r_precision(np.eye(2), [0, 2])


# --------------------------------------------------------------------------------------------
# run: folders, markers, reruns, failures.


def test_run_writes_a_folder_per_unit_with_its_marker_last(tiny_run):
    folders = sorted(p.parent for p in tiny_run.rglob(MARKER))
    assert [f.relative_to(tiny_run).as_posix() for f in folders] == [
        f"{i:03d}-{slug}/{s}"
        for i, slug in enumerate(["a_red_cube", "a_blue_cylinder", "a_yellow_cone"])
        for s in (0, 1)
    ]
    assert (tiny_run / "captions.txt").read_text().splitlines() == CAPTIONS
    for folder in folders:
        marker = json.loads((folder / MARKER).read_text())
        assert marker["caption"] == CAPTIONS[marker["caption_index"]]
        assert marker["seed"] == marker["config"]["seed"] == marker["sample"], "seed 0 + sample"
        assert marker["objects"] == ["sphere"] and marker["time_s"] > 0
        assert not (folder / "checkpoint.pt").exists() and not (folder / "error.json").exists()
        newest = max((p for p in folder.iterdir() if p.name != MARKER), key=_mtime)
        assert _mtime(folder / MARKER) >= _mtime(newest)
        for name in ("sphere.obj", "sphere.mtl", "sphere_albedo.png", "unit.json"):
            assert (folder / name).is_file()


def _mtime(path):
    return path.stat().st_mtime_ns


def test_rerun_skips_finished_units_and_redoes_unmarked_ones(
    tiny_run, models, caption_file, count_generate
):
    markers = {p: _mtime(p) for p in tiny_run.rglob(MARKER)}
    args = ["run", "--captions", str(caption_file), "--out", str(tiny_run), "--clip", models[0]]
    assert main([*args, *TINY, "--no-preview"]) == 0
    assert count_generate == [], "nothing generated again"
    assert {p: _mtime(p) for p in tiny_run.rglob(MARKER)} == markers

    half = tiny_run / "001-a_blue_cylinder" / "1"
    (half / MARKER).unlink()  # as if the job was killed before the marker
    (half / "sphere.obj").write_text("garbage")
    assert main([*args, *TINY, "--no-preview"]) == 0
    assert count_generate == ["a blue cylinder."]
    assert (half / MARKER).is_file() and (half / "sphere.obj").read_text().startswith("#")


def test_shards_of_a_run_make_each_shape_once(models, caption_file, tmp_path, count_generate):
    args = ["run", "--captions", str(caption_file), "--out", str(tmp_path), "--clip", models[0]]
    args += ["--per-caption", "1", *TINY, "--no-preview"]
    for k in range(2):
        assert main([*args, "--shard", f"{k}/2"]) == 0
    assert sorted(count_generate) == sorted(CAPTIONS)
    assert len(list(tmp_path.rglob(MARKER))) == 3


def test_a_failing_unit_is_recorded_and_the_others_finish(
    models, caption_file, tmp_path, monkeypatch
):
    real = loop.generate

    def failing(scene, config, **kwargs):
        if scene.prompt == "a blue cylinder.":
            raise RuntimeError("out of memory, say")
        return real(scene, config, **kwargs)

    monkeypatch.setattr(loop, "generate", failing)
    args = ["run", "--captions", str(caption_file), "--out", str(tmp_path), "--clip", models[0]]
    assert main([*args, "--per-caption", "1", *TINY, "--no-preview"]) == 1
    assert len(list(tmp_path.rglob(MARKER))) == 2
    error = json.loads((tmp_path / "001-a_blue_cylinder" / "0" / "error.json").read_text())
    assert "out of memory, say" in error["error"]


# --------------------------------------------------------------------------------------------
# The ablation.


def test_ablation_rows_carry_their_switches(models, caption_file, tmp_path, caplog):
    one = tmp_path / "one.txt"
    one.write_text(CAPTIONS[0] + "\n")
    out = tmp_path / "ablation"
    args = ["run", "--ablation", "--captions", str(one), "--out", str(out), "--clip", models[0]]
    with caplog.at_level(logging.WARNING):
        assert main([*args, "--per-caption", "1", *TINY]) == 0
    assert "ablation row 'prior' skipped" in caplog.text and "--prior" in caplog.text
    switches = ("limit_surface", "backgrounds", "reposition", "high_res")
    for row in ABLATION_ROWS[:-1]:
        marker = json.loads((out / row.name / "000-a_red_cube" / "0" / MARKER).read_text())
        assert marker["row"] == row.name
        assert {k: marker["config"][k] for k in switches} == row.switches
        assert marker["config"]["prior_checkpoint"] is None
        assert (out / row.name / "000-a_red_cube" / "0" / "preview.png").is_file()
    assert not (out / "prior").exists()
    # Each row switches on one thing more than the one before.
    on = [sum(r.switches.values()) for r in ABLATION_ROWS]
    assert on == [0, 1, 2, 3, 4, 4] and ABLATION_ROWS[-1].prior

    rows = row_configs(preset("draft"), True, "/somewhere/prior.pt")
    assert [row.name for row, _ in rows] == [r.name for r in ABLATION_ROWS]
    assert [c.prior_checkpoint for _, c in rows] == [None] * 5 + ["/somewhere/prior.pt"]

    assert main(["score", str(out), "--clip", models[1], "--res", "32", "--azimuths", "1"]) == 0
    scores = json.loads((out / "scores.json").read_text())
    assert [r["row"] for r in scores["rows"]] == [r.name for r in ABLATION_ROWS[:-1]]


# --------------------------------------------------------------------------------------------
# score, end to end.


def test_score_prints_the_table_and_writes_json(tiny_run, models, capsys):
    args = ["score", str(tiny_run), "--clip", models[0], "--clip", models[1]]
    assert main([*args, "--res", "32", "--azimuths", "2", "--device", "cpu"]) == 0
    scores = json.loads((tiny_run / "scores.json").read_text())
    (row,) = scores["rows"]
    assert row["row"] is None and row["shapes"] == 6 and row["renders"] == 12
    assert row["generation"] == [models[0]]
    for model in models:
        value = row["r_precision"][model]
        assert 0.0 <= value <= 1.0
        credits = [d["credit"][model] for d in row["details"]]
        assert value == pytest.approx(np.mean(credits))
        for detail in row["details"]:
            assert all(1 <= rank <= 3 for rank in detail["rank"][model])
            ranks = np.array(detail["rank"][model])
            # A first rank is the only way to earn credit.
            assert detail["credit"][model] <= np.mean(ranks == 1) + 1e-12
    assert scores["views"]["elevation_deg"] == 45.0
    assert scores["views"]["azimuths_deg"] == [0.0, 180.0]
    printed = capsys.readouterr().out
    assert "Table 1" in printed and "CLIP-Mesh (paper)" in printed
    for model in models:
        assert model in printed and f"{100 * row['r_precision'][model]:.1f}" in printed


def test_score_refuses_shapes_whose_caption_is_not_a_candidate(tiny_run, models, tmp_path):
    other = tmp_path / "other.txt"
    other.write_text("a green torus.\n")
    args = ["score", str(tiny_run), "--clip", models[0], "--captions", str(other)]
    assert main([*args, "--json", str(tmp_path / "s.json"), "--res", "32"]) == 2
    assert not (tmp_path / "s.json").exists()


def test_paper_figures_sit_beside_ours():
    from clipmesh.eval.score import _paper_figure

    assert _paper_figure(None, ["ViT-B-32:openai"], "ViT-B-32:openai") == {
        "Dream Fields": 86.6,
        "CLIP-Mesh": 91.4,
    }
    assert _paper_figure(None, ["ViT-B-16:openai"], "ViT-B-32") == {
        "Dream Fields": 59.8,
        "CLIP-Mesh": 67.8,
    }
    assert _paper_figure("reposition", ["ViT-B-16:openai"], "ViT-L-14:openai") == {
        "CLIP-Mesh": 73.2
    }
    assert _paper_figure(None, ["local-dir:/x"], "ViT-B-32:openai") is None
    assert _paper_figure(None, ["ViT-B-32:openai"], "local-dir:/x") is None


# --------------------------------------------------------------------------------------------
# Reference images: run --images, and the image R-precision.

#: The reference primitives: distinct colours, so that one view tells them apart.
PRIMITIVES = [("cube", "red"), ("sphere", "blue"), ("cone", "yellow"), ("torus", "green")]


@pytest.fixture(scope="module")
def reference_images(tmp_path_factory):
    """A folder of 3 primitive images (64^2) and a list naming them: two with a caption, one
    with weight 2 and none."""
    from clipmesh.eval.judges import primitive_image

    folder = tmp_path_factory.mktemp("references")
    images = folder / "images"
    images.mkdir()
    for shape, colour in PRIMITIVES[:3]:
        write_png(images / f"{colour}_{shape}.png", primitive_image(shape, colour, res=64))
    listing = folder / "list.txt"
    listing.write_text(
        "# reference images\n"
        "images/red_cube.png\ta red cube.\n"
        "images/blue_sphere.png:2\n"
        "\n"
        "images/yellow_cone.png\ta yellow cone.\n"
    )
    return listing


@pytest.fixture(scope="module")
def image_run(models, reference_images, tmp_path_factory):
    """One shape per reference image of the list, generated with the first tiny model."""
    out = tmp_path_factory.mktemp("image-run")
    args = ["run", "--images", str(reference_images), "--out", str(out), "--clip", models[0]]
    assert main([*args, "--per-caption", "1", *TINY, "--no-preview"]) == 0
    return out


def test_rank_renders_on_hand_made_embeddings_with_ties():
    candidates = np.eye(3)  # three reference images
    shape_a = np.array([[1, 0, 0], [1, 1, 2], [1, 1, 0]])  # own 0: first, beaten, tied 2-way
    shape_b = np.array([[0, 1, 0], [0, 0, 0], [0, 2, 2]])  # own 1: first, tied 3-way, 2-way
    value, credit, ranks = rank_renders([shape_a, shape_b], candidates, [0, 1])
    assert credit == pytest.approx([(1 + 0 + 1 / 2) / 3, (1 + 1 / 3 + 1 / 2) / 3])
    assert value == pytest.approx((1 + 0 + 1 / 2 + 1 + 1 / 3 + 1 / 2) / 6)
    assert ranks.tolist() == [[1, 2, 1], [1, 1, 1]]
    # The same rule as the text R-precision, whatever the candidates' order.
    order = [2, 0, 1]
    again, _, _ = rank_renders(
        [shape_a, shape_b], candidates[order], [order.index(0), order.index(1)]
    )
    assert again == pytest.approx(value)


def test_image_run_records_its_references(image_run, reference_images):
    folders = sorted(p.parent for p in image_run.rglob(MARKER))
    assert [f.relative_to(image_run).as_posix() for f in folders] == [
        "000-red_cube/0",
        "001-blue_sphere/0",
        "002-yellow_cone/0",
    ]
    assert (image_run / "captions.txt").read_text().splitlines() == [
        "a red cube.",
        "a yellow cone.",
    ]
    manifest = json.loads((image_run / REFERENCES_FILE).read_text())["images"]
    assert [e["weight"] for e in manifest] == [1.0, 2.0, 1.0]
    assert [e["caption"] for e in manifest] == ["a red cube.", "", "a yellow cone."]
    for folder, entry in zip(folders, manifest, strict=True):
        marker = json.loads((folder / MARKER).read_text())
        assert marker["caption"] == entry["caption"]
        assert marker["reference"]["file"] == REFERENCE_FILE
        assert marker["reference"]["weight"] == entry["weight"]
        assert marker["reference"]["sha256"] == entry["sha256"]
        assert json.loads((folder / "unit.json").read_text())["reference"] == marker["reference"]
        # The copy is the prepared image itself: scoring needs no original path.
        source = to_uint8(read_image(entry["source"]))
        assert np.array_equal(to_uint8(read_image(folder / REFERENCE_FILE)), source)
        assert np.array_equal(to_uint8(read_image(image_run / entry["file"])), source)
        assert (folder / "sphere.obj").is_file() and not (folder / "checkpoint.pt").exists()


def test_image_run_guides_with_the_image_and_resumes(
    models, reference_images, tmp_path, monkeypatch
):
    seen = []
    real = loop.generate

    def recording(scene, config, **kwargs):
        seen.append((scene.prompt, [(t.image, t.weight) for t in scene.images]))
        return real(scene, config, **kwargs)

    monkeypatch.setattr(loop, "generate", recording)
    folder = reference_images.parent / "images"
    args = ["run", "--images", str(folder), "--out", str(tmp_path), "--clip", models[0]]
    args += ["--per-caption", "1", *TINY, "--no-preview"]
    assert main(args) == 0
    names = ["blue_sphere", "red_cube", "yellow_cone"]  # a folder: by file name
    assert [prompt for prompt, _ in seen] == ["", "", ""], "no captions: empty prompts"
    for (_, targets), name in zip(seen, names, strict=True):
        ((image, weight),) = targets
        assert weight == 1.0
        assert np.array_equal(to_uint8(image), to_uint8(read_image(folder / f"{name}.png")))
    assert not (tmp_path / "captions.txt").exists()
    seen.clear()
    assert main(args) == 0 and seen == [], "finished units are skipped"
    # Another image list into the same folder is refused, as another caption file is.
    one = ["run", "--images", str(folder / "red_cube.png"), "--out", str(tmp_path)]
    assert main([*one, "--clip", models[0], *TINY]) == 2


def test_bad_reference_images_are_messages_with_exit_code_2(tmp_path, models, caplog):
    from clipmesh.eval.judges import primitive_image

    image = primitive_image("cube", "red", res=32)
    write_png(tmp_path / "a.png", image)
    write_png(tmp_path / "b.png", image)  # the same picture under another name
    (tmp_path / "garbage.png").write_text("not an image")
    (tmp_path / "empty").mkdir()
    (tmp_path / "list.txt").write_text("a.png\nmissing.png\tsomething\n")
    cases = {
        str(tmp_path / "missing.png"): "does not exist",
        str(tmp_path / "garbage.png"): "cannot read",
        str(tmp_path / "empty"): "no image files",
        str(tmp_path / "list.txt"): "list.txt:2",
        str(tmp_path / "a.png") + ":0": "finite number above 0",
    }
    for spec, message in cases.items():
        caplog.clear()
        out = tmp_path / "out"
        argv = ["run", "--images", spec, "--out", str(out), "--clip", models[0], *TINY]
        with caplog.at_level(logging.ERROR):
            assert main(argv) == 2, spec
        assert message in caplog.text and "Traceback" not in caplog.text, spec
        assert not out.exists(), "nothing written for bad input"
    with pytest.raises(ValueError, match="same image"):
        read_references([str(tmp_path / "a.png"), str(tmp_path / "b.png")])


def test_score_ranks_image_targets_beside_the_captions(image_run, models, capsys):
    args = ["score", str(image_run), "--clip", models[0], "--clip", models[1]]
    assert main([*args, "--res", "32", "--azimuths", "2", "--device", "cpu"]) == 0
    scores = json.loads((image_run / "scores.json").read_text())
    assert scores["references"] == 3 and scores["captions"] == 2
    (row,) = scores["rows"]
    assert row["shapes"] == row["image_shapes"] == 3 and row["text_shapes"] == 2
    assert row["renders"] == 6
    for model in models:
        value = row["image_r_precision"][model]
        assert 0.0 <= value <= 1.0
        # A proper fraction: each render's credit is 0, 1, 1/2 or 1/3 (3 candidates).
        assert value * 6 * 6 == pytest.approx(round(value * 6 * 6))
        assert value == pytest.approx(np.mean([d["image_credit"][model] for d in row["details"]]))
        for detail in row["details"]:
            assert all(1 <= rank <= 3 for rank in detail["image_rank"][model])
            assert detail["reference"].startswith("references/")
        assert 0.0 <= row["r_precision"][model] <= 1.0
        assert row["paper"][model] is None, "the paper's figures are for text-to-shape"
    captioned = [d for d in row["details"] if d["caption"]]
    assert len(captioned) == 2 and all("credit" in d for d in captioned)
    assert not any("credit" in d for d in row["details"] if not d["caption"])
    printed = capsys.readouterr().out
    assert "image R-precision" in printed and "3 reference images" in printed
    for model in models:
        assert f"{100 * row['image_r_precision'][model]:.1f}" in printed


def _primitive_shapes(root, references):
    """Finished-shape folders whose meshes ARE the primitives in their colours, each with
    ``references[i]`` as its reference image (as ``run --images`` writes them)."""
    from clipmesh.eval.judges import primitive_result
    from clipmesh.io.export import write_objects

    for i, (shape, colour) in enumerate(PRIMITIVES):
        folder = root / f"{i:03d}-{colour}_{shape}" / "0"
        folder.mkdir(parents=True)
        _, result = primitive_result(shape, colour)
        write_objects(folder, [result])
        write_png(folder / REFERENCE_FILE, references[i])
        low, high = result.vertices.min(0), result.vertices.max(0)
        centre = (low + high) / 2
        marker = {
            "caption": "",
            "row": None,
            "objects": [shape],
            "centre": centre.tolist(),
            "radius": float(np.linalg.norm(result.vertices - centre, axis=1).max()),
            "config": {"clip_models": [["offline-shapes", None]]},
            "reference": {"file": REFERENCE_FILE},
        }
        (folder / MARKER).write_text(json.dumps(marker))


def test_the_primitives_themselves_rank_their_own_images_first(tmp_path):
    """An independent reference: shapes that are exactly the pictured primitives score 1.0
    under the shipped evaluation model, at every held-out azimuth (the pictures show one);
    the same shapes with their pictures shuffled score far less."""
    from clipmesh.eval.judges import JUDGE_DISTANCE, JUDGE_MODEL, primitive_image
    from clipmesh.eval.score import score

    pictures = [primitive_image(shape, colour, res=64) for shape, colour in PRIMITIVES]
    _primitive_shapes(tmp_path / "own", pictures)
    _primitive_shapes(tmp_path / "shuffled", pictures[1:] + pictures[:1])
    settings = dict(resolution=64, distance=JUDGE_DISTANCE, azimuths=8, device="cpu")
    own = score(tmp_path / "own", [JUDGE_MODEL], **settings)
    (row,) = own["rows"]
    assert own["references"] == len(PRIMITIVES) and own["captions"] == 0
    assert row["r_precision"] is None and row["text_shapes"] == 0
    assert row["image_r_precision"][JUDGE_MODEL] == 1.0
    shuffled = score(tmp_path / "shuffled", [JUDGE_MODEL], **settings)
    assert shuffled["rows"][0]["image_r_precision"][JUDGE_MODEL] < 0.5
    table = format_tables(own)
    assert "4 reference images" in table and "100.0" in table


def test_the_caption_judge_sees_a_result_at_its_models_own_input_size(models):
    """A judge's scores are its model's similarities to renders made at the model's input
    size (the tiny model's 32 px), not to renders made larger and resized."""
    import torch

    from clipmesh.eval.judges import CaptionJudge, held_out_renders, primitive_result

    judge = CaptionJudge(models[0], candidates=CAPTIONS)
    assert judge.guidance.input_sizes == [32]
    scene, result = primitive_result("cube", "red")
    scores = judge.scores(scene, result)
    with torch.no_grad():
        text = judge.guidance.encode_text(CAPTIONS)[0]

    def similarities(res: int) -> np.ndarray:
        with torch.no_grad():
            images = judge.guidance.encode_images(held_out_renders(scene, result, res))[0]
        return (images @ text.T).mean(0).numpy()

    np.testing.assert_allclose(scores, similarities(32), rtol=0, atol=1e-6)
    assert np.abs(scores - similarities(64)).max() > 1e-4  # the size matters: this can fail


def test_ablation_tables_show_image_columns_only_where_there_are_images():
    views = {"elevation_deg": 45.0, "azimuths_deg": [0.0]}
    text_row = {"row": "baseline", "label": "Baseline method", "generation": ["m"], "shapes": 2,
                "r_precision": {"m": 0.5}, "paper": {"m": None}}  # fmt: skip
    scores = {"captions": 2, "views": views, "models": ["m"], "rows": [text_row]}
    assert "image" not in format_tables(scores)
    image_row = {**text_row, "row": "background", "label": "+ Background",
                 "r_precision": None, "image_r_precision": {"m": 0.25}}  # fmt: skip
    scores.update(rows=[text_row, image_row], references=4)
    table = format_tables(scores)
    assert "image m" in table and "25.0" in table and "2 candidate captions and 4" in table
    lines = table.splitlines()
    assert lines[-2].split()[-1] == "-", "a row without images shows no image score"
    assert lines[-1].split()[-4:] == ["-", "/", "-", "25.0"], "no text score, no paper figure"
