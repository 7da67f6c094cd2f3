"""The shipped shapes-and-colours CLIP models (clipmesh/guidance/shipped.py).

They load by name with no network, through ClipGuidance's ordinary open_clip path; on fresh
renders of coloured primitives (a seed no training run used) they retrieve the right caption
among all shape x colour captions, and on Blender's Cycles renders of a set-up their training
never used (tests/data/blender_held_out.npz, made by tools/render_blender_shapes.py) as well;
they are small, differ from each other, and their training (clipmesh.training.offline_clip) is
deterministic, with or without another renderer's images. Their vocabulary's grey is the renderer's
untextured grey, and it is listed without importing torch.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from clipmesh.geometry import primitives, validate_mesh
from clipmesh.guidance import ClipGuidance, ModelSpec
from clipmesh.guidance.shipped import (
    COLOURS,
    MODELS_DIR,
    SHIPPED_MODELS,
    classes,
    shipped_model_dir,
)
from clipmesh.render.renderer import UNTEXTURED_GREY
from clipmesh.training.offline_clip import (
    TrainingRun,
    _same_colour,
    rendered_set_accuracy,
    resized_pool_positions,
    retrieval_accuracy,
    train,
    train_and_save,
)
from clipmesh.training.offline_renders import (
    draw_rendered,
    load_rendered_set,
    pooled,
    vary_rendered,
)

MAX_BYTES = 10 * 1024 * 1024
# Training seeds are 1 and 2 (pool renders, batches) and their evaluation seeds 1001-1004:
# this one is new.
MIN_ACCURACY = 0.9
FRESH_SEED = 777
DATA = Path(__file__).resolve().parent / "data"
#: Cycles renders of rigs the training never used, two per class: ``held-out`` (turntable
#: camera, two spot lights, gradient world, checker floor, Khronos PBR Neutral or contrast
#: looks) and ``outdoor`` (long lenses near the ground, a daylight sky the only light, a
#: cellular floor, other looks), the second made after the training's rigs were chosen.
BLENDER_HELD_OUT = {
    "held-out": DATA / "blender_held_out.npz",
    "outdoor": DATA / "blender_outdoor.npz",
}
#: The shipped models caption 0.86 / 0.85 (offline-shapes) and 0.92 / 0.82
#: (offline-shapes-eval) of them right (models trained on our renderer alone: 0.10 and 0.12
#: of the first; docs/OFFLINE_MODEL.md, "Measured"): at least 0.8 is what they are shipped for.
MIN_BLENDER_ACCURACY = 0.8


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_shipped_model_retrieves_captions_of_fresh_renders(name):
    guidance = ClipGuidance([ModelSpec(name, None)])
    assert guidance.input_sizes == [64]
    accuracy = retrieval_accuracy(guidance, seed=FRESH_SEED, views_per_caption=4)
    # The shipped models reach 0.94-0.97 on fresh seeds (docs/OFFLINE_MODEL.md).
    assert accuracy >= MIN_ACCURACY, (
        f"{name}: caption retrieval accuracy {accuracy:.3f} < {MIN_ACCURACY}"
    )


@pytest.mark.parametrize("rig", sorted(BLENDER_HELD_OUT))
def test_the_held_out_blender_sets_are_every_class_twice_from_their_own_rig(rig):
    # What the next test's figure means: 54 classes, two renders each, not a training rig.
    rendered = load_rendered_set(BLENDER_HELD_OUT[rig], 128)
    assert rendered.rig == rig
    assert rendered.images.shape == (108, 128, 128, 3)
    assert torch.bincount(rendered.labels, minlength=54).tolist() == [2] * 54
    assert len(classes()) == 54


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_shipped_model_captions_blender_renders_of_set_ups_it_never_saw(name):
    guidance = ClipGuidance([ModelSpec(name, None)])
    for rig, path in BLENDER_HELD_OUT.items():
        accuracy = rendered_set_accuracy(guidance, path)
        assert accuracy >= MIN_BLENDER_ACCURACY, (
            f"{name}: {accuracy:.3f} of the {rig} Blender renders captioned right"
        )


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_shipped_model_is_small_local_dir_folder(name):
    folder = shipped_model_dir(name)
    assert folder == MODELS_DIR / name
    weights = folder / "open_clip_model.safetensors"
    assert (folder / "open_clip_config.json").is_file()
    assert 0 < weights.stat().st_size <= MAX_BYTES


def test_unknown_name_is_not_shipped():
    assert shipped_model_dir("ViT-B-32") is None


def test_gray_is_the_untextured_grey():
    # The models learn "a gray <shape>" from the optimizer's untextured views.
    assert COLOURS["gray"] == (UNTEXTURED_GREY,) * 3


def test_shipped_models_are_listed_without_torch():
    # What the Blender side may import: its Python need not have torch.
    code = (
        "import sys, clipmesh.guidance.shipped as s; "
        "assert len(s.captions()) == 54; "
        "print(sorted(m for m in ('torch', 'open_clip', 'scipy') if m in sys.modules))"
    )
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_cli_name_resolves_like_a_local_dir():
    # `--clip offline-shapes` gives ("offline-shapes", None); the spec loads as its folder.
    from clipmesh.cli.generate import parse_clip_spec
    from clipmesh.guidance import resolve_weights

    name, tag = parse_clip_spec("offline-shapes")
    assert resolve_weights(ModelSpec(name, tag), offline=True) == str(MODELS_DIR / name)


def test_the_two_models_differ():
    from safetensors.torch import load_file

    guide = load_file(str(shipped_model_dir("offline-shapes") / "open_clip_model.safetensors"))
    judge = load_file(str(shipped_model_dir("offline-shapes-eval") / "open_clip_model.safetensors"))
    assert guide.keys() == judge.keys()
    differ = [k for k in guide if not torch.equal(guide[k], judge[k])]
    # Every trained weight matrix differs (different seeds); at most untrained constants agree.
    matrices = [k for k in guide if guide[k].ndim >= 2]
    assert set(matrices) <= set(differ)


def _digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def test_training_is_deterministic():
    torch.use_deterministic_algorithms(True)
    try:
        runs = [train(seed=5, steps=2, views_per_shape=2, warmup=1, log_every=1) for _ in range(2)]
        other = train(seed=6, steps=2, views_per_shape=2, warmup=1, log_every=1)
    finally:
        torch.use_deterministic_algorithms(False)
    (a, _, log_a), (b, _, log_b) = runs
    assert _digest(a) == _digest(b)
    assert [e["loss"] for e in log_a["steps"]] == [e["loss"] for e in log_b["steps"]]
    assert _digest(other[0]) != _digest(a)  # the seed matters: the check can fail


def _tiny_rendered_set(path: Path, seed: int = 0) -> Path:
    """A file in tools/render_blender_shapes.py's layout: each class once, 16 px, its own
    colour everywhere but a dark border."""
    from clipmesh.guidance.shipped import COLOURS

    images = np.zeros((54, 16, 16, 3), dtype=np.uint8)
    for label, (_, colour) in enumerate(classes()):
        images[label, 2:-2, 2:-2] = np.round(255 * np.asarray(COLOURS[colour]))
    images[:, 2:-2, 2] = seed  # the left column tells a mirrored image
    meta = json.dumps({"rig": "test", "scenes": []})
    np.savez_compressed(path, images=images, labels=np.arange(54), meta=np.asarray(meta))
    return path


def test_a_rendered_set_is_drawn_by_class_resized_and_sometimes_mirrored(tmp_path):
    rendered = load_rendered_set(_tiny_rendered_set(tmp_path / "set.npz", seed=200), 32)
    assert rendered.images.shape == (54, 32, 32, 3) and rendered.rig == "test"
    generator = torch.Generator().manual_seed(0)
    drawn = draw_rendered(rendered, [7] * 40, generator)
    assert drawn.shape == (40, 32, 32, 3)
    own = rendered.images[7].float()
    mirrored = [bool(torch.equal(d, own.flip(1))) for d in drawn]
    assert all(torch.equal(d, own) or m for d, m in zip(drawn, mirrored, strict=True))
    assert 5 < sum(mirrored) < 35  # about half of them

    # Pooled with a second rig's set, a class is drawn from both, and only from its own class.
    second = load_rendered_set(_tiny_rendered_set(tmp_path / "other.npz", seed=90), 32)
    both = pooled([rendered, second])
    assert both.rig == "test+test" and len(both.labels) == 108
    assert torch.equal(both.of_class(7), torch.tensor([7, 61]))
    drawn = draw_rendered(both, [7] * 40, generator)
    sources = {
        k
        for d in drawn
        for k, image in enumerate((own, second.images[7].float()))
        if torch.equal(d, image) or torch.equal(d, image.flip(1))
    }
    assert sources == {0, 1}
    with pytest.raises(ValueError, match="sizes"):
        pooled([rendered, load_rendered_set(tmp_path / "other.npz", 16)])


def test_a_varied_render_moves_and_changes_tone_but_keeps_its_hues():
    # A red-orange disc on a grey background: every pixel's channel order (its hue family)
    # survives the tone curve, contrast and saturation; the disc moves and changes tone.
    size = 32
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    disc = ((yy - 12.0) ** 2 + (xx - 20.0) ** 2 < 36.0).float()[..., None]
    colour, grey = torch.tensor([0.8, 0.35, 0.1]), torch.full((3,), 0.5)
    image = disc * colour + (1 - disc) * grey
    images = image.expand(16, -1, -1, -1)
    varied = vary_rendered(images, torch.Generator().manual_seed(0))
    again = vary_rendered(images, torch.Generator().manual_seed(0))
    assert torch.equal(varied, again)  # a generator's draw, nothing else
    assert varied.shape == images.shape and 0 <= varied.min() and varied.max() <= 1
    red, green, blue = varied.unbind(-1)
    assert bool((red >= green - 1e-6).all() and (green >= blue - 1e-6).all())
    # Each image its own view and tone: no two alike, none the original.
    assert len({tuple(v.flatten()[::97].tolist()) for v in varied}) == 16
    assert all((v - image).abs().max() > 0.05 for v in varied)
    redness = (red - blue).flatten(1)
    centre = (redness * xx.flatten()).sum(1) / redness.sum(1)  # the disc's x, in pixels
    assert centre.std() > 0.5 and (centre - 20.0).abs().max() < 8.0


def test_pool_positions_resample_to_a_new_grid_keeping_the_pooled_token():
    generator = torch.Generator().manual_seed(0)
    positions = torch.randn(1 + 2 * 2, 8, generator=generator)
    assert torch.equal(resized_pool_positions(positions, 2), positions)
    bigger = resized_pool_positions(positions, 3)
    assert bigger.shape == (1 + 3 * 3, 8) and torch.equal(bigger[0], positions[0])
    # Interpolation weights sum to one: a constant grid stays that constant.
    constant = torch.cat([positions[:1], torch.full((4, 8), 0.7)])
    assert torch.allclose(resized_pool_positions(constant, 3)[1:], torch.full((9, 8), 0.7))

    # Mirroring the grid and resampling is resampling and mirroring.
    def mirrored(p: torch.Tensor, side: int) -> torch.Tensor:
        cells = p[1:].view(side, side, -1).flip(1).reshape(side * side, -1)
        return torch.cat([p[:1], cells])

    flipped_first = resized_pool_positions(mirrored(positions, 2), 3)
    assert torch.allclose(flipped_first, mirrored(bigger, 3), atol=1e-5)
    with pytest.raises(ValueError, match="square"):
        resized_pool_positions(torch.randn(4, 8), 3)


def test_training_with_a_rendered_set_is_deterministic_and_uses_it(tmp_path):
    first = _tiny_rendered_set(tmp_path / "a.npz", seed=0)
    second = _tiny_rendered_set(tmp_path / "b.npz", seed=250)
    torch.use_deterministic_algorithms(True)
    try:
        kwargs = dict(steps=2, views_per_shape=2, warmup=1, log_every=1, views_per_class=2)
        runs = [train(seed=5, rendered=[first], **kwargs) for _ in range(2)]
        other = train(seed=5, rendered=[second], **kwargs)
        shaped = train(seed=5, rendered=[first], class_shape_weight=0.5, **kwargs)
    finally:
        torch.use_deterministic_algorithms(False)
    (a, _, log_a), (b, _, _) = runs
    assert _digest(a) == _digest(b)
    assert "rendered_batch_accuracy" in log_a["steps"][0]
    # The images of the set reach the model: another set trains other weights.
    assert _digest(other[0]) != _digest(a)
    assert _digest(shaped[0]) != _digest(a)  # the class views' shape loss reaches the model
    with pytest.raises(ValueError, match="rendered_views_per_class"):
        train(seed=5, rendered=[first], rendered_views_per_class=2, **kwargs)


def test_the_class_views_shape_loss_ranks_the_six_shapes_of_the_views_own_colour():
    """Each view's row keeps exactly the captions of its own colour, one per shape, with
    their logits; its cross-entropy is then a six-way one over those shapes."""
    pairs = classes()
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(3 * len(pairs), len(pairs), generator=generator)
    target = torch.arange(len(pairs)).repeat(3)[torch.randperm(3 * len(pairs), generator=generator)]
    kept = _same_colour(logits, target)
    for row, label in enumerate(target.tolist()):
        columns = torch.isfinite(kept[row]).nonzero().squeeze(1).tolist()
        assert {pairs[c][1] for c in columns} == {pairs[label][1]}
        assert sorted(pairs[c][0] for c in columns) == sorted({s for s, _ in pairs})
        assert torch.equal(kept[row, columns], logits[row, columns])
        six = torch.nn.functional.cross_entropy(
            logits[row, columns], torch.tensor(columns.index(label))
        )
        full = torch.nn.functional.cross_entropy(kept[row], torch.tensor(label))
        assert torch.allclose(full, six)


def test_a_training_run_writes_a_loadable_model_folder(tmp_path):
    threads = torch.get_num_threads()
    run = TrainingRun("tiny-run", seed=3, steps=1, views_per_shape=1, threads=2, eval_views=0)
    info = train_and_save(run, tmp_path)
    folder = tmp_path / "tiny-run"
    assert json.loads((folder / "training.json").read_text()) == info
    assert info["name"] == "tiny-run" and info["threads"] == 2 and len(info["log"]) == 1
    assert info["weights_bytes"] == (folder / "open_clip_model.safetensors").stat().st_size
    # The process's torch settings are its own again.
    assert torch.get_num_threads() == threads and not torch.are_deterministic_algorithms_enabled()
    guidance = ClipGuidance([ModelSpec(f"local-dir:{folder}", None)], offline=True)
    assert guidance.input_sizes == [64]
    # Training goes on from a saved model: its record is kept, its config must match.
    more = TrainingRun(
        "tiny-more",
        seed=3,
        steps=1,
        views_per_shape=1,
        eval_views=0,
        init=str(folder),
        lr=1e-4,
        warmup=1,
    )
    info_more = train_and_save(more, tmp_path)
    assert info_more["init"] == {"folder": "tiny-run", "record": info}
    assert info_more["lr"] == 1e-4 and info_more["warmup"] == 1
    # The start is the saved weights themselves (float16, as saved).
    from safetensors.torch import load_file

    saved = load_file(str(folder / "open_clip_model.safetensors"))
    start, _, _ = train(seed=4, steps=0, views_per_shape=1, init=folder)
    assert all(torch.equal(v, saved[k].float()) for k, v in start.state_dict().items())
    # At another input size, the same weights but the attention pool's resampled positions.
    wider, config, _ = train(seed=4, steps=0, views_per_shape=1, image_size=96, init=folder)
    assert config["model_cfg"]["vision_cfg"]["image_size"] == 96
    positions = "visual.attnpool.positional_embedding"
    for key, value in wider.state_dict().items():
        expected = saved[key].float()
        if key == positions:
            expected = resized_pool_positions(expected, 3)
        assert torch.equal(value, expected), key
    with pytest.raises(ValueError, match="another config"):
        train(seed=3, steps=1, views_per_shape=1, tower="vit", init=folder)


@pytest.mark.parametrize("make", ["cube", "cylinder", "cone", "torus", "pyramid"])
def test_primitives_are_closed_outward_manifolds(make):
    mesh = getattr(primitives, make)()
    topology = validate_mesh(mesh.vertices, mesh.faces)
    assert not topology.boundary_edges.any()
    v, f = mesh.vertices, mesh.faces
    # Euler characteristic: 2 for the sphere-like shapes, 0 for the torus.
    euler = len(v) - len(topology.edges) + len(f)
    assert euler == (0 if make == "torus" else 2)
    # Outward orientation: positive signed volume, close to the analytic one and not above it
    # (the curved shapes are inscribed polygonal approximations).
    volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    exact = {
        "cube": 8.0,
        "cylinder": np.pi * 2.0,
        "cone": np.pi * 2.0 / 3.0,
        "torus": 2 * np.pi**2 * 0.7 * 0.3**2,
        "pyramid": 4.0 * 2.0 / 3.0,
    }[make]
    assert 0.95 * exact <= volume <= exact * (1 + 1e-9)
    assert mesh.uv_faces.shape == f.shape
    assert (mesh.uvs >= 0).all() and (mesh.uvs <= 1).all()


def test_the_training_scripts_rendered_sets_name_rigs_files_or_none(tmp_path, monkeypatch):
    """``--rendered``: a training rig's name is its cached set (never re-rendered once there),
    a file stays itself, ``none`` alone means our renderer only."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(
        "train_offline_model", root / "tools" / "train_offline_model.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setenv("CLIPMESH_CACHE", str(tmp_path))
    rendered = []
    monkeypatch.setattr(script, "render_set", lambda rig, *args: rendered.append(rig))
    studio = tmp_path / "offline-renders" / "blender-studio-96x54-128px.npz"
    studio.parent.mkdir()
    studio.touch()
    assert script.rendered_sets(["studio", "my.npz"]) == (str(studio), "my.npz")
    assert rendered == []
    script.rendered_sets(["train"])
    assert rendered == ["train"]  # not cached yet: rendered there
    assert script.rendered_sets(["none"]) == ()
    with pytest.raises(ValueError, match="none"):
        script.rendered_sets(["none", "studio"])
