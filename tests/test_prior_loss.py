"""The diffusion prior in the optimizer: targets sampled once per prompt and cached, the
model match enforced, the prior loss wired (weight 0 changes nothing), and the prior and CLIP
terms of a batch of views scored on one encoding of it (the same values and gradients as
encoding it for each term)."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from small_runs import small_config, small_sphere
from tiny_clip import TINY_MODEL_NAME

from clipmesh.guidance import DiffusionPrior, PriorConfig, PriorTargets
from clipmesh.optim.loop import _Loop, generate
from clipmesh.scene import Scene

#: A small run (tests/small_runs.py) of two iterations, reporting each, without checkpoints.
PRIOR_RUN = dict(iterations=2, progress_every=1, checkpoint_every=0)


@pytest.fixture(scope="module")
def prior():
    torch.manual_seed(0)
    return DiffusionPrior(PriorConfig(dim=32, depth=1, heads=2, dim_head=16, timesteps=20)).eval()


def run(guidance, prior_hook, **changes):
    return generate(
        Scene([small_sphere()], "a teapot"),
        small_config(**{**PRIOR_RUN, **changes}),
        guidance=guidance,
        prior=prior_hook,
    )


def test_weight_zero_is_bit_identical_to_no_prior_and_a_weight_changes_the_run(
    guidance, prior, tmp_path
):
    targets = PriorTargets(prior, TINY_MODEL_NAME, guidance, steps=4, cache_dir=tmp_path)
    plain = run(guidance, None)
    zero = run(guidance, targets, prior_weight=0.0)
    assert zero.losses == plain.losses
    assert np.array_equal(zero.objects[0].vertices, plain.objects[0].vertices)
    weighted = run(guidance, targets, prior_weight=0.33)
    assert weighted.losses[0] != plain.losses[0]  # the loss has the prior term
    assert not np.array_equal(weighted.objects[0].vertices, plain.objects[0].vertices)


def test_samples_are_cached_on_disk_by_prompt_model_and_seed(guidance, prior, tmp_path):
    first = PriorTargets(prior, TINY_MODEL_NAME, guidance, steps=4, cache_dir=tmp_path, seed=1)
    embedding = first.sample("a chair")
    assert embedding.shape == (32,) and math.isfinite(float(embedding.sum()))
    assert len(list(tmp_path.glob("*.pt"))) == 1

    class NoSampling(DiffusionPrior):
        def sample_ddim(self, *args, **kwargs):
            raise AssertionError("sampled again instead of reading the cache")

    cached = NoSampling(prior.cfg)
    cached.load_state_dict(prior.state_dict())
    again = PriorTargets(cached, TINY_MODEL_NAME, guidance, steps=4, cache_dir=tmp_path, seed=1)
    assert torch.equal(again.sample("a chair"), embedding)
    other_seed = PriorTargets(prior, TINY_MODEL_NAME, guidance, steps=4, cache_dir=tmp_path, seed=2)
    assert not torch.equal(other_seed.sample("a chair"), embedding)
    assert len(list(tmp_path.glob("*.pt"))) == 2


def test_a_prior_for_another_clip_model_is_refused(guidance, prior, tmp_path):
    with pytest.raises(ValueError, match="trained for the CLIP model 'ViT-B-32'"):
        PriorTargets(prior, "ViT-B-32", guidance, cache_dir=tmp_path)
    wide = DiffusionPrior(PriorConfig(dim=48, depth=1, heads=2, dim_head=16, timesteps=10))
    with pytest.raises(ValueError, match="48-d embeddings"):
        PriorTargets(wide, TINY_MODEL_NAME, guidance, cache_dir=tmp_path)


def test_a_prior_checkpoint_in_the_config_adds_the_prior_loss(
    guidance, prior, tmp_path, monkeypatch
):
    monkeypatch.setenv("CLIPMESH_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "prior.pt"
    torch.save({"model": prior.state_dict()}, path)
    seen = []
    generate(
        Scene([small_sphere()], "a teapot"),
        small_config(
            **PRIOR_RUN, prior_checkpoint=str(path), prior_model=TINY_MODEL_NAME, prior_steps=4
        ),
        guidance=guidance,
        on_progress=lambda progress: seen.append(set(progress.parts)),
    )
    assert seen and all("prior" in parts for parts in seen)
    assert list((tmp_path / "cache" / "prior").glob("*.pt"))


def two_batch_scene() -> Scene:
    """The scene's views and those framed on a second object with its own prompt."""
    ball = dataclasses.replace(small_sphere(0.5, prompt="a ball"), name="ball")
    return Scene([small_sphere(), ball], "a teapot")


def fixed_prior(prompt: str) -> list[torch.Tensor]:
    """A stand-in prior: one fixed unit [32] target per prompt (seeded by its length)."""
    g = torch.Generator().manual_seed(len(prompt))
    return [F.normalize(torch.randn(32, generator=g), dim=-1)]


#: Two views of the scene and three of the ball, with both terms on each batch.
SHARED_RUN = dict(batch=2, object_views=3, prior_weight=0.33, checkpoint_every=0)


class TwoCallGuidance:
    """Wraps guidance; its loss encodes the images itself whatever it is given: each term
    of a batch on an encoding of its own, the computation that sharing one replaces."""

    def __init__(self, inner):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def loss(self, images, prompts=None, *, image_embeddings=None, **targets):
        return self.inner.loss(images, prompts, **targets)


def first_step(guidance) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    """The loss terms of a run's first iteration and its parameters' gradients."""
    config = small_config(**SHARED_RUN)
    loop = _Loop.start(
        two_batch_scene(), config, torch.device("cpu"), True, guidance, fixed_prior, None, False
    )
    parts = loop.step()
    assert parts is not None
    return {k: v.detach() for k, v in parts.items()}, [p.grad.clone() for p in loop.params]


def test_each_batch_of_views_is_encoded_once_an_iteration_for_both_terms(guidance, monkeypatch):
    encoded = []
    encode_images = guidance.encode_images

    def counting(images):
        encoded.append(images.shape[0])
        return encode_images(images)

    monkeypatch.setattr(guidance, "encode_images", counting)
    seen = []
    generate(
        two_batch_scene(),
        small_config(**SHARED_RUN, iterations=2, progress_every=1),
        guidance=guidance,
        prior=fixed_prior,
        on_progress=lambda progress: seen.append(set(progress.parts)),
    )
    assert seen == [{"clip", "prior", "clip:ball", "prior:ball", "laplacian"}] * 2
    # Per iteration: the scene's 2 views, then the ball's 3; each once for its two terms.
    assert encoded == [2, 3] * 2


def test_one_shared_encoding_gives_the_two_encodings_values_and_gradients(guidance):
    shared_parts, shared_grads = first_step(guidance)
    separate_parts, separate_grads = first_step(TwoCallGuidance(guidance))
    assert set(shared_parts) == {"clip", "prior", "clip:ball", "prior:ball", "laplacian"}
    # The same embeddings scored by the same operations: equal values. The backward sums
    # the two terms' gradients in the one graph instead of through two: equal up to the
    # float32 summation order.
    for name, value in separate_parts.items():
        assert torch.allclose(shared_parts[name], value, rtol=1e-6, atol=0), name
    assert len(shared_grads) == len(separate_grads)
    for shared, separate in zip(shared_grads, separate_grads, strict=True):
        assert separate.abs().max() > 0
        assert torch.allclose(shared, separate, rtol=1e-5, atol=1e-6 * separate.abs().max())


def test_a_loss_on_given_image_embeddings_is_the_loss_on_the_images(guidance):
    images = torch.rand(3, 32, 32, 3, generator=torch.Generator().manual_seed(4))
    embeddings = guidance.encode_images(images)
    targets = fixed_prior("a teapot")
    expected = guidance.loss(images, targets=targets)
    assert torch.equal(guidance.loss(None, targets=targets, image_embeddings=embeddings), expected)
    assert torch.equal(
        guidance.loss(images, "a teapot", image_embeddings=embeddings),
        guidance.loss(images, "a teapot"),
    )
    with pytest.raises(ValueError, match="2 images for 3 image embeddings"):
        guidance.loss(images[:2], targets=targets, image_embeddings=embeddings)
    with pytest.raises(ValueError, match="give per model a"):
        guidance.loss(None, targets=targets, image_embeddings=embeddings * 2)
    with pytest.raises(ValueError, match="give images or their image_embeddings"):
        guidance.loss(None, targets=targets)
