"""Weights fetched by name into the Hugging Face cache (clipmesh/weights): the paper's diffusion
prior as the ``paper`` preset takes it, and its offline message, in CLIP's style.

No network: the prior's file is laid out in a fake cache as huggingface_hub lays it out, its
content a tiny prior's checkpoint in the layout the reference's training code saves
(dalle2-pytorch 0.1.9's ``train_diffusion_prior.py``: ``dict(model=..., optimizer=...,
scaler=...)``), for the tiny in-process CLIP (tests/tiny_clip.py). The prior is matched to that
CLIP by ``prior_model``, which is what a prior made for another model is given.
"""

from __future__ import annotations

import hashlib
from io import BytesIO
from pathlib import Path

import pytest
import torch
from small_runs import SMALL, small_sphere
from tiny_clip import TINY_MODEL_NAME, write_tiny_model_dir

from clipmesh.guidance import ClipGuidance, DiffusionPrior, ModelSpec, OfflineError, PriorConfig
from clipmesh.optim.config import preset
from clipmesh.optim.loop import generate
from clipmesh.protocol import encode, iter_messages
from clipmesh.scene import Scene
from clipmesh.worker.messages import StartRequest, Streaming, encode_start
from clipmesh.worker.run import Worker

# Where the reference's README fetches the prior (written out by hand, as it reads there:
# `wget https://huggingface.co/spaces/NasirKhalid24/Dalle2-Diffusion-Prior/resolve/main/
# larger-model.pth`).
PRIOR_REPO = "NasirKhalid24/Dalle2-Diffusion-Prior"
PRIOR_FILE = "larger-model.pth"
PRIOR_URL = f"https://huggingface.co/spaces/{PRIOR_REPO}/resolve/main/{PRIOR_FILE}"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
#: Two iterations of the small run, each reported, no checkpoints: the paper preset otherwise.
PAPER_RUN = {**SMALL, "iterations": 2, "progress_every": 1, "checkpoint_every": 0}


@pytest.fixture(scope="module")
def tiny_prior() -> DiffusionPrior:
    """A tiny prior for the tiny CLIP's 32-d embeddings, 20 diffusion steps."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return DiffusionPrior(PriorConfig(dim=32, depth=1, heads=2, dim_head=16, timesteps=20))


def published_checkpoint(prior: DiffusionPrior) -> dict:
    """What the reference's training code saves: the prior's state dict, the AdamW state of
    dalle2-pytorch's ``get_optimizer`` (two parameter groups, decay and none) after one step,
    and the disabled GradScaler's state."""
    params = list(prior.net.parameters())
    optimizer = torch.optim.AdamW(
        [
            {"params": [p for p in params if p.ndim >= 2]},
            {"params": [p for p in params if p.ndim < 2], "weight_decay": 0},
        ],
        lr=1.1e-4,
        weight_decay=6.02e-2,
    )
    for p in params:
        p.grad = torch.zeros_like(p)
    optimizer.step()
    for p in params:
        p.grad = None
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    return {
        "model": prior.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict(),
    }


def put_in_hub_cache(cache: Path, checkpoint: dict) -> Path:
    """The checkpoint as huggingface_hub leaves a Space's file in its cache: the content in
    ``blobs/<sha256>``, ``refs/main`` naming the commit, and the snapshot's file a link to the
    blob. Returns the snapshot's path."""
    buffer = BytesIO()
    torch.save(checkpoint, buffer)
    data = buffer.getvalue()
    repo = cache / f"spaces--{PRIOR_REPO.replace('/', '--')}"
    blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
    blob.parent.mkdir(parents=True)
    blob.write_bytes(data)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    snapshot = repo / "snapshots" / COMMIT / PRIOR_FILE
    snapshot.parent.mkdir(parents=True)
    snapshot.symlink_to(Path("..", "..", "blobs", blob.name))
    return snapshot


@pytest.fixture
def hub_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty Hugging Face cache named by the environment (after huggingface_hub read it at
    its import: the engine reads it when it resolves weights), offline, and the prior's
    sample cache in tmp_path."""
    cache = tmp_path / "hf" / "hub"
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("CLIPMESH_CACHE", str(tmp_path / "clipmesh"))
    return cache


def paper_run(guidance: ClipGuidance, seen: list, **changes):
    config = preset("paper", **PAPER_RUN, prior_model=TINY_MODEL_NAME, **changes)
    return generate(
        Scene([small_sphere()], "a teapot"),
        config,
        guidance=guidance,
        on_progress=lambda progress: seen.append(set(progress.parts)),
    )


def test_a_paper_run_uses_the_published_prior_from_the_cache_with_no_flag(
    guidance, tiny_prior, hub_cache, tmp_path
):
    snapshot = put_in_hub_cache(hub_cache, published_checkpoint(tiny_prior))
    seen: list = []
    with_prior = paper_run(guidance, seen)
    assert seen and all("prior" in parts for parts in seen)
    # The target was sampled (from the cached file) and kept for the next run.
    assert len(list((tmp_path / "clipmesh" / "prior").glob("*.pt"))) == 1
    without: list = []
    plain = paper_run(guidance, without, prior_checkpoint=None)
    assert without and not any("prior" in parts for parts in without)
    assert with_prior.losses[0] != plain.losses[0]
    assert snapshot.is_symlink()  # read where huggingface_hub put it, not copied elsewhere


def test_a_paper_run_without_the_prior_weights_stops_before_its_first_iteration(
    guidance, hub_cache
):
    seen: list = []
    with pytest.raises(OfflineError) as error:
        paper_run(guidance, seen)
    assert seen == []
    message = str(error.value)
    assert message.startswith("Cannot load the diffusion prior 'paper'"), message
    for part in (
        PRIOR_FILE,
        PRIOR_URL,
        str(hub_cache),
        f"hf download {PRIOR_REPO} {PRIOR_FILE} --repo-type space --cache-dir {hub_cache}",
        f"spaces--{PRIOR_REPO.replace('/', '--')}",
        "(HF_HUB_OFFLINE=1 is set)",
    ):
        assert part in message, (part, message)
    assert not hub_cache.exists()  # nothing written


def test_an_unreachable_hub_is_the_same_message_after_one_probe(guidance, hub_cache, monkeypatch):
    import socket

    attempts = []

    def connect(sock, address):
        attempts.append(address)
        raise ConnectionRefusedError("nothing listens here")

    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setattr(socket.socket, "connect", connect)
    with pytest.raises(OfflineError, match="could not be reached") as error:
        paper_run(guidance, [])
    assert len(attempts) == 1  # one probe, no retry loop
    assert f"hf download {PRIOR_REPO} {PRIOR_FILE} --repo-type space" in str(error.value)


def test_clip_and_the_prior_say_a_missing_file_the_same_way(guidance, hub_cache):
    with pytest.raises(OfflineError) as clip_error:
        ClipGuidance([ModelSpec("ViT-B-32", "openai")])
    with pytest.raises(OfflineError) as prior_error:
        paper_run(guidance, [])
    for message in (str(clip_error.value), str(prior_error.value)):
        lines = message.splitlines()
        assert lines[0].endswith(
            "the weights are not in the local cache and cannot be downloaded "
            "(HF_HUB_OFFLINE=1 is set)."
        )
        assert lines[1].startswith("Fetch the file ") and "of the Hugging Face Hub" in lines[1]
        assert lines[2].strip().startswith("https://")
        assert f"and put it into the Hugging Face cache '{hub_cache}'" in lines[3]
        assert lines[4].strip().startswith("hf download ")
        assert lines[-1].startswith("Or save the file anywhere and pass its path")


def test_a_local_prior_file_is_still_a_file(guidance, tiny_prior, hub_cache, tmp_path):
    path = tmp_path / "my-prior.pth"
    torch.save(published_checkpoint(tiny_prior), path)
    seen: list = []
    paper_run(guidance, seen, prior_checkpoint=str(path))
    assert seen and all("prior" in parts for parts in seen)
    with pytest.raises(FileNotFoundError, match="no diffusion prior checkpoint at"):
        paper_run(guidance, [], prior_checkpoint=str(tmp_path / "missing.pth"))


def _worker(request: StartRequest) -> tuple[int, list]:
    frames_out = BytesIO()
    code = Worker(BytesIO(encode("start", *encode_start(request))), frames_out).run()
    return code, list(iter_messages(BytesIO(frames_out.getvalue())))


def test_the_worker_reports_a_missing_prior_as_offline_before_the_run(hub_cache, tmp_path):
    model = write_tiny_model_dir(tmp_path / "tiny")
    config = {**PAPER_RUN, "clip_models": [[model, None]], "prior_model": model}
    request = StartRequest("a teapot", [small_sphere()], "paper", config, Streaming(every=1))
    code, messages = _worker(request)
    assert code == 1
    assert [m.type for m in messages if m.type != "log"] == ["error"]
    error = messages[-1].fields
    assert error["kind"] == "offline" and not error["traceback"]
    assert PRIOR_URL in error["message"] and str(hub_cache) in error["message"]


def test_the_worker_refuses_a_prior_for_another_clip_model_as_input(hub_cache, tmp_path):
    model = write_tiny_model_dir(tmp_path / "tiny")
    config = {**PAPER_RUN, "clip_models": [[model, None]]}  # the paper prior: ViT-B-32's
    request = StartRequest("a teapot", [small_sphere()], "paper", config, Streaming(every=1))
    code, messages = _worker(request)
    assert code == 2
    assert [m.type for m in messages if m.type != "log"] == ["error"]
    error = messages[-1].fields
    assert error["kind"] == "input" and "ViT-B-32" in error["message"]


# One spelling of a model name: open_clip's. The tiny CLIP's registered name,
# "clipmesh-tiny-test", spelled with a slash as "ViT-B/32" is, names the same model.
TINY_SLASHED = "clipmesh-tiny/test"


def test_both_spellings_of_a_model_name_are_one_model():
    from clipmesh.weights import canonical_model_name

    assert ModelSpec("ViT-B/32").name == "ViT-B-32" == ModelSpec("ViT-B-32").name
    assert ModelSpec("ViT-B/32", "openai") == ModelSpec("ViT-B-32", "openai")
    # Names that hold a repo or a path keep their slashes.
    for name in ("hf-hub:org/repo", "local-dir:/some/folder"):
        assert ModelSpec(name, None).name == name == canonical_model_name(name)


@pytest.mark.parametrize(
    ("guidance_name", "prior_model"),
    [(TINY_SLASHED, TINY_MODEL_NAME), (TINY_MODEL_NAME, TINY_SLASHED)],
)
def test_a_prior_guides_its_model_whichever_way_either_name_is_spelled(
    tiny_prior, hub_cache, tmp_path, guidance_name, prior_model
):
    from tiny_clip import register_tiny_config

    register_tiny_config()
    guidance = ClipGuidance([ModelSpec(guidance_name, None)])
    assert guidance.names == [TINY_MODEL_NAME]
    path = tmp_path / "prior.pth"
    torch.save(published_checkpoint(tiny_prior), path)
    seen: list = []
    config = preset("paper", **PAPER_RUN, prior_checkpoint=str(path), prior_model=prior_model)
    generate(
        Scene([small_sphere()], "a teapot"),
        config,
        guidance=guidance,
        on_progress=lambda progress: seen.append(set(progress.parts)),
    )
    assert seen and all("prior" in parts for parts in seen)


def _cli_config(*options: str):
    import argparse

    from clipmesh.cli import generate as cli

    parser = argparse.ArgumentParser(prog="clipmesh")
    cli.add_parser(parser.add_subparsers())
    return cli.config_from_args(parser.parse_args(["generate", "--preset", "paper", *options]))


def test_the_command_line_takes_the_prior_by_name_or_file_or_not_at_all(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _cli_config().prior_checkpoint == "paper"  # the preset's
    assert _cli_config("--prior", "paper").prior_checkpoint == "paper"  # a name stays a name
    assert _cli_config("--prior", "my.pth").prior_checkpoint == str(tmp_path / "my.pth")
    assert _cli_config("--no-prior").prior_checkpoint is None
    with pytest.raises(SystemExit):
        _cli_config("--prior", "paper", "--no-prior")
