"""``python -m clipmesh.eval``: work units and shards, resumable runs, the ablation rows, the
R-precision metric against hand computations, and ``score`` end to end with tiny models."""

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
from clipmesh.eval.run import MARKER, parse_shard, row_configs, shard, work_units
from clipmesh.eval.score import own_caption_credit, own_caption_rank, r_precision
from clipmesh.optim.config import preset

CAPTIONS = ["a red cube.", "a blue cylinder.", "a yellow cone."]
TINY = small_run_flags(iterations=1, batch=1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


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
