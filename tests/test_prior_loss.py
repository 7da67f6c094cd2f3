"""The diffusion prior in the optimizer: targets sampled once per prompt and cached, the
model match enforced, and the prior loss wired (weight 0 changes nothing)."""

import math

import numpy as np
import pytest
import torch
from small_runs import small_config, small_sphere
from tiny_clip import TINY_MODEL_NAME

from clipmesh.guidance import DiffusionPrior, PriorConfig, PriorTargets
from clipmesh.optim.loop import generate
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
