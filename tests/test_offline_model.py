"""The shipped shapes-and-colours CLIP models (clipmesh/guidance/shipped.py, issue 7).

They load by name with no network, through ClipGuidance's ordinary open_clip path; on fresh
renders of coloured primitives (a seed no training run used) they retrieve the right caption
among all shape x colour captions; they are small, differ from each other, and their training
script is deterministic.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
from offline_trainer import load_trainer

from clipmesh.geometry import primitives, validate_mesh
from clipmesh.guidance import ClipGuidance, ModelSpec
from clipmesh.guidance.shipped import MODELS_DIR, SHIPPED_MODELS, shipped_model_dir

MAX_BYTES = 10 * 1024 * 1024
# Training seeds are 1 and 2 (pool renders, batches) and their evaluation seeds 1001-1004:
# this one is new.
MIN_ACCURACY = 0.9  # issue 7
FRESH_SEED = 777


@pytest.fixture(scope="module")
def trainer():
    return load_trainer()


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_shipped_model_retrieves_captions_of_fresh_renders(trainer, name):
    guidance = ClipGuidance([ModelSpec(name, None)])
    assert guidance.input_sizes == [64]
    accuracy = trainer.retrieval_accuracy(guidance, seed=FRESH_SEED, views_per_caption=4)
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


def test_training_is_deterministic(trainer):
    torch.use_deterministic_algorithms(True)
    try:
        runs = [
            trainer.train(seed=5, steps=2, views_per_shape=2, warmup=1, log_every=1)
            for _ in range(2)
        ]
        other = trainer.train(seed=6, steps=2, views_per_shape=2, warmup=1, log_every=1)
    finally:
        torch.use_deterministic_algorithms(False)
    (a, _, log_a), (b, _, log_b) = runs
    assert _digest(a) == _digest(b)
    assert [e["loss"] for e in log_a["steps"]] == [e["loss"] for e in log_b["steps"]]
    assert _digest(other[0]) != _digest(a)  # the seed matters: the check can fail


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
