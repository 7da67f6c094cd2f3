"""Make ``tests/data/prior_fixture.pt``: the outputs of dalle2-pytorch 0.1.9's diffusion prior.

This script is NOT part of the engine and never runs in the project's environment: the engine
does not depend on dalle2-pytorch. It runs once, in a throwaway virtual environment, to record
the state dict and outputs of the reference ``DiffusionPrior`` at a small configuration, so that
``tests/test_prior.py`` can check that ``clipmesh.guidance.prior`` loads the same state dict
unchanged (strict) and computes the same values. That includes the sampling as CLIP-Mesh's
``loop.py`` calls it (``p_sample_loop`` with ``text_cond = dict(text_embed=...)``, so the
network's default conditioning drop applies), from a seeded global generator, with the drop
decisions it drew. The models are small so that the file stays small (under 200 KB).

How to run (versions used to make the committed fixture)::

    python3.11 -m venv /tmp/d2env
    /tmp/d2env/bin/pip install torch==2.14.1 numpy
    /tmp/d2env/bin/pip install --no-deps dalle2-pytorch==0.1.9 rotary-embedding-torch==0.1.5 \
        einops==0.8.2 einops-exts==0.0.4 tqdm
    /tmp/d2env/bin/python tools/make_prior_fixture.py   # from the repository root

rotary-embedding-torch 0.1.5 is the release that was current with dalle2-pytorch 0.1.9 (May
2022); its ``RotaryEmbedding`` keeps ``freqs`` as a persistent buffer, which is what the
published prior checkpoints contain.

Importing the ``dalle2_pytorch`` package runs its ``__init__``, which pulls the decoder, the
tokenizer (youtokentome, ftfy), the VQGAN (vector-quantize-pytorch, torchvision), kornia,
resize-right, x-clip and coca-pytorch, none of which the prior uses. Instead of installing
them, the script registers a bare ``dalle2_pytorch`` package object (so ``__init__`` is not run)
and empty stand-in modules for those imports, then imports ``dalle2_pytorch.dalle2_pytorch``
itself. The stand-ins only satisfy ``from X import Y`` at import time; nothing the prior runs
touches them.
"""

from __future__ import annotations

import importlib.util
import math
import sys
import types
from pathlib import Path

import torch

OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "prior_fixture.pt"


def _stub(name: str, **attrs: object) -> None:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    sys.modules[name] = module


class _Placeholder:
    """Stands in for classes that the prior never instantiates (CLIP, CoCa, VQGanVAE...)."""


def _import_reference() -> types.ModuleType:
    spec = importlib.util.find_spec("dalle2_pytorch")
    assert spec is not None and spec.submodule_search_locations, "dalle2-pytorch not installed"
    package = types.ModuleType("dalle2_pytorch")
    package.__path__ = list(spec.submodule_search_locations)
    sys.modules["dalle2_pytorch"] = package

    _stub("torchvision")
    _stub("torchvision.transforms")
    sys.modules["torchvision"].transforms = sys.modules["torchvision.transforms"]
    _stub("kornia")
    _stub("kornia.filters", gaussian_blur2d=None)
    _stub("kornia.augmentation")
    _stub("dalle2_pytorch.tokenizer", tokenizer=None)
    _stub("dalle2_pytorch.vqgan_vae", NullVQGanVAE=_Placeholder, VQGanVAE=_Placeholder)
    _stub("resize_right", resize=None)
    _stub("x_clip", CLIP=_Placeholder)
    _stub("coca_pytorch", CoCa=_Placeholder)

    import dalle2_pytorch.dalle2_pytorch as ref

    return ref


SCHEDULE_BUFFERS = (
    "betas",
    "alphas_cumprod",
    "alphas_cumprod_prev",
    "sqrt_alphas_cumprod",
    "sqrt_one_minus_alphas_cumprod",
    "log_one_minus_alphas_cumprod",
    "sqrt_recip_alphas_cumprod",
    "sqrt_recipm1_alphas_cumprod",
    "posterior_variance",
    "posterior_log_variance_clipped",
    "posterior_mean_coef1",
    "posterior_mean_coef2",
)


def _build(ref: types.ModuleType, config: dict, seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = ref.DiffusionPriorNetwork(
        dim=config["dim"],
        num_timesteps=config["timesteps"] if config["learned_time_embedding"] else None,
        depth=config["depth"],
        dim_head=config["dim_head"],
        heads=config["heads"],
        ff_mult=config["ff_mult"],
        normformer=config["normformer"],
    )
    prior = ref.DiffusionPrior(
        net=net,
        image_embed_dim=config["dim"],
        timesteps=config["timesteps"],
        cond_drop_prob=config["cond_drop_prob"],
        loss_type=config["loss_type"],
        predict_x_start=config["predict_x_start"],
        condition_on_text_encodings=config["condition_on_text_encodings"],
    )
    # Freshly initialised LayerNorm gains are all 1 and the null key/value random: perturb every
    # floating parameter a little so that a wrong mapping of any weight shows up in the outputs.
    with torch.no_grad():
        for p in prior.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return prior.eval()


def _sample_as_clipmesh(
    ref: types.ModuleType, prior: torch.nn.Module, text_embed: torch.Tensor, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """CLIP-Mesh's draw (``loop.py``: ``p_sample_loop((1, 512), text_cond=dict(text_embed=...))``)
    for each row of ``text_embed`` (B, d), the global generator seeded with ``seed``.

    Returns the chains' final (scaled) embeddings (B, d) and the keep decisions (T, B) bool
    that the network's ``prob_mask_like`` drew at each step, in sampling order (t = T-1 first).
    """
    kept: list[torch.Tensor] = []
    draw = ref.prob_mask_like

    def recording(shape, prob, device):
        mask = draw(shape, prob, device)
        kept.append(mask.clone())
        return mask

    ref.prob_mask_like = recording
    try:
        torch.manual_seed(seed)
        shape = tuple(text_embed.shape)
        chains = prior.p_sample_loop(shape, text_cond={"text_embed": text_embed}).clone()
    finally:
        ref.prob_mask_like = draw
    return chains, torch.stack(kept)


def _record(ref: types.ModuleType, prior: torch.nn.Module, config: dict, seed: int) -> dict:
    """Inputs and reference outputs of one prior (all float32 tensors, CPU)."""
    g = torch.Generator().manual_seed(seed)
    b, d, n_enc = 3, config["dim"], 5
    big_t = config["timesteps"]
    inputs = {
        "text_embed": torch.randn(b, d, generator=g),
        "x_t": torch.randn(b, d, generator=g) * math.sqrt(d) * 0.5,
        "t": torch.tensor([0, big_t // 3, big_t - 1]),
        "x_start": torch.randn(b, d, generator=g),
        "noise": torch.randn(b, d, generator=g),
        "text_encodings": torch.randn(b, n_enc, d, generator=g),
        # Variable-length text: row 0 full, row 1 three tokens, row 2 one token.
        "text_mask": torch.arange(n_enc)[None, :] < torch.tensor([[n_enc], [3], [1]]),
        "sample_seed": torch.tensor(1234),
        "sample_candidates": torch.tensor(2),
        "clipmesh_seed": torch.tensor(99),  # CLIP-Mesh's configs/paper.yml seed
    }
    ti, x_t, t = inputs["text_embed"], inputs["x_t"], inputs["t"]
    out: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        net = prior.net
        out["net_cond"] = net(x_t, t, text_embed=ti, cond_drop_prob=0.0)
        out["net_null"] = net(x_t, t, text_embed=ti, cond_drop_prob=1.0)
        enc = {"text_encodings": inputs["text_encodings"], "mask": inputs["text_mask"].clone()}
        out["net_enc_cond"] = net(x_t, t, text_embed=ti, cond_drop_prob=0.0, **enc)
        enc = {"text_encodings": inputs["text_encodings"], "mask": inputs["text_mask"].clone()}
        out["net_enc_null"] = net(x_t, t, text_embed=ti, cond_drop_prob=1.0, **enc)
        out["time_embed"] = net.time_embeddings(t)

        x0, noise = inputs["x_start"], inputs["noise"]
        out["q_sample"] = prior.q_sample(x0, t, noise=noise)
        out["predict_start_from_noise"] = prior.predict_start_from_noise(x_t, t, noise)
        mean, var, log_var = prior.q_posterior(x0, x_t, t)
        out["posterior_mean"], out["posterior_variance"], out["posterior_log_variance"] = (
            mean,
            var,
            log_var,
        )
        # The model's p(x_{t-1} | x_t); the dict is splatted into the network call, so the
        # conditioning can be kept deterministically (the reference would otherwise drop it at
        # random with the network's default cond_drop_prob of 0.2).
        cond = {"text_embed": ti, "cond_drop_prob": 0.0}
        mean, _, log_var = prior.p_mean_variance(x_t, t, cond, clip_denoised=True)
        out["p_mean"], out["p_log_variance"] = mean, log_var

        # Training loss at fixed times and noise, on the unit-norm-ish embedding scaled as the
        # reference's forward() does.
        scale = prior.image_embed_scale
        out["p_losses"] = prior.p_losses(x0 * scale, t, text_cond={"text_embed": ti}, noise=noise)
        out["image_embed_scale"] = torch.tensor(float(scale))

    # Full ancestral sampling, conditioning kept, global RNG seeded: the draws are the initial
    # x_T then one normal per step, all of shape (B * r, d).
    r = int(inputs["sample_candidates"])
    ti_rep = ti.repeat_interleave(r, dim=0)
    torch.manual_seed(int(inputs["sample_seed"]))
    loop = prior.p_sample_loop((b * r, d), text_cond={"text_embed": ti_rep, "cond_drop_prob": 0.0})
    out["sample_loop"] = loop.clone()
    # The reference's sample() then unscales and keeps, per text, the candidate whose direction
    # is closest to the text embedding. Done here by hand since sample() needs a CLIP model.
    cands = (loop / prior.image_embed_scale).reshape(b, r, d)
    sims = torch.nn.functional.cosine_similarity(cands, ti[:, None, :], dim=-1)
    out["sample"] = cands[torch.arange(b), sims.argmax(dim=1)]

    # The sampling as CLIP-Mesh calls it, on unit text embeddings as CLIP gives them: one chain
    # of shape (1, d), exactly loop.py's call, and one chain per text of a batch of three.
    unit = torch.nn.functional.normalize(ti, dim=-1)
    seed_clipmesh = int(inputs["clipmesh_seed"])
    one, one_kept = _sample_as_clipmesh(ref, prior, unit[:1], seed_clipmesh)
    out["clipmesh_one"], out["clipmesh_one_kept"] = one, one_kept
    batch, batch_kept = _sample_as_clipmesh(ref, prior, unit, seed_clipmesh)
    out["clipmesh_batch"], out["clipmesh_batch_kept"] = batch, batch_kept
    return {"inputs": inputs, "outputs": out}


def main() -> None:
    ref = _import_reference()
    config = {
        "dim": 16,
        "depth": 2,
        "dim_head": 36,  # > 32, so rotary embeddings cover only part of each head, as at 64
        "heads": 2,
        "ff_mult": 2,
        "normformer": False,
        "learned_time_embedding": False,  # the paper's setting: sinusoidal + MLP
        "timesteps": 100,
        "cond_drop_prob": 0.1,
        "loss_type": "l2",
        "predict_x_start": True,
        "condition_on_text_encodings": False,
    }
    prior = _build(ref, config, seed=0)
    fixture = {"model": prior.state_dict(), "config": config, **_record(ref, prior, config, 1)}

    # The state dict depends on the number of steps only through the schedule buffers: record
    # those at the paper's 1000 steps too.
    prior_1000 = ref.DiffusionPrior(
        net=ref.DiffusionPriorNetwork(dim=8, depth=1, dim_head=8, heads=1),
        image_embed_dim=8,
        timesteps=1000,
    )
    fixture["schedule_1000"] = {k: getattr(prior_1000, k).clone() for k in SCHEDULE_BUFFERS}

    # A second variant covering the other options: learned time embedding, normformer, noise
    # prediction.
    alt_config = {
        **config,
        "dim": 16,
        "depth": 1,
        "dim_head": 16,
        "heads": 2,
        "ff_mult": 2,
        "normformer": True,
        "learned_time_embedding": True,
        "timesteps": 50,
        "predict_x_start": False,
        # With noise prediction the reference's training loss really drops the conditioning at
        # random: set 0 so that its recorded loss is deterministic.
        "cond_drop_prob": 0.0,
    }
    alt = _build(ref, alt_config, seed=2)
    fixture["alt"] = {
        "model": alt.state_dict(),
        "config": alt_config,
        **_record(ref, alt, alt_config, 3),
    }

    OUT.parent.mkdir(parents=True, exist_ok=True)
    torch.save(fixture, OUT)
    torch.load(OUT, weights_only=True)  # the tests load it this way: tensors and plain types only
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} KB)")
    for key in fixture["model"]:
        print(key, tuple(fixture["model"][key].shape))


if __name__ == "__main__":
    main()
