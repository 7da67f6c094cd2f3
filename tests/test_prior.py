"""The diffusion prior against dalle2-pytorch 0.1.9's outputs (tests/data/prior_fixture.pt).

The fixture was made by tools/make_prior_fixture.py in a throwaway environment; it holds two
small reference priors' state dicts (the main one: the paper's options; "alt": learned time
embedding, normformer, noise prediction), fixed inputs and the reference's outputs for them,
among them its sampling as CLIP-Mesh calls it, with the conditioning drops it drew.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from clipmesh.guidance.prior import SAMPLING_COND_DROP_PROB, DiffusionPrior, PriorConfig
from clipmesh.guidance.prior_targets import PriorTargets

FIXTURE = Path(__file__).parent / "data" / "prior_fixture.pt"
TOL = {"atol": 1e-5, "rtol": 1e-5}


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, weights_only=True)


def _variant(fixture: dict, name: str) -> dict:
    return fixture if name == "main" else fixture[name]


def _config(ref_config: dict) -> PriorConfig:
    return PriorConfig(
        dim=ref_config["dim"],
        depth=ref_config["depth"],
        dim_head=ref_config["dim_head"],
        heads=ref_config["heads"],
        ff_mult=ref_config["ff_mult"],
        normformer=ref_config["normformer"],
        learned_time_embedding=ref_config["learned_time_embedding"],
        timesteps=ref_config["timesteps"],
        cond_drop_prob=ref_config["cond_drop_prob"],
        loss_type=ref_config["loss_type"],
        predict_x_start=ref_config["predict_x_start"],
        condition_on_text_encodings=ref_config["condition_on_text_encodings"],
    )


def _load(fixture: dict, name: str) -> DiffusionPrior:
    var = _variant(fixture, name)
    prior = DiffusionPrior(_config(var["config"]))
    prior.load_state_dict(var["model"], strict=True)
    return prior.eval()


VARIANTS = ["main", "alt"]


@pytest.mark.parametrize("name", VARIANTS)
def test_schedule_buffers_match_before_loading(fixture: dict, name: str) -> None:
    var = _variant(fixture, name)
    ours = DiffusionPrior(_config(var["config"])).state_dict()
    for key in fixture["schedule_1000"]:  # the twelve schedule tables
        torch.testing.assert_close(ours[key], var["model"][key], **TOL)
    # Non-learned buffers of the network too (rotary frequencies, zero LayerNorm biases).
    for key, value in var["model"].items():
        if key.endswith(("rotary_emb.freqs", ".beta")):
            torch.testing.assert_close(ours[key], value, **TOL)


def test_schedule_at_1000_steps(fixture: dict) -> None:
    ours = DiffusionPrior(PriorConfig(dim=8, depth=1, dim_head=8, heads=1, timesteps=1000))
    for key, value in fixture["schedule_1000"].items():
        # sqrt(1 / abar) reaches ~1e4 at the last step: compare relatively there.
        torch.testing.assert_close(getattr(ours, key), value, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", VARIANTS)
def test_config_inferred_from_state_dict(fixture: dict, name: str) -> None:
    var = _variant(fixture, name)
    inferred = PriorConfig.from_state_dict(var["model"])
    expected = _config(var["config"])
    for field in ("dim", "depth", "dim_head", "heads", "ff_mult", "normformer", "timesteps"):
        assert getattr(inferred, field) == getattr(expected, field), field
    assert inferred.learned_time_embedding == expected.learned_time_embedding
    assert inferred.rotary_dim == expected.rotary_dim


@pytest.mark.parametrize("name", VARIANTS)
def test_network_matches_reference(fixture: dict, name: str) -> None:
    var = _variant(fixture, name)
    prior, inp, out = _load(fixture, name), var["inputs"], var["outputs"]
    x_t, t, text = inp["x_t"], inp["t"], inp["text_embed"]
    enc = {"text_encodings": inp["text_encodings"], "text_mask": inp["text_mask"]}
    with torch.no_grad():
        torch.testing.assert_close(prior.net.time_embeddings(t), out["time_embed"], **TOL)
        torch.testing.assert_close(prior.predict(x_t, t, text), out["net_cond"], **TOL)
        null = prior.predict(x_t, t, text, cond_drop=True)
        torch.testing.assert_close(null, out["net_null"], **TOL)
        torch.testing.assert_close(prior.predict(x_t, t, text, **enc), out["net_enc_cond"], **TOL)
        null_enc = prior.predict(x_t, t, text, cond_drop=True, **enc)
        torch.testing.assert_close(null_enc, out["net_enc_null"], **TOL)
        # Classifier-free guidance combines exactly those two outputs.
        guided = prior.predict_guided(x_t, t, text, cond_scale=3.0)
        expected = out["net_null"] + 3.0 * (out["net_cond"] - out["net_null"])
        torch.testing.assert_close(guided, expected, **TOL)
    assert not torch.allclose(out["net_cond"], out["net_null"])  # the conditioning matters


@pytest.mark.parametrize("name", VARIANTS)
def test_diffusion_quantities_match_reference(fixture: dict, name: str) -> None:
    var = _variant(fixture, name)
    prior, inp, out = _load(fixture, name), var["inputs"], var["outputs"]
    x0, x_t, t, noise, text = inp["x_start"], inp["x_t"], inp["t"], inp["noise"], inp["text_embed"]
    with torch.no_grad():
        torch.testing.assert_close(prior.q_sample(x0, t, noise), out["q_sample"], **TOL)
        torch.testing.assert_close(
            prior.predict_start_from_noise(x_t, t, noise), out["predict_start_from_noise"], **TOL
        )
        mean, var_, log_var = prior.q_posterior(x0, x_t, t)
        torch.testing.assert_close(mean, out["posterior_mean"], **TOL)
        torch.testing.assert_close(var_, out["posterior_variance"], **TOL)
        torch.testing.assert_close(log_var, out["posterior_log_variance"], **TOL)
        p_mean, p_log_var = prior.p_mean_variance(x_t, t, text)
        torch.testing.assert_close(p_mean, out["p_mean"], **TOL)
        torch.testing.assert_close(p_log_var, out["p_log_variance"], **TOL)
        # The reference's training loss at these steps/noise, without conditioning dropout.
        loss = prior.loss(x0, text, t=t, noise=noise, cond_drop_prob=0.0)
        torch.testing.assert_close(loss, out["p_losses"], **TOL)
    assert prior.image_embed_scale == pytest.approx(float(out["image_embed_scale"]))


@pytest.mark.parametrize("name", VARIANTS)
def test_ancestral_sampling_matches_reference(fixture: dict, name: str) -> None:
    """The options: the conditioning kept at every step, best of two chains per text (the
    reference's loop with ``cond_drop_prob=0``, then its ``sample()``'s choice)."""
    var = _variant(fixture, name)
    prior, inp, out = _load(fixture, name), var["inputs"], var["outputs"]
    g = torch.Generator().manual_seed(int(inp["sample_seed"]))
    got = prior.sample(
        inp["text_embed"],
        generator=g,
        num_samples_per_batch=int(inp["sample_candidates"]),
        cond_drop_prob=0.0,
    )
    torch.testing.assert_close(got, out["sample"], atol=1e-4, rtol=1e-4)


def _record_drops(prior: DiffusionPrior) -> list[torch.Tensor]:
    """Spy on the network: the keep flags (B,) of each call, in order."""
    kept: list[torch.Tensor] = []
    forward = prior.net.forward

    def recording(x_t, t, text_embed, keep, *args, **kwargs):
        kept.append(keep.clone())
        return forward(x_t, t, text_embed, keep, *args, **kwargs)

    prior.net.forward = recording  # type: ignore[method-assign]
    return kept


@pytest.mark.parametrize("name", VARIANTS)
@pytest.mark.parametrize("chains", ["one", "batch"])
def test_default_sampling_is_clipmesh_draw_for_draw(fixture: dict, name: str, chains: str) -> None:
    """``sample``'s defaults are CLIP-Mesh's call of the reference's ``p_sample_loop``: one
    chain per text (loop.py samples shape (1, 512)), the network's default conditioning drop
    at every step, the same random numbers in the same order from the same seed."""
    var = _variant(fixture, name)
    prior, inp, out = _load(fixture, name), var["inputs"], var["outputs"]
    expected, expected_kept = out[f"clipmesh_{chains}"], out[f"clipmesh_{chains}_kept"]
    text = torch.nn.functional.normalize(inp["text_embed"], dim=-1)[: expected.shape[0]]
    kept = _record_drops(prior)
    g = torch.Generator().manual_seed(int(inp["clipmesh_seed"]))
    got = prior.sample(text, generator=g)
    assert torch.equal(torch.stack(kept), expected_kept)  # every drop decision, step by step
    torch.testing.assert_close(got * prior.image_embed_scale, expected, atol=1e-4, rtol=1e-4)


def test_the_reference_drops_the_conditioning_in_a_fifth_of_its_steps(fixture: dict) -> None:
    """What the recorded draws show (the reference's network default, 0.2): some steps of
    each chain are unconditioned, and the unconditioned output differs."""
    assert SAMPLING_COND_DROP_PROB == 0.2
    kept = torch.cat(
        [
            _variant(fixture, name)["outputs"][f"clipmesh_{chains}_kept"].flatten()
            for name in VARIANTS
            for chains in ("one", "batch")
        ]
    )
    dropped = 1 - kept.float().mean()
    # (100 + 50 steps) x (1 + 3) chains: a binomial(600, 0.2) share lies within 0.2 +- 0.049
    # (3 sigma).
    assert kept.numel() == 600 and abs(float(dropped) - 0.2) < 0.049
    # Had the conditioning been kept throughout, the chain would have ended elsewhere.
    prior, inp, out = _load(fixture, "main"), fixture["inputs"], fixture["outputs"]
    text = torch.nn.functional.normalize(inp["text_embed"], dim=-1)
    g = torch.Generator().manual_seed(int(inp["clipmesh_seed"]))
    always = prior.sample(text, generator=g, cond_drop_prob=0.0) * prior.image_embed_scale
    assert not torch.allclose(always, out["clipmesh_batch"], atol=1e-2)


def test_drop_share_over_many_chains(fixture: dict) -> None:
    """The drops are independent per chain and step, at the given probability."""
    prior = _load(fixture, "alt")
    kept = _record_drops(prior)
    text = fixture["alt"]["inputs"]["text_embed"][:1].expand(64, -1)
    prior.sample(text, generator=torch.Generator().manual_seed(0), cond_drop_prob=0.3)
    flags = torch.stack(kept)  # (50 steps, 64 chains)
    assert flags.shape == (50, 64)
    # 3200 decisions: within 0.3 +- 0.025 (3 sigma), per-chain shares not all alike.
    assert abs(float(1 - flags.float().mean()) - 0.3) < 0.025
    assert (1 - flags.float().mean(0)).std() > 0.03
    kept.clear()
    prior.sample(text, generator=torch.Generator().manual_seed(0), cond_drop_prob=0.0)
    assert all(bool(k.all()) for k in kept)


class _FixedText:
    """Stands in for the guidance: one CLIP model, named, whose text embedding is given."""

    def __init__(self, name: str, embedding: torch.Tensor) -> None:
        self.names, self.embedding = [name], embedding

    def encode_text(self, prompts) -> list[torch.Tensor]:
        return [self.embedding.expand(len(prompts), -1)]


def test_prior_targets_are_clipmeshs_target(fixture: dict, tmp_path: Path) -> None:
    """The optimizer's target (PriorTargets' defaults, the paper preset's path) is the
    direction of the reference's one chain for the prompt, at the run's seed."""
    prior, inp, out = _load(fixture, "main"), fixture["inputs"], fixture["outputs"]
    text = torch.nn.functional.normalize(inp["text_embed"][:1], dim=-1)
    targets = PriorTargets(
        prior, "ViT-B-32", _FixedText("ViT-B-32", text), seed=int(inp["clipmesh_seed"]),
        cache_dir=tmp_path,
    )  # fmt: skip
    got = targets.sample("a prompt")
    expected = torch.nn.functional.normalize(out["clipmesh_one"][0], dim=-1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


def test_checkpoint_roundtrip(fixture: dict, tmp_path: Path) -> None:
    """The published format: {"model": state_dict}, possibly with a bundled CLIP."""
    path = tmp_path / "prior.pth"
    state = dict(fixture["model"])
    state["clip.clip.fake_weight"] = torch.zeros(2)
    torch.save({"model": state}, path)
    prior = DiffusionPrior.from_checkpoint(path)
    inp = fixture["inputs"]
    with torch.no_grad():
        got = prior.predict(inp["x_t"], inp["t"], inp["text_embed"])
    torch.testing.assert_close(got, fixture["outputs"]["net_cond"], **TOL)


def test_ddim_eta1_all_steps_is_ancestral(fixture: dict) -> None:
    """DDIM with eta = 1 over all T steps is the DDPM posterior step, draw for draw.

    In float64 with the tables recomputed in float64: the stored float32 tables agree with one
    another only to float32 rounding, which the two samplers use differently.
    """
    prior = _load(fixture, "main").double()
    for key, value in DiffusionPrior._schedule(prior.cfg, torch.float64).items():
        getattr(prior, key).copy_(value)
    text = fixture["inputs"]["text_embed"].double()
    big_t = prior.num_timesteps
    ddpm = prior.sample(text, generator=torch.Generator().manual_seed(5))
    ddim = prior.sample_ddim(text, steps=big_t, eta=1.0, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(ddim, ddpm, atol=1e-9, rtol=1e-9)


def test_respaced_ancestral_with_all_steps_uses_same_chain(fixture: dict) -> None:
    prior = _load(fixture, "main")
    text = fixture["inputs"]["text_embed"]
    a = prior.sample(text, steps=None, generator=torch.Generator().manual_seed(1))
    b = prior.sample(text, steps=prior.num_timesteps, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, atol=0, rtol=0)


@pytest.mark.parametrize("sampler", ["sample", "sample_ddim"])
def test_samplers_shape_and_determinism(fixture: dict, sampler: str) -> None:
    prior = _load(fixture, "main")
    text = fixture["inputs"]["text_embed"]
    run = getattr(prior, sampler)

    def draw(seed: int) -> torch.Tensor:
        return run(text, steps=10, cond_scale=2.0, generator=torch.Generator().manual_seed(seed))

    a, b, c = draw(0), draw(0), draw(1)
    assert a.shape == text.shape
    assert torch.isfinite(a).all()
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.allclose(a, c)


def test_ddim_eta0_is_deterministic_given_x_T(fixture: dict) -> None:
    """With eta = 0 and the conditioning kept the per-step draws are unused: only x_T (the
    first draw) matters."""
    prior = _load(fixture, "main")
    text = fixture["inputs"]["text_embed"]
    g1 = torch.Generator().manual_seed(3)
    a = prior.sample_ddim(text, steps=7, generator=g1, cond_drop_prob=0.0)
    g2 = torch.Generator().manual_seed(3)
    x_t = prior._init_noise((text.shape[0], prior.cfg.dim), g2)  # consume the same x_T
    g2.manual_seed(999)  # different later draws
    prior._init_noise = lambda shape, generator: x_t  # type: ignore[method-assign]
    b = prior.sample_ddim(text, steps=7, generator=g2, cond_drop_prob=0.0)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_loss_trains_and_drops_conditioning(fixture: dict) -> None:
    prior = _load(fixture, "main").train()
    inp = fixture["inputs"]
    x0 = torch.nn.functional.normalize(inp["x_start"], dim=-1)
    g = torch.Generator().manual_seed(0)
    loss = prior.loss(x0, inp["text_embed"], generator=g)
    loss.backward()
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert prior.net.learned_query.grad is not None
    # Dropping all conditioning equals the loss of the null-conditioned network.
    t, noise = inp["t"], inp["noise"]
    with torch.no_grad():
        dropped = prior.loss(x0, inp["text_embed"], t=t, noise=noise, cond_drop_prob=1.0)
        x_t = prior.q_sample(x0 * prior.image_embed_scale, t, noise)
        null = prior.predict(x_t, t, inp["text_embed"], cond_drop=True)
        expected = torch.nn.functional.mse_loss(null, x0 * prior.image_embed_scale)
    torch.testing.assert_close(dropped, expected, **TOL)
