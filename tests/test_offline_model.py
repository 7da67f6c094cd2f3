"""The shipped shapes-and-colours CLIP models (clipmesh/guidance/shipped.py, issue 7).

They load by name with no network, through ClipGuidance's ordinary open_clip path; on fresh
renders of coloured primitives (a seed no training run used) they retrieve the right caption
among all shape x colour captions; they are small, differ from each other, and their training
(clipmesh.training.offline_clip) is deterministic. Their vocabulary's grey is the renderer's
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
from clipmesh.guidance.shipped import COLOURS, MODELS_DIR, SHIPPED_MODELS, shipped_model_dir
from clipmesh.render.renderer import UNTEXTURED_GREY
from clipmesh.training.offline_clip import TrainingRun, retrieval_accuracy, train, train_and_save

MAX_BYTES = 10 * 1024 * 1024
# Training seeds are 1 and 2 (pool renders, batches) and their evaluation seeds 1001-1004:
# this one is new.
MIN_ACCURACY = 0.9  # issue 7
FRESH_SEED = 777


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
