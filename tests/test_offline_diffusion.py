"""The offline diffusion model's training (clipmesh/training/offline_diffusion.py): its
batches' captions, its sampler against a closed form, and a two-step training saved and
loaded back as score distillation loads a model. The shipped model itself is trained once by
``python -m clipmesh.training diffusion`` (docs/OFFLINE_MODEL.md), never here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from clipmesh.guidance.sds import VIEWS, view_names
from clipmesh.guidance.shipped import classes
from clipmesh.training import offline_diffusion as od
from clipmesh.training.offline_renders import RenderedSet, render_pool

pytest.importorskip("diffusers")


@pytest.fixture(scope="module")
def pool():
    return render_pool(6, od.RESOLUTION, torch.Generator().manual_seed(0))


def test_the_pool_keeps_each_views_angles(pool):
    for shape, shading in pool.shading.items():
        angles = pool.angles[shape]
        assert angles.shape == (len(shading), 2)
        assert (angles[:, 1] >= 0).all() and (angles[:, 1] <= 90).all()  # elevations


def test_a_batch_captions_its_images_with_their_own_views(pool):
    """A suffix, where there is one, is the view of the pool image drawn (found again by its
    pixels); Blender's images get none; about a tenth of the captions are dropped."""
    settings = od.DiffusionTraining(batch=200, rendered_fraction=0.25)
    pairs = classes()
    rendered = RenderedSet(
        torch.rand(len(pairs), od.RESOLUTION, od.RESOLUTION, 3).half(),
        torch.arange(len(pairs)),
        "test",
    )
    generator = torch.Generator().manual_seed(4)
    images, texts = od._batch(pool, rendered, settings, generator)
    assert images.shape == (200, od.RESOLUTION, od.RESOLUTION, 3) and len(texts) == 200
    own, other = texts[:150], texts[150:]
    suffixes = tuple(VIEWS.values())
    assert not any(t.endswith(suffixes) for t in other)
    with_view = [t for t in own if t.endswith(suffixes)]
    assert 40 < len(with_view) < 110  # half of the non-dropped ones
    dropped = sum(t == "" for t in texts)
    assert 5 <= dropped <= 40
    # Re-draw with the same seed, keeping the picked pool views: every suffix is its view's.
    generator = torch.Generator().manual_seed(4)
    picked: list[int] = []
    original = od.composite_batch

    def keeping(*args, **kwargs):
        out = original(*args, **kwargs)
        picked.extend(args[4] if len(args) > 4 else kwargs["picked"])
        return out

    od.composite_batch = keeping
    try:
        _, again = od._batch(pool, rendered, settings, generator)
    finally:
        od.composite_batch = original
    assert again == texts
    labels = torch.randint(len(pairs), (200,), generator=torch.Generator().manual_seed(4))
    for text, label, k in zip(texts[:150], labels[:150].tolist(), picked, strict=True):
        if text.endswith(suffixes):
            shape = pairs[label][0]
            angle = pool.angles[shape][k]
            (view,) = view_names(angle[:1], angle[1:])
            assert text.endswith(VIEWS[view]), (text, view)


class OracleModel:
    """A pixel DiffusionModel whose noise prediction is exact for one image ``x*``:
    eps(x_t, t) = (x_t - sqrt(a_t) x*) / sqrt(1 - a_t)."""

    resolution = 8

    def __init__(self, target: torch.Tensor) -> None:
        betas = torch.linspace(*od.BETAS, od.STEPS)
        self.alphas_cumprod = torch.cumprod(1 - betas, 0)
        self.target = target  # [1,3,s,s] in [-1, 1]

    def encode_text(self, prompts):
        return torch.zeros(len(prompts), 1, 4)

    def predict_noise(self, noisy, t, text):
        a = self.alphas_cumprod[t].view(-1, 1, 1, 1)
        return (noisy - a.sqrt() * self.target) / (1 - a).sqrt()


def test_the_sampler_lands_on_the_image_an_exact_model_knows():
    target = torch.rand(1, 3, 8, 8) * 1.6 - 0.8
    images = od.sample(OracleModel(target), ["a red cube", "a blue cone"], steps=10, scale=3.0)
    expected = ((target + 1) / 2).permute(0, 2, 3, 1).expand(2, -1, -1, -1)
    torch.testing.assert_close(images, expected, atol=1e-4, rtol=0)


def test_two_training_steps_save_a_folder_that_loads_as_a_diffusion_model(tmp_path: Path):
    from clipmesh.guidance.diffusion import load_diffusion_model
    from clipmesh.weights.diffusion_models import resolve_diffusion_model

    settings = od.DiffusionTraining(steps=2, batch=4, views_per_shape=2, warmup=1, log_every=1)
    unet, text, tokenizer, scheduler, log = od.train(settings, tmp_path / "model")
    assert [entry["step"] for entry in log["steps"]] == [0, 1]
    assert all(np.isfinite(entry["loss"]) for entry in log["steps"])
    folder = od.save(unet, text, tokenizer, scheduler, tmp_path / "model", {"log": log})
    model = load_diffusion_model(resolve_diffusion_model(str(folder)), torch.device("cpu"))
    assert model.vae is None and model.resolution == od.RESOLUTION
    prompt = "a photo of a yellow cylinder, overhead view"
    ids = model.tokenizer([prompt]).input_ids[0]
    assert len(ids) <= od.TEXT_LENGTH and model.tokenizer.unk_token_id not in ids[1:-1]
    weights = {k: v.float() for k, v in unet.state_dict().items()}
    for name, value in model.unet.state_dict().items():  # fp16 on disk: within its rounding
        torch.testing.assert_close(value, weights[name], atol=1e-3, rtol=1e-3)
    images = od.sample(model, ["a red cube"], steps=2)
    assert images.shape == (1, od.RESOLUTION, od.RESOLUTION, 3) and torch.isfinite(images).all()
