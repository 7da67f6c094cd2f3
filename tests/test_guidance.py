"""CLIP guidance (clipmesh.guidance): embeddings, loss, ensembles, text cache, weights loading.

Tiny in-process open_clip models (tests/tiny_clip.py) stand in for the real ones: no weights
can be downloaded here. The references are open_clip's own: the model's ``encode_image`` on a
hand-normalized batch, and open_clip's preprocessing transform applied to a PIL image.
"""

from __future__ import annotations

import http.server
import logging
import socket
import threading
import warnings
from pathlib import Path

import numpy as np
import open_clip
import pytest
import torch
import torch.nn.functional as F
from devices import device_params
from huggingface_hub.file_download import http_get
from PIL import Image
from tiny_clip import (
    TINY_MODEL_NAME,
    guidance_from_models,
    make_tiny_clip,
    make_tiny_guidance,
    tiny_tokenizer,
)

from clipmesh import liveness
from clipmesh.guidance import ClipGuidance, ModelSpec, OfflineError, resolve_weights
from clipmesh.weights import clip_models, hub

# The pinned open_clip's pretrained config for ViT-B-32 / openai, written out by hand so a
# change in what open_clip downloads shows up here.
OPENAI_B32_REPO = "timm/vit_base_patch32_clip_224.openai"
OPENAI_B32_FILE = "open_clip_model.safetensors"


def smooth_images(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    """[B,size,size,3] in [0, 1]: low-frequency colour fields (upsampled 4x4 noise).

    Smooth, so that two different antialiased resamplers (torch's and PIL's) agree closely.
    """
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 3, 4, 4, generator=generator)
    fine = F.interpolate(coarse, size=(size, size), mode="bilinear", align_corners=True)
    return fine.permute(0, 2, 3, 1).contiguous()


@pytest.fixture
def connections(monkeypatch: pytest.MonkeyPatch) -> list:
    """The address of every socket connection attempted during the test, in order."""
    attempts: list = []
    real_connect, real_connect_ex = socket.socket.connect, socket.socket.connect_ex

    def connect(sock: socket.socket, address) -> None:
        attempts.append(address)
        return real_connect(sock, address)

    def connect_ex(sock: socket.socket, address) -> int:
        attempts.append(address)
        return real_connect_ex(sock, address)

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)
    return attempts


@pytest.fixture
def hub_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """How often the guidance asked the Hub for a file's metadata and for a download."""
    calls = {"get_hf_file_metadata": 0, "hf_hub_download": 0}
    for name in calls:
        real = getattr(hub, name)

        def counting(*args, _name=name, _real=real, **kwargs):
            calls[_name] += 1
            return _real(*args, **kwargs)

        monkeypatch.setattr(hub, name, counting)
    return calls


def manual_embeddings(model: torch.nn.Module, images: torch.Tensor, size: int) -> torch.Tensor:
    """The model's own encode_image on a batch resized and normalized by hand."""
    x = images.permute(0, 3, 1, 2)
    if x.shape[-1] != size:
        x = F.interpolate(x, size=(size, size), mode="bicubic", antialias=True)
    mean = torch.tensor(open_clip.OPENAI_DATASET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(open_clip.OPENAI_DATASET_STD).view(1, 3, 1, 1)
    return F.normalize(model.encode_image((x - mean) / std), dim=-1)


# --------------------------------------------------------------------------------------------
# Embeddings


def test_encode_images_normalized_and_differentiable(guidance: ClipGuidance) -> None:
    images = smooth_images(3, 64).requires_grad_(True)
    (embeddings,) = guidance.encode_images(images)
    assert embeddings.shape == (3, 32)
    assert embeddings.dtype == torch.float32
    torch.testing.assert_close(embeddings.norm(dim=-1), torch.ones(3))
    # A loss on one image's embedding reaches exactly that image's pixels.
    embeddings[1].sum().backward()
    assert images.grad is not None and torch.isfinite(images.grad).all()
    assert images.grad[1].abs().sum() > 0
    assert images.grad[0].abs().sum() == 0 and images.grad[2].abs().sum() == 0


@pytest.mark.parametrize("size", [32, 64, 100])
def test_encode_images_equals_encode_image_on_manual_batch(
    guidance: ClipGuidance, size: int
) -> None:
    # 32: already the input size (no resize); 64, 100: antialiased bicubic downsampling.
    model = guidance.members[0].model
    images = smooth_images(2, size, seed=size)
    with torch.no_grad():
        (got,) = guidance.encode_images(images)
        expected = manual_embeddings(model, images, 32)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_encode_images_matches_open_clip_pil_preprocessing() -> None:
    # An independent path: open_clip's eval transform (PIL bicubic resize, ToTensor,
    # Normalize) on a uint8 PIL image, into the same model.
    model, tokenizer = make_tiny_clip(seed=0)
    guidance = guidance_from_models([(model, tokenizer)])
    pixels = (smooth_images(1, 96, seed=3)[0].numpy() * 255).round().astype(np.uint8)
    preprocess = open_clip.image_transform(32, is_train=False)
    reference_input = preprocess(Image.fromarray(pixels))[None]
    with torch.no_grad():
        reference = F.normalize(model.encode_image(reference_input), dim=-1)
        (got,) = guidance.encode_images(torch.from_numpy(pixels)[None].float() / 255)
    # Bicubic in torch and in PIL differ slightly; a wrong mean/std, channel order or
    # orientation would be far off (checked below), a matching pipeline is within 1e-2.
    assert (got - reference).abs().max() < 1e-2
    with torch.no_grad():
        (flipped,) = guidance.encode_images(torch.from_numpy(pixels[:, ::-1].copy())[None] / 255)
        (bgr,) = guidance.encode_images(torch.from_numpy(pixels[..., ::-1].copy())[None] / 255)
    assert (flipped - reference).abs().max() > 5e-2
    assert (bgr - reference).abs().max() > 5e-2


def test_downsampling_is_antialiased(guidance: ClipGuidance) -> None:
    # A one-pixel checkerboard shrunk 3x: antialiased, it is flat grey to the model; point
    # sampled (plain bicubic), it would stay a black-and-white pattern.
    i = torch.arange(96)
    checkerboard = ((i[:, None] + i[None, :]) % 2).float()[None, :, :, None].expand(1, 96, 96, 3)
    grey = torch.full((1, 96, 96, 3), 0.5)
    with torch.no_grad():
        (a,) = guidance.encode_images(checkerboard)
        (b,) = guidance.encode_images(grey)
    assert (a - b).abs().max() < 2e-3


def test_encode_images_rejects_channels_first(guidance: ClipGuidance) -> None:
    with pytest.raises(ValueError, match=r"\[B,H,W,3\]"):
        guidance.encode_images(torch.rand(2, 3, 32, 32))


def test_encode_text_normalized_and_constant(guidance: ClipGuidance) -> None:
    (embeddings,) = guidance.encode_text(["a red chair", "a blue car"])
    assert embeddings.shape == (2, 32) and not embeddings.requires_grad
    torch.testing.assert_close(embeddings.norm(dim=-1), torch.ones(2))
    model = guidance.members[0].model
    tokens = tiny_tokenizer()(["a red chair", "a blue car"])
    with torch.no_grad():
        expected = F.normalize(model.encode_text(tokens), dim=-1)
    torch.testing.assert_close(embeddings, expected, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Loss


def test_loss_with_prompts_is_minus_mean_cosine(guidance: ClipGuidance) -> None:
    images = smooth_images(4, 64, seed=1).requires_grad_(True)
    (image_embeddings,) = guidance.encode_images(images)
    prompts = ["a chair", "a car", "a lamp", "a vase"]
    (text,) = guidance.encode_text(prompts)

    one = guidance.loss(images, "a chair")
    expected_one = -(image_embeddings @ text[0]).mean()
    torch.testing.assert_close(one, expected_one)

    each = guidance.loss(images, prompts)
    expected_each = -torch.stack([image_embeddings[i] @ text[i] for i in range(4)]).mean()
    torch.testing.assert_close(each, expected_each)
    assert not torch.allclose(one, each)

    each.backward()
    assert images.grad is not None and images.grad.abs().sum() > 0

    with pytest.raises(ValueError, match="prompts"):
        guidance.loss(images, ["a", "b"])
    with pytest.raises(ValueError, match="exactly one"):
        guidance.loss(images)


def test_ensemble_loss_is_mean_of_single_losses() -> None:
    single = [make_tiny_guidance(seed=s) for s in (0, 1)]
    ensemble = make_tiny_guidance(seed=(0, 1))
    assert ensemble.input_sizes == [32, 32]
    images = smooth_images(3, 64, seed=2)
    with torch.no_grad():
        losses = [g.loss(images, "a wooden table") for g in single]
        got = ensemble.loss(images, "a wooden table")
    # Different seeds, different models: the mean is not either one.
    assert abs(losses[0].item() - losses[1].item()) > 1e-4
    torch.testing.assert_close(got, (losses[0] + losses[1]) / 2)
    text = ensemble.encode_text(["a wooden table"])
    assert len(text) == 2 and not torch.allclose(text[0], text[1])


def test_loss_with_target_embeddings(guidance: ClipGuidance) -> None:
    reference = smooth_images(2, 64, seed=5)
    images = smooth_images(2, 64, seed=6).requires_grad_(True)
    with torch.no_grad():
        (ref_embeddings,) = guidance.encode_images(reference)
        (image_embeddings,) = guidance.encode_images(images)

    # [B, D]: each image against its own target.
    loss = guidance.loss(images, targets=[ref_embeddings])
    expected = -(image_embeddings * ref_embeddings).sum(-1).mean()
    torch.testing.assert_close(loss, expected.detach())
    loss.backward()
    assert images.grad is not None and images.grad.abs().sum() > 0

    # [D], unnormalized: normalized here, one target for all images.
    with torch.no_grad():
        loss_one = guidance.loss(images, targets=[3.0 * ref_embeddings[0]])
    torch.testing.assert_close(loss_one, -(image_embeddings @ ref_embeddings[0]).mean())

    # An image against its own embedding: cosine 1.
    with torch.no_grad():
        torch.testing.assert_close(
            guidance.loss(reference, targets=[ref_embeddings]), -torch.ones(())
        )

    with pytest.raises(ValueError, match="targets for 1 models"):
        guidance.loss(images, targets=[ref_embeddings, ref_embeddings])
    with pytest.raises(ValueError, match="give \\[D\\] or \\[B,D\\]"):
        guidance.loss(images, targets=[ref_embeddings[:, :16]])


def test_text_encoder_runs_once_per_prompt() -> None:
    guidance = make_tiny_guidance(seed=0)
    model = guidance.members[0].model
    encoded: list[int] = []  # rows per call of the model's text encoder
    original = model.encode_text

    def counting_encode_text(tokens: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        encoded.append(tokens.shape[0])
        return original(tokens, *args, **kwargs)

    model.encode_text = counting_encode_text
    first = guidance.encode_text(["a cat", "a dog"])[0]
    assert encoded == [2]
    again = guidance.encode_text(["a dog", "a cat", "a bird", "a bird"])[0]
    assert encoded == [2, 1]  # only "a bird", once
    torch.testing.assert_close(again[:2], first.flip(0))
    torch.testing.assert_close(again[2], again[3])
    images = smooth_images(2, 32)
    for _ in range(3):
        guidance.loss(images, "a cat")
        guidance.loss(images, ["a dog", "a bird"])
    assert encoded == [2, 1]


def test_models_are_frozen_and_stay_in_eval(guidance: ClipGuidance) -> None:
    assert all(not p.requires_grad for p in guidance.parameters())
    guidance.train()
    try:
        assert not any(m.training for m in guidance.members[0].model.modules())
    finally:
        guidance.eval()


def test_precision_is_float32_on_the_cpu_by_default_and_bfloat16_when_asked(
    guidance: ClipGuidance,
) -> None:
    """ "auto" on the CPU is float32 to the bit; bfloat16 autocast changes the numbers (so it
    ran) but keeps the embeddings' and the gradients' directions; a precision not offered is
    refused."""
    images = smooth_images(2, 64)

    def embedding_and_gradient():
        pixels = images.clone().requires_grad_(True)
        loss = guidance.loss(pixels, "a cat")
        return guidance.encode_images(pixels)[0].detach(), torch.autograd.grad(loss, pixels)[0]

    assert guidance.precision == "auto"
    auto = embedding_and_gradient()
    guidance.precision = "float32"
    try:
        exact = embedding_and_gradient()
        guidance.precision = "bfloat16"
        reduced = embedding_and_gradient()
    finally:
        guidance.precision = "auto"
    assert torch.equal(auto[0], exact[0]) and torch.equal(auto[1], exact[1])
    assert not torch.equal(reduced[0], exact[0]) and reduced[0].dtype == torch.float32
    assert F.cosine_similarity(reduced[0], exact[0]).min() > 0.99
    assert F.cosine_similarity(reduced[1].flatten(1), exact[1].flatten(1)).min() > 0.9
    with pytest.raises(ValueError, match="precision must be one of"):
        ClipGuidance(models=[], precision="float64")


@pytest.mark.parametrize("device", device_params(include_cpu=False))
def test_accelerator_matches_cpu(device: str) -> None:
    # bf16 autocast on CUDA (float32 on MPS): embeddings close to the CPU float32 ones.
    cpu = make_tiny_guidance(seed=0)
    accelerated = make_tiny_guidance(seed=0, device=device)
    images = smooth_images(2, 64)
    with torch.no_grad():
        expected = cpu.encode_images(images)[0]
        got = accelerated.encode_images(images.to(device))[0]
        text_cpu = cpu.encode_text(["a cat"])[0]
        text = accelerated.encode_text(["a cat"])[0]
    assert got.dtype == torch.float32 and got.device.type == device
    assert F.cosine_similarity(got.cpu(), expected).min() > 0.99
    assert F.cosine_similarity(text.cpu(), text_cpu).min() > 0.99


# --------------------------------------------------------------------------------------------
# Weights: offline message, cache lookup, local files


def test_offline_error_names_model_file_and_cache(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    connections: list,
    hub_calls: dict[str, int],
) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cache = tmp_path / "hf-cache"
    with (
        warnings.catch_warnings(record=True) as caught,
        caplog.at_level(logging.WARNING),
        pytest.raises(OfflineError) as error,
    ):
        warnings.simplefilter("always")
        ClipGuidance([ModelSpec("ViT-B-32", "openai")], offline=True, cache_dir=cache)
    message = str(error.value)
    for part in ("ViT-B-32", "openai", OPENAI_B32_REPO, OPENAI_B32_FILE, str(cache)):
        assert part in message
    assert "offline=True" in message
    assert caught == [] and caplog.records == []  # no retry warnings, nothing else either
    # At once: not one request, not one connection (a timeout or retry loop would need them).
    assert hub_calls == {"get_hf_file_metadata": 0, "hf_hub_download": 0}
    assert connections == []
    assert not cache.exists()  # nothing written


def test_offline_ensemble_reports_every_missing_file(tmp_path: Path) -> None:
    specs = [ModelSpec("ViT-B-32", "openai"), ModelSpec("ViT-B-16", "laion2b_s34b_b88k")]
    with pytest.raises(OfflineError) as error:
        ClipGuidance(specs, offline=True, cache_dir=tmp_path)
    message = str(error.value)
    assert OPENAI_B32_REPO in message and "laion/CLIP-ViT-B-16-laion2B-s34B-b88K" in message


def test_offline_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(OfflineError, match="HF_HUB_OFFLINE=1 is set"):
        resolve_weights(ModelSpec("ViT-B-16", "laion2b_s34b_b88k"), cache_dir=tmp_path)


def test_unreachable_hub_fails_fast_without_retries(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    connections: list,
    hub_calls: dict[str, int],
) -> None:
    # Downloads allowed, but the Hub endpoint refuses connections (port 9, nothing listens):
    # one probe, no retry loop, the same single message.
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    with (
        warnings.catch_warnings(record=True) as caught,
        caplog.at_level(logging.WARNING),
        pytest.raises(OfflineError, match="could not be reached") as error,
    ):
        warnings.simplefilter("always")
        resolve_weights(ModelSpec("ViT-L-14", "openai"), cache_dir=tmp_path, offline=False)
    # One metadata request, one refused connection, no download attempt.
    assert hub_calls == {"get_hf_file_metadata": 1, "hf_hub_download": 0}
    assert connections == [("127.0.0.1", 9)]
    assert caught == [] and caplog.records == []
    assert "timm/vit_large_patch14_clip_224.openai" in str(error.value)


def test_a_download_moves_the_progress_mark_with_every_chunk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The weights' download, through huggingface_hub's own loop (its 10 MiB chunks), moves the
    process's progress mark by the bytes so far; no bar is shown (no terminal)."""
    size = 21 << 20  # two whole chunks and a part
    payload = bytes(size)

    class Weights(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Length", str(size))
            self.end_headers()
            self.wfile.write(payload)

        def log_message(self, *args) -> None:
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Weights)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_port}/open_clip_model.safetensors"

    def download(repo_id, filename, *, tqdm_class, **kwargs) -> str:
        """hf_hub_download's own transfer, from the local server."""
        target = tmp_path / filename
        with open(target, "wb") as file:
            http_get(url, file, expected_size=size, tqdm_class=tqdm_class)
        return str(target)

    marks = []
    mark = liveness.mark

    def recording_mark(*args) -> None:
        mark(*args)
        marks.append(liveness.current())

    monkeypatch.setattr(liveness, "mark", recording_mark)
    monkeypatch.setattr(hub, "get_hf_file_metadata", lambda *a, **k: None)
    monkeypatch.setattr(hub, "hf_hub_download", download)
    try:
        path = hub.download_hub_file("org/repo", [OPENAI_B32_FILE], tmp_path)
    finally:
        server.shutdown()
        server.server_close()
    assert Path(path).stat().st_size == size
    mib = 1 << 20
    downloading = [m.count for m in marks if m.phase == liveness.DOWNLOADING]
    assert downloading == [0, 10 * mib, 20 * mib, 21 * mib], downloading


def test_cached_weights_are_used_without_network(tmp_path: Path) -> None:
    # The layout hf_hub_download leaves in the cache: refs/main -> snapshots/<commit>/file.
    repo = tmp_path / f"models--{OPENAI_B32_REPO.replace('/', '--')}"
    commit = "0123456789abcdef0123456789abcdef01234567"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    weights = repo / "snapshots" / commit / OPENAI_B32_FILE
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"not really weights")
    found = resolve_weights(ModelSpec("ViT-B-32", "openai"), cache_dir=tmp_path, offline=True)
    assert found is not None and Path(found) == weights


def test_missing_local_file_and_unknown_tag(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "weights.safetensors"
    with pytest.raises(FileNotFoundError, match="not found") as error:
        ClipGuidance([ModelSpec(TINY_MODEL_NAME, str(missing))])
    assert str(missing) in str(error.value)
    with pytest.raises(ValueError, match=r"Unknown pretrained tag 'opena'.*'openai'"):
        resolve_weights(ModelSpec("ViT-B-32", "opena"), offline=True)
    with pytest.raises(ValueError, match="Unknown open_clip model"):
        resolve_weights(ModelSpec("ViT-B-33", "openai"), offline=True)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_local_weights_file_loads_identically(tmp_path: Path, suffix: str) -> None:
    model, tokenizer = make_tiny_clip(seed=7)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    path = tmp_path / f"tiny{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(state, path)
    else:
        torch.save(state, path)
    reference = guidance_from_models([(model, tokenizer)])
    loaded = ClipGuidance([ModelSpec(TINY_MODEL_NAME, str(path))], offline=True)
    images = smooth_images(2, 64, seed=8)
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.encode_images(images)[0], reference.encode_images(images)[0], rtol=0, atol=0
        )
        torch.testing.assert_close(
            loaded.encode_text(["a cat"])[0], reference.encode_text(["a cat"])[0], rtol=0, atol=0
        )
    # And a different seed's file gives different embeddings (the file was really read).
    other = ClipGuidance([ModelSpec(TINY_MODEL_NAME, None)])
    with torch.no_grad():
        assert not torch.allclose(
            other.encode_images(images)[0], reference.encode_images(images)[0]
        )


def test_the_load_log_says_where_the_weights_came_from(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A shipped model carries its weights in its folder: the log names that folder, not
    "random weights" (issue 15); "random weights" only where they are."""
    from safetensors.torch import save_file
    from tiny_clip import write_tiny_model_dir

    from clipmesh.guidance.shipped import shipped_model_dir

    model, _ = make_tiny_clip(seed=3)
    weights = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, weights)
    folder = write_tiny_model_dir(tmp_path / "folder")
    specs = [
        (ModelSpec("offline-shapes", None), str(shipped_model_dir("offline-shapes"))),
        (ModelSpec(folder, None), folder.removeprefix("local-dir:")),
        (ModelSpec(TINY_MODEL_NAME, str(weights)), str(weights)),
        (ModelSpec(TINY_MODEL_NAME, None), "random weights"),
    ]
    for spec, source in specs:
        caplog.clear()
        with caplog.at_level(logging.INFO, logger=clip_models.__name__):
            clip_models.load_model(spec, offline=True)
        (line,) = [r.getMessage() for r in caplog.records if r.name == clip_models.__name__]
        assert line.startswith(f"Loaded CLIP {spec.name} ({source}) on cpu: input ")
