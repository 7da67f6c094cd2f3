"""Training a diffusion prior (``python -m clipmesh.training prior``) on synthetic pairs.

The pairs: text embeddings t ~ normalize(N(0, I_d)), image embeddings
normalize(tanh(A t) + 0.05 noise) for a fixed random A, i.e. a fixed nonlinear function of the
text plus a little noise. A prior that learned the conditional distribution samples image
embeddings close to the true ones for held-out texts; one that ignores the text (or learned
nothing) reaches a mean cosine of about 0 (the targets are spread over the sphere).

Sizes are chosen for two CPU cores: d = 32, depth 2, 1000 steps of batch 256 at lr 1e-3, the
method's T = 1000 diffusion steps.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from clipmesh.guidance.prior import DiffusionPrior
from clipmesh.optim.checkpoint import load_checkpoint
from clipmesh.training.__main__ import main
from clipmesh.training.prior import CHECKPOINT_FILE, EmbeddingPairs, validation_cosine

D = 32
ROWS = 6000
EVAL = 64  # held-out texts sampled by the full ancestral sampler (its cost: T net calls each)
SMALL = ["--depth", "2", "--heads", "4", "--dim-head", "16"]


def _pairs(folder: Path, rows: int = ROWS, d: int = D, seed: int = 0) -> tuple[Path, Path]:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((d, d))
    text = rng.standard_normal((rows, d))
    text /= np.linalg.norm(text, axis=1, keepdims=True)
    image = np.tanh(text @ a.T) + 0.05 * rng.standard_normal((rows, d))
    image /= np.linalg.norm(image, axis=1, keepdims=True)
    folder.mkdir(parents=True, exist_ok=True)
    text_path, image_path = folder / "text.npy", folder / "image.npy"
    np.save(text_path, text.astype(np.float32))
    # float16, as the public precomputed embeddings are stored.
    np.save(image_path, image.astype(np.float16))
    return text_path, image_path


def _train_args(text: Path, image: Path, out: Path, *extra: str) -> list[str]:
    return [
        "-q",
        "prior",
        "--text-emb",
        str(text),
        "--image-emb",
        str(image),
        "--out",
        str(out),
        "--no-progress",
        *SMALL,
        *extra,
    ]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, EmbeddingPairs]:
    folder = tmp_path_factory.mktemp("prior_train")
    text, image = _pairs(folder / "data")
    out = folder / "run"
    args = _train_args(
        text,
        image,
        out,
        *("--steps", "1000", "--batch", "256", "--lr", "1e-3", "--ema-decay", "0.995"),
        *("--timesteps", "1000", "--val-every", "500", "--val-max", "64"),
        *("--checkpoint-every", "500", "--seed", "0"),
    )
    assert main(args) == 0
    return out / CHECKPOINT_FILE, EmbeddingPairs(text, image, 0.02)


@pytest.mark.slow(seconds=30)  # builds `trained`
def test_trained_prior_samples_the_conditional(trained) -> None:
    path, data = trained
    prior = DiffusionPrior.from_checkpoint(path)
    assert prior.cfg.dim == D and prior.cfg.depth == 2 and prior.num_timesteps == 1000
    text, image = data.validation(EVAL)
    full = validation_cosine(prior, text, image, steps=None, ddim=False, seed=1)
    ddim = validation_cosine(prior, text, image, steps=50, ddim=True, seed=1)
    assert full > 0.9, full
    assert abs(ddim - full) < 0.02, (full, ddim)
    # Sanity: the cosine is the text's doing, not a collapse onto a mean direction.
    shuffled = validation_cosine(prior, text.roll(1, 0), image, steps=50, ddim=True, seed=1)
    assert shuffled < 0.5, shuffled


@pytest.mark.slow
def test_checkpoint_contents(trained) -> None:
    path, _ = trained
    state = load_checkpoint(path)
    assert state["step"] == 1000
    assert state["config"]["dim"] == D and state["config"]["timesteps"] == 1000
    assert [s for s, _ in state["val_cosine"]] == [500, 1000]
    assert state["val_cosine"][-1][1] > 0.9  # the DDIM validation of the EMA model
    losses = [loss for _, loss in state["losses"]]
    assert losses[-1] < losses[0]
    # "model" is the EMA, not the online weights.
    assert set(state["model"]) == set(state["online"])
    assert any(not torch.equal(state["model"][k], state["online"][k]) for k in state["model"])


def test_resume_is_exact(tmp_path: Path) -> None:
    text, image = _pairs(tmp_path / "data", rows=400)
    short = ("--batch", "32", "--timesteps", "100", "--val-every", "7", "--val-max", "8")
    whole, split = tmp_path / "whole", tmp_path / "split"
    assert main(_train_args(text, image, whole, *short, "--steps", "30")) == 0
    # Interrupted at step 20 (its checkpoint), then resumed to 30 with other checkpoint timing.
    first = ("--steps", "20", "--checkpoint-every", "10")
    assert main(_train_args(text, image, split, *short, *first)) == 0
    resumed = ("--steps", "30", "--resume", "--checkpoint-every", "4")
    assert main(_train_args(text, image, split, *short, *resumed)) == 0
    a, b = load_checkpoint(whole / CHECKPOINT_FILE), load_checkpoint(split / CHECKPOINT_FILE)
    assert a["step"] == b["step"] == 30
    for key in ("model", "online"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), (key, name)
    for sa, sb in zip(
        a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True
    ):
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[name], sb[name])
    assert torch.equal(a["rng"], b["rng"])
    assert a["losses"][-1] == b["losses"][-1]
    assert DiffusionPrior.from_checkpoint(split / CHECKPOINT_FILE).cfg.timesteps == 100


def test_summary_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    text, image = _pairs(tmp_path / "data", rows=100)
    extra = ("--batch", "8", "--timesteps", "20", "--steps", "3", "--val-max", "4")
    assert main(_train_args(text, image, tmp_path / "out", *extra)) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 3 and summary["checkpoint"].endswith(CHECKPOINT_FILE)


def _fails(args: list[str], caplog: pytest.LogCaptureFixture, *words: str) -> None:
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        assert main(args) == 2
    text = " ".join(r.getMessage() for r in caplog.records)
    for word in words:
        assert word in text, (word, text)


def test_clear_errors(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    text, image = _pairs(tmp_path / "a", rows=60)
    short_text, _ = _pairs(tmp_path / "b", rows=50)
    wide_text, _ = _pairs(tmp_path / "c", rows=60, d=16)
    out = tmp_path / "out"
    tiny = ("--batch", "4", "--timesteps", "20", "--steps", "2", "--val-max", "4")
    _fails(_train_args(tmp_path / "nope.npy", image, out, *tiny), caplog, "nope.npy", "no such")
    _fails(_train_args(short_text, image, out, *tiny), caplog, "50 rows", "60")
    _fails(_train_args(wide_text, image, out, *tiny), caplog, "16-d", "32-d")
    _fails(_train_args(text, image, out, *tiny, "--resume"), caplog, "no checkpoint")
    assert main(_train_args(text, image, out, *tiny)) == 0
    _fails(
        _train_args(text, image, out, *tiny, "--resume", "--depth", "3"),
        caplog,
        "different run",
        "depth",
    )
    _fails(_train_args(text, image, out, *tiny, "--resume", "--lr", "1"), caplog, "lr")
    (out / CHECKPOINT_FILE).write_bytes(b"garbage")
    _fails(_train_args(text, image, out, *tiny, "--resume"), caplog, "corrupt")
