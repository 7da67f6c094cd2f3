"""Score distillation (clipmesh/guidance/sds.py): the loss against its closed form with
recording stand-in models, its schedule and view prompts, and one optimizer step through the
real latent path of a tiny random Stable-Diffusion-architecture model (tests/tiny_diffusion.py),
loaded from a folder and from a Hugging Face cache offline."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from small_runs import small_config, small_sphere
from tiny_diffusion import RESOLUTION, write_tiny_diffusion

from clipmesh.guidance.sds import (
    VIEWS,
    ScoreDistillation,
    noise_weights,
    sample_timesteps,
    timestep_bounds,
    view_names,
)
from clipmesh.optim.loop import generate
from clipmesh.render.camera import orbit_eye, sample_cameras, shift_cameras, view_angles
from clipmesh.scene import Scene
from clipmesh.weights.hub import OfflineError

pytest.importorskip("diffusers")

COMMIT = "0123456789abcdef0123456789abcdef01234567"


def sd_alphas() -> torch.Tensor:
    """Stable Diffusion's alphas_cumprod (scaled linear betas 0.00085 to 0.012, 1000 steps),
    written out from its definition."""
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float32) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


class RecordingModel:
    """A stand-in DiffusionModel: latents are channels 0-1 of the pixels times 2 minus 1 (so
    d latents / d pixels is 2 there, 0 in channel 2), each prompt's conditioning is its length,
    and the noise prediction is ``predict(noisy, t, text, latents)``; every call is kept."""

    resolution = 8

    def __init__(self, predict) -> None:
        self.alphas_cumprod = sd_alphas()
        self.predict = predict
        self.prompts: list[list[str]] = []
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.latents: torch.Tensor | None = None

    def encode_text(self, prompts):
        self.prompts.append(list(prompts))
        return torch.tensor([[[float(len(p))]] for p in prompts])

    def encode_images(self, pixels, generator):
        latents = pixels[:, :2] * 2.0 - 1.0
        self.latents = latents.detach()
        return latents

    def predict_noise(self, noisy, t, text):
        self.calls.append((noisy.clone(), t.clone(), text.clone()))
        return self.predict(noisy, t, text, self.latents)


def true_noise(noisy, t, text, latents):
    """The noise that made ``noisy`` from the latents, for both branches."""
    a = sd_alphas()[t].view(-1, 1, 1, 1)
    return (noisy - a.sqrt() * torch.cat([latents, latents])) / (1.0 - a).sqrt()


def sds_of(model, images, *, scale=100.0, angles=None, progress=0.0, negative="", seed=0):
    distillation = ScoreDistillation(model, guidance_scale=scale)
    generator = torch.Generator().manual_seed(seed)
    return distillation.loss(images, "a red cube", negative, angles, progress, generator)


def test_a_model_that_predicts_the_true_noise_gives_no_gradient():
    images = torch.rand(3, 8, 8, 3, requires_grad=True)
    sds_of(RecordingModel(true_noise), images).backward()
    assert images.grad.abs().max() < 1e-4
    # The same images under a model that predicts no noise do get a gradient.
    zero = RecordingModel(lambda noisy, *_: torch.zeros_like(noisy))
    images.grad = None
    sds_of(zero, images).backward()
    assert images.grad.abs().max() > 1e-2


@pytest.mark.parametrize("scale", [1.0, 7.5, 100.0])
def test_the_gradient_is_the_guided_noise_residual_in_closed_form(scale):
    """d loss / d latents = w(t) (eps_u + s (eps_c - eps_u) - eps) / B, with eps the noise
    that made the noisy latents the model saw, eps_c its prediction told the prompt with the
    view's suffix and eps_u told the negative prompt."""

    def by_prompt(noisy, t, text, latents):
        return 0.01 * text[:, 0, 0].view(-1, 1, 1, 1) * torch.ones_like(noisy)

    model = RecordingModel(by_prompt)
    images = torch.rand(4, 8, 8, 3, requires_grad=True)
    azimuth = torch.tensor([0.0, 90.0, 180.0, 10.0])
    elevation = torch.tensor([5.0, 5.0, 5.0, 75.0])
    sds_of(model, images, scale=scale, angles=(azimuth, elevation), negative="blurry").backward()

    suffixes = [VIEWS[v] for v in ("front", "side", "back", "overhead")]
    prompts = [f"a red cube{s}" for s in suffixes] + ["blurry"] * 4
    assert model.prompts == [list(dict.fromkeys(prompts))]  # each text encoded once
    ((noisy, t, text),) = model.calls
    assert text[:, 0, 0].tolist() == [float(len(p)) for p in prompts]
    assert torch.equal(t[:4], t[4:]) and torch.equal(noisy[:4], noisy[4:])
    alphas = sd_alphas()
    a = alphas[t[:4]].view(-1, 1, 1, 1)
    latents = images.detach().permute(0, 3, 1, 2)[:, :2] * 2.0 - 1.0
    noise = (noisy[:4] - a.sqrt() * latents) / (1.0 - a).sqrt()
    cond = 0.01 * torch.tensor([float(len(p)) for p in prompts[:4]]).view(-1, 1, 1, 1)
    uncond = 0.01 * len("blurry")
    expected = (1.0 - a) * (uncond + scale * (cond - uncond) - noise) / 4
    grad = images.grad.permute(0, 3, 1, 2)
    torch.testing.assert_close(grad[:, :2], 2.0 * expected, atol=1e-4, rtol=1e-4)
    assert torch.equal(grad[:, 2], torch.zeros_like(grad[:, 2]))


def test_renders_are_resized_to_the_models_resolution():
    model = RecordingModel(lambda noisy, *_: torch.zeros_like(noisy))
    images = torch.rand(2, 20, 20, 3, requires_grad=True)
    sds_of(model, images).backward()
    ((noisy, _, _),) = model.calls
    assert noisy.shape == (4, 2, 8, 8)
    assert images.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("azimuth", "elevation", "view"),
    [
        (0, 0, "front"), (44, 10, "front"), (-44, 10, "front"), (359, 0, "front"),
        (46, 0, "side"), (90, 30, "side"), (-90, 59, "side"), (134, 0, "side"),
        (136, 0, "back"), (180, 0, "back"), (-170, 20, "back"),
        (0, 61, "overhead"), (180, 89, "overhead"),
    ],
)  # fmt: skip
def test_view_names_by_azimuth_and_elevation(azimuth, elevation, view):
    names = view_names(torch.tensor([float(azimuth)]), torch.tensor([float(elevation)]))
    assert names == [view]


def test_view_angles_invert_the_orbit_even_after_repositioning():
    azimuth = torch.tensor([0.0, 45.0, 135.0, -100.0, 170.0], dtype=torch.float64)
    elevation = torch.tensor([0.0, 10.0, 45.0, 80.0, 30.0], dtype=torch.float64)
    centre = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    eye = orbit_eye(centre, torch.full((5,), 7.0, dtype=torch.float64), azimuth, elevation)
    cameras = sample_cameras(5, generator=torch.Generator().manual_seed(0))
    cameras.eye, cameras.target = eye, centre.expand(5, 3)
    moved = shift_cameras(cameras, torch.tensor([[0.3, -0.2, 0.1]] * 5))
    for cams in (cameras, moved):
        found_azimuth, found_elevation = view_angles(cams)
        torch.testing.assert_close(found_azimuth, azimuth)
        torch.testing.assert_close(found_elevation, elevation)


def test_the_noise_level_range_anneals_its_upper_end():
    assert timestep_bounds(0.0, 1000, 0.02, (0.98, 0.5)) == (20, 980)
    assert timestep_bounds(0.5, 1000, 0.02, (0.98, 0.5)) == (20, 740)
    assert timestep_bounds(1.0, 1000, 0.02, (0.98, 0.5)) == (20, 500)
    assert timestep_bounds(2.0, 1000, 0.02, (0.98, 0.5)) == (20, 500)  # clamped to the run
    assert timestep_bounds(0.0, 1000, 0.6, (0.98, 0.5))[0] == 600
    assert timestep_bounds(1.0, 1000, 0.6, (0.98, 0.5)) == (600, 600)  # never below low
    drawn = sample_timesteps(4000, 3, 6, torch.Generator().manual_seed(1))
    assert set(drawn.tolist()) == {3, 4, 5, 6}


def test_noise_weights_in_closed_form():
    alphas = sd_alphas()
    t = torch.tensor([20, 500, 980])
    a = alphas[t].view(-1, 1, 1, 1)
    torch.testing.assert_close(noise_weights(alphas, t, "sds"), 1.0 - a)
    torch.testing.assert_close(noise_weights(alphas, t, "uniform"), torch.ones_like(a))
    torch.testing.assert_close(noise_weights(alphas, t, "fantasia3d"), a.sqrt() * (1.0 - a))
    # Stable Diffusion's schedule, as its scheduler makes it.
    from diffusers import DDPMScheduler

    scheduler = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    torch.testing.assert_close(scheduler.alphas_cumprod, alphas)
    with pytest.raises(ValueError, match="weighting"):
        noise_weights(alphas, t, "snr")


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory) -> Path:
    return write_tiny_diffusion(tmp_path_factory.mktemp("tiny-sd") / "model")


def sds_config(folder: Path, **changes):
    settings = {"guidance": "sds", "iterations": 1, "checkpoint_every": 0, **changes}
    return small_config(diffusion_model=str(folder), render_res=RESOLUTION, **settings)


def run(scene: Scene, config):
    return generate(scene, config).objects[0]


def test_one_step_of_a_real_latent_model_reaches_vertices_texture_and_normal_map(tiny_folder):
    """One iteration through the VAE encoder, UNet and text encoder moves every trainable
    part (Adam moves a parameter only where its gradient is not zero)."""
    scene = Scene([small_sphere()], "a red cube")
    before = run(scene, sds_config(tiny_folder, iterations=0))
    after = run(scene, sds_config(tiny_folder))
    for name in ("control_vertices", "albedo", "normal_map"):
        moved = np.abs(getattr(after, name) - getattr(before, name)).max()
        assert moved > 1e-4, name


def test_a_seeded_sds_run_repeats_bit_for_bit(tiny_folder):
    """The noise levels, the noise and the VAE's posterior sample all come from the run's
    generator."""
    scene = Scene([small_sphere()], "a red cube")
    first, second = (run(scene, sds_config(tiny_folder, iterations=2)) for _ in range(2))
    assert np.array_equal(first.control_vertices, second.control_vertices)
    assert np.array_equal(first.albedo, second.albedo)


def test_a_pixel_space_model_without_a_vae_guides_too(tmp_path):
    folder = write_tiny_diffusion(tmp_path / "pixel", latent=False)
    scene = Scene([small_sphere()], "a red cube")
    before = run(scene, sds_config(folder, iterations=0))
    after = run(scene, sds_config(folder))
    assert np.abs(after.albedo - before.albedo).max() > 1e-4


def test_painting_a_mesh_by_sds_keeps_its_geometry_bit_for_bit(tiny_folder):
    mesh = small_sphere(trainable=frozenset({"texture"}))
    scene = Scene([mesh], "a red cube")
    result = run(scene, sds_config(tiny_folder, iterations=2))
    before = run(scene, sds_config(tiny_folder, iterations=0))
    assert np.array_equal(result.control_vertices, mesh.vertices)
    assert np.array_equal(result.faces, mesh.faces)
    assert np.array_equal(result.uvs, before.uvs)
    assert np.array_equal(result.vertices, before.vertices)
    assert np.abs(result.albedo - before.albedo).max() > 1e-4


def test_clip_and_sds_together_report_both_terms(tiny_folder):
    from tiny_clip import make_tiny_guidance

    parts = []
    generate(
        Scene([small_sphere()], "a red cube"),
        sds_config(tiny_folder, guidance="clip+sds", progress_every=1),
        guidance=make_tiny_guidance(),
        on_progress=lambda p: parts.append(p.parts),
    )
    assert {"clip", "sds", "laplacian"} <= set(parts[-1])
    assert all(math.isfinite(v) for v in parts[-1].values())


def test_a_diffusers_folder_in_the_hugging_face_cache_loads_offline(
    tiny_folder, tmp_path, monkeypatch
):
    """The hub path: a snapshot laid out as huggingface_hub lays it out, found with no network,
    and its weights (not a fresh initialisation) are what the model holds."""
    from safetensors.torch import load_file

    from clipmesh.guidance.diffusion import load_diffusion_model
    from clipmesh.weights.diffusion_models import resolve_diffusion_model

    repo = tmp_path / "models--tiny--sd"
    shutil.copytree(tiny_folder, repo / "snapshots" / COMMIT)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = resolve_diffusion_model("tiny/sd", cache_dir=tmp_path)
    assert folder == repo / "snapshots" / COMMIT
    model = load_diffusion_model(folder, torch.device("cpu"))
    saved = load_file(folder / "unet" / "diffusion_pytorch_model.safetensors")
    for name, value in model.unet.state_dict().items():
        assert torch.equal(value, saved[name]), name
    assert model.resolution == RESOLUTION and model.alphas_cumprod.shape == (1000,)
    torch.testing.assert_close(model.alphas_cumprod, sd_alphas())


def test_a_missing_published_model_offline_says_what_to_fetch_before_the_run(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    reports = []
    config = small_config(guidance="sds", diffusion_model="sd-1.5")
    with pytest.raises(OfflineError) as error:
        generate(Scene([small_sphere()], "a red cube"), config, on_progress=reports.append)
    text = str(error.value)
    assert "stable-diffusion-v1-5/stable-diffusion-v1-5" in text
    assert "hf download stable-diffusion-v1-5/stable-diffusion-v1-5" in text
    assert "--include 'unet/diffusion_pytorch_model.safetensors'" in text
    assert str(tmp_path) in text and "HF_HUB_OFFLINE=1" in text
    assert reports == []


def test_sds_needs_text_and_a_weight():
    from clipmesh.targets import Target

    image = Target(image=np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="follows text"):
        generate(Scene([small_sphere()], "", [image]), small_config(guidance="sds"))
    with pytest.raises(ValueError, match="sds_weight 0"):
        generate(Scene([small_sphere()], "a cube"), small_config(guidance="sds", sds_weight=0.0))
    with pytest.raises(ValueError, match="guidance must be"):
        small_config(guidance="dreamfusion")
    with pytest.raises(ValueError, match="sds_t_min"):
        small_config(sds_t_min=0.6, sds_t_max_end=0.5)
