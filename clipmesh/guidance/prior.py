"""DALLE-2 style diffusion prior: text embedding -> CLIP image embedding (Ramesh et al. 2022).

A DDPM (Ho et al. 2020) over CLIP image embeddings whose denoiser is a causal transformer. The
published ViT-B/32 prior that CLIP-Mesh uses was trained with ``dalle2-pytorch`` 0.1.9; this
module is an independent implementation whose parameter and buffer names and shapes equal that
version's ``DiffusionPrior.state_dict()``, so its checkpoints load unchanged (``strict=True``) and
give the same outputs (checked against recorded reference outputs in ``tests/test_prior.py``).
We do not depend on dalle2-pytorch.

Conventions (shared with the reference, since the weights were trained with them):

- Embeddings live in a *scaled* space: a unit-norm CLIP image embedding is multiplied by
  ``image_embed_scale`` (sqrt(dim) by default) before diffusion, so that its entries have roughly
  unit variance like the Gaussian noise. ``predict``, ``q_sample`` and the ``x_t`` arguments work
  in that space; ``sample``/``sample_ddim`` return unscaled embeddings; ``loss`` takes unscaled.
- The network sees the token sequence ``[text encodings..., text embedding, time embedding,
  noised image embedding x_t, learned query]`` and its output at the last token is the prediction:
  x_0 (``predict_x_start``, the paper's choice) or the noise.
- Classifier-free guidance drops the conditioning by masking the text tokens out of attention;
  every attention layer has a learned null key/value that any token can always attend to.
- Sampling is the reference's ``p_sample_loop`` as CLIP-Mesh calls it: one chain per text
  embedding, whose network call keeps the network's default conditioning-drop probability
  (``SAMPLING_COND_DROP_PROB``), so each step of each chain is unconditioned at random. The
  random numbers are drawn in the reference's order (x_T; then per step one uniform per chain
  for the drop, one normal per entry for the noise), so a generator seeded as the reference's
  global one gives its chain, draw for draw.

Shapes below: B batch, d = dim = image_embed_dim, N text-encoding tokens, T diffusion steps.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from os import PathLike
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import liveness

logger = logging.getLogger(__name__)

#: The probability that a sampling step of a chain ignores its text. dalle2-pytorch 0.1.9's
#: ``DiffusionPrior.p_mean_variance`` calls its network without a ``cond_drop_prob``, so the
#: network's default of 0.2 applies (not the prior's ``cond_drop_prob``, a training setting):
#: the targets CLIP-Mesh optimized toward were drawn with a fifth of the steps unconditioned.
SAMPLING_COND_DROP_PROB = 0.2


@dataclass
class PriorConfig:
    """Hyper-parameters. Defaults are the published ViT-B/32 prior's (docs/METHOD.md)."""

    dim: int = 512
    depth: int = 12
    dim_head: int = 64
    heads: int = 12
    ff_mult: float = 4.0
    normformer: bool = False
    norm_out: bool = True
    final_proj: bool = True
    # Rotary embeddings on queries/keys over the first min(32, dim_head) features (0 = none).
    rotary_dim: int | None = None
    # nn.Embedding(T, d) time embedding instead of sinusoidal features + MLP.
    learned_time_embedding: bool = False
    timesteps: int = 1000
    beta_schedule: str = "cosine"
    cond_drop_prob: float = 0.1
    loss_type: str = "l2"
    predict_x_start: bool = True
    condition_on_text_encodings: bool = False
    image_embed_scale: float | None = None
    sampling_clamp_l2norm: bool = False
    training_clamp_l2norm: bool = False
    init_image_embed_l2norm: bool = False

    def __post_init__(self) -> None:
        if self.rotary_dim is None:
            self.rotary_dim = min(32, self.dim_head)
        if self.image_embed_scale is None:
            self.image_embed_scale = self.dim**0.5

    @classmethod
    def from_state_dict(cls, state_dict: dict[str, Tensor], **overrides: Any) -> PriorConfig:
        """Infer the architecture from a ``DiffusionPrior`` state dict's key set and shapes.

        The training-only and sampling choices (``predict_x_start``, ``cond_drop_prob``,
        ``loss_type``, ``image_embed_scale``...) leave no trace in the weights: they take the
        published prior's values unless given in ``overrides``.
        """
        sd, tf = state_dict, "net.causal_transformer."
        dim = sd["net.learned_query"].shape[0]
        depth = 1 + max(int(k[len(tf) :].split(".")[1]) for k in sd if k.startswith(tf + "layers."))
        dim_head = sd[tf + "layers.0.0.null_kv"].shape[1]
        freqs = sd.get(tf + "layers.0.0.rotary_emb.freqs")
        inferred: dict[str, Any] = {
            "dim": dim,
            "depth": depth,
            "dim_head": dim_head,
            "heads": sd[tf + "layers.0.0.to_q.weight"].shape[0] // dim_head,
            # The feed-forward's first layer is the doubled (SwiGLU value + gate) width.
            "ff_mult": sd[tf + "layers.0.1.1.weight"].shape[0] / 2 / dim,
            "normformer": tf + "layers.0.0.to_out.1.gamma" in sd,
            "norm_out": tf + "norm.gamma" in sd,
            "final_proj": tf + "project_out.weight" in sd,
            "rotary_dim": 0 if freqs is None else 2 * freqs.shape[0],
            "learned_time_embedding": "net.time_embeddings.weight" in sd,
            "timesteps": sd["betas"].shape[0],
        }
        inferred.update(overrides)
        return cls(**inferred)


# --- schedule ---------------------------------------------------------------------------------


def cosine_betas(timesteps: int, s: float = 0.008, dtype: torch.dtype = torch.float32) -> Tensor:
    """Cosine schedule of Nichol & Dhariwal 2021: alpha_bar(t) = cos^2((t/T + s)/(1 + s) pi/2).

    Returns betas (T,), clipped to 0.999 so that the last step is not singular. Float32 by
    default, as the reference computes it, so the buffers agree to rounding.
    """
    x = torch.linspace(0, timesteps, timesteps + 1, dtype=dtype)
    alpha_bar = torch.cos((x / timesteps + s) / (1 + s) * math.pi * 0.5) ** 2
    alpha_bar = alpha_bar / alpha_bar[0]
    return torch.clip(1 - alpha_bar[1:] / alpha_bar[:-1], 0, 0.999)


def linear_betas(timesteps: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """Ho et al.'s linear schedule, 1e-4 to 0.02 at T = 1000, scaled for other T. (T,)"""
    scale = 1000 / timesteps
    return torch.linspace(scale * 1e-4, scale * 0.02, timesteps, dtype=dtype)


def _gather(table: Tensor, t: Tensor, like: Tensor) -> Tensor:
    """table[t] shaped (B, 1, ..., 1) to broadcast against ``like``."""
    return table.gather(-1, t).reshape(t.shape[0], *((1,) * (like.dim() - 1))).to(like.dtype)


def _l2norm(x: Tensor) -> Tensor:
    return F.normalize(x, dim=-1)


# --- network ----------------------------------------------------------------------------------


class _LayerNorm(nn.Module):
    """LayerNorm with a learned gain only; the bias is a (zero) buffer, saved in the state dict."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))
        self.register_buffer("beta", torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-1:], self.gamma, self.beta)


class _Rotary(nn.Module):
    """Rotary position embedding (Su et al.) on the first ``dim`` features, interleaved pairs.

    Feature pairs (2i, 2i+1) are rotated by angle pos * freqs[i], freqs[i] = 10000^(-2i/dim).
    ``freqs`` is a persistent buffer because the reference checkpoints contain it.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("freqs", 1.0 / 10000 ** (torch.arange(0, dim, 2).float() / dim))

    def forward(self, x: Tensor) -> Tensor:
        """x (..., n, e) with e >= dim -> same shape, position = index along dim -2."""
        n, rot = x.shape[-2], 2 * self.freqs.shape[0]
        pos = torch.arange(n, device=x.device, dtype=self.freqs.dtype)
        angles = (pos[:, None] * self.freqs[None, :]).repeat_interleave(2, dim=-1).to(x)
        head, tail = x[..., :rot], x[..., rot:]
        pairs = head.unflatten(-1, (-1, 2))
        turned = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)
        return torch.cat((head * angles.cos() + turned * angles.sin(), tail), dim=-1)


class _RelPosBias(nn.Module):
    """T5 relative position bias: one learned scalar per head per (bucketed) distance."""

    def __init__(self, heads: int, num_buckets: int = 32, max_distance: int = 128) -> None:
        super().__init__()
        self.num_buckets, self.max_distance = num_buckets, max_distance
        self.relative_attention_bias = nn.Embedding(num_buckets, heads)

    def _bucket(self, back: Tensor) -> Tensor:
        """back = query pos - key pos (negative, i.e. keys ahead, count as 0) -> bucket ids.

        Distances below num_buckets / 2 get their own bucket; farther ones share log-spaced
        buckets up to max_distance, beyond which everything lands in the last bucket.
        """
        back = back.clamp(min=0)
        exact = self.num_buckets // 2
        far = (
            exact
            + (
                torch.log(back.clamp(min=exact).float() / exact)
                / math.log(self.max_distance / exact)
                * (self.num_buckets - exact)
            ).long()
        )
        far = far.clamp(max=self.num_buckets - 1)
        return torch.where(back < exact, back, far)

    def forward(self, n_q: int, n_k: int, device: torch.device) -> Tensor:
        """Bias (heads, n_q, n_k) for queries at 0..n_q-1 and keys at 0..n_k-1."""
        q = torch.arange(n_q, device=device)
        k = torch.arange(n_k, device=device)
        bias = self.relative_attention_bias(self._bucket(q[:, None] - k[None, :]))
        return bias.permute(2, 0, 1)


class _Attention(nn.Module):
    """Causal multi-query attention (one shared key/value head) with a learned null key/value.

    Pre-norm, and a post-norm on the output (always on; an extra norm inside ``to_out`` with
    normformer). The null key/value is prepended to the keys unrotated, so a token whose
    conditioning is masked out still has something to attend to.
    """

    def __init__(
        self, dim: int, dim_head: int, heads: int, normformer: bool, rotary: _Rotary | None
    ) -> None:
        super().__init__()
        self.heads, self.scale = heads, dim_head**-0.5
        self.norm = _LayerNorm(dim)
        self.post_norm = _LayerNorm(dim)
        self.null_kv = nn.Parameter(torch.randn(2, dim_head))
        self.to_q = nn.Linear(dim, heads * dim_head, bias=False)
        self.to_kv = nn.Linear(dim, 2 * dim_head, bias=False)
        self.rotary_emb = rotary
        self.to_out = nn.Sequential(
            nn.Linear(heads * dim_head, dim, bias=False),
            _LayerNorm(dim) if normformer else nn.Identity(),
        )

    def forward(self, x: Tensor, key_keep: Tensor, bias: Tensor) -> Tensor:
        """x (B, n, dim); key_keep (B, n + 1) bool over [null, tokens]; bias (h, n, n + 1)."""
        b, n, _ = x.shape
        x = self.norm(x)
        q = self.to_q(x).unflatten(-1, (self.heads, -1)).transpose(1, 2) * self.scale
        k, v = self.to_kv(x).chunk(2, dim=-1)  # (B, n, dh) each, shared by all heads
        if self.rotary_emb is not None:
            q, k = self.rotary_emb(q), self.rotary_emb(k)
        null_k, null_v = (z.expand(b, 1, -1) for z in self.null_kv.unbind(0))
        k, v = torch.cat((null_k, k), dim=1), torch.cat((null_v, v), dim=1)

        sim = torch.einsum("bhid,bjd->bhij", q, k) + bias
        # Key j (0 = null) is visible to query i iff kept and j <= i + 1 (causal, null first).
        causal = torch.ones(n, n + 1, dtype=torch.bool, device=x.device).triu(2)
        hidden = ~key_keep[:, None, None, :] | causal
        sim = sim.masked_fill(hidden, -torch.finfo(sim.dtype).max)
        attn = (sim - sim.amax(dim=-1, keepdim=True)).softmax(dim=-1)
        out = torch.einsum("bhij,bjd->bhid", attn, v).transpose(1, 2).flatten(2)
        return self.post_norm(self.to_out(out))


class _SwiGLU(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        value, gate = x.chunk(2, dim=-1)
        return value * F.silu(gate)


def _feed_forward(dim: int, mult: float, normformer: bool) -> nn.Sequential:
    """Pre-norm SwiGLU feed-forward. The Sequential's indices are the checkpoint's names:
    0 norm, 1 in-projection, 2 SwiGLU, 3 normformer norm, 4 dropout slot, 5 out-projection."""
    inner = round(mult * dim)
    return nn.Sequential(
        _LayerNorm(dim),
        nn.Linear(dim, 2 * inner, bias=False),
        _SwiGLU(),
        _LayerNorm(inner) if normformer else nn.Identity(),
        nn.Identity(),
        nn.Linear(inner, dim, bias=False),
    )


class CausalTransformer(nn.Module):
    """Pre-norm causal transformer, residual attention + feed-forward, final norm + projection."""

    def __init__(self, cfg: PriorConfig) -> None:
        super().__init__()
        self.rel_pos_bias = _RelPosBias(cfg.heads)
        rotary = _Rotary(cfg.rotary_dim) if cfg.rotary_dim else None  # shared by all layers
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    _Attention(cfg.dim, cfg.dim_head, cfg.heads, cfg.normformer, rotary),
                    _feed_forward(cfg.dim, cfg.ff_mult, cfg.normformer),
                ]
            )
            for _ in range(cfg.depth)
        )
        self.norm = _LayerNorm(cfg.dim) if cfg.norm_out else nn.Identity()
        self.project_out = nn.Linear(cfg.dim, cfg.dim, bias=False) if cfg.final_proj else None

    def forward(self, x: Tensor, keep: Tensor) -> Tensor:
        """x (B, n, dim), keep (B, n) bool: which tokens may be attended to -> (B, n, dim)."""
        n = x.shape[1]
        # Keys are [null, tokens], so key positions run 0..n while queries run 0..n-1.
        bias = self.rel_pos_bias(n, n + 1, x.device).to(x.dtype)
        key_keep = F.pad(keep, (1, 0), value=True)
        for attn, ff in self.layers:
            x = x + attn(x, key_keep, bias)
            x = x + ff(x)
        x = self.norm(x)
        return x if self.project_out is None else self.project_out(x)


class _SinusoidalEmbedding(nn.Module):
    """Transformer sinusoidal features of the (integer) step: [sin(t w_i), cos(t w_i)]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        w = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        arg = t[:, None] * w[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class _TimeMLP(nn.Module):
    """Two SiLU hidden layers of width 2 dim, then a linear layer back to dim."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        hidden = 2 * dim
        self.net = nn.Sequential(
            nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Identity()),
            nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Identity()),
            nn.Linear(hidden, dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        # The features of integer steps come out float32; follow the weights' dtype instead.
        return self.net(x.to(self.net[0][0].weight.dtype))


class DiffusionPriorNetwork(nn.Module):
    """The denoiser: tokens -> prediction read off the learned query (last) token."""

    def __init__(self, cfg: PriorConfig) -> None:
        super().__init__()
        if cfg.learned_time_embedding:
            self.time_embeddings: nn.Module = nn.Embedding(cfg.timesteps, cfg.dim)
        else:
            self.time_embeddings = nn.Sequential(_SinusoidalEmbedding(cfg.dim), _TimeMLP(cfg.dim))
        self.learned_query = nn.Parameter(torch.randn(cfg.dim))
        self.causal_transformer = CausalTransformer(cfg)

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        text_embed: Tensor,
        keep: Tensor,
        text_encodings: Tensor | None = None,
        text_mask: Tensor | None = None,
    ) -> Tensor:
        """x_t (B, d) scaled noised embedding, t (B,) long, text_embed (B, d), keep (B,) bool
        (False = drop the text conditioning), text_encodings (B, N, d) with text_mask (B, N)
        bool -> prediction (B, d)."""
        b, d = x_t.shape
        if text_encodings is None:
            text_encodings = x_t.new_empty(b, 0, d)
        if text_mask is None:
            text_mask = torch.ones(text_encodings.shape[:2], dtype=torch.bool, device=x_t.device)
        tokens = torch.cat(
            (
                text_encodings,
                text_embed[:, None],
                self.time_embeddings(t)[:, None].to(x_t.dtype),
                x_t[:, None],
                self.learned_query.expand(b, 1, d),
            ),
            dim=1,
        )
        # Dropping the conditioning hides the text encodings and the text embedding token; time,
        # x_t and the query stay visible.
        keep = keep[:, None]
        token_keep = torch.cat((text_mask & keep, keep, keep.new_ones(b, 3).expand(b, 3)), dim=1)
        return self.causal_transformer(tokens, token_keep)[:, -1]


# --- diffusion --------------------------------------------------------------------------------


class DiffusionPrior(nn.Module):
    """Gaussian diffusion over scaled CLIP image embeddings with a causal-transformer denoiser.

    Holds ``net`` and the schedule buffers under the reference checkpoint's names.
    """

    betas: Tensor
    alphas_cumprod: Tensor
    alphas_cumprod_prev: Tensor
    sqrt_alphas_cumprod: Tensor
    sqrt_one_minus_alphas_cumprod: Tensor
    sqrt_recip_alphas_cumprod: Tensor
    sqrt_recipm1_alphas_cumprod: Tensor
    posterior_variance: Tensor
    posterior_log_variance_clipped: Tensor
    posterior_mean_coef1: Tensor
    posterior_mean_coef2: Tensor

    def __init__(self, cfg: PriorConfig | None = None, **kwargs: Any) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else PriorConfig(**kwargs)
        if cfg.loss_type not in ("l1", "l2", "huber"):
            raise ValueError(f"unknown loss_type {cfg.loss_type!r}")
        self.net = DiffusionPriorNetwork(cfg)
        self.num_timesteps = cfg.timesteps
        self.image_embed_scale = float(cfg.image_embed_scale)  # type: ignore[arg-type]
        for name, value in self._schedule(cfg).items():
            self.register_buffer(name, value)

    @staticmethod
    def _schedule(cfg: PriorConfig, dtype: torch.dtype = torch.float32) -> dict[str, Tensor]:
        """The DDPM tables, each (T,), by default float32 (the reference's dtype)."""
        if cfg.beta_schedule == "cosine":
            betas = cosine_betas(cfg.timesteps, dtype=dtype)
        elif cfg.beta_schedule == "linear":
            betas = linear_betas(cfg.timesteps, dtype=dtype)
        else:
            raise ValueError(f"unknown beta_schedule {cfg.beta_schedule!r}")
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = F.pad(abar[:-1], (1, 0), value=1.0)
        post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
        return {
            "betas": betas,
            "alphas_cumprod": abar,
            "alphas_cumprod_prev": abar_prev,
            "sqrt_alphas_cumprod": abar.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - abar).sqrt(),
            "log_one_minus_alphas_cumprod": (1.0 - abar).log(),
            "sqrt_recip_alphas_cumprod": (1.0 / abar).sqrt(),
            "sqrt_recipm1_alphas_cumprod": (1.0 / abar - 1).sqrt(),
            "posterior_variance": post_var,
            # The posterior variance is 0 at t = 0; clip before the log.
            "posterior_log_variance_clipped": post_var.clamp(min=1e-20).log(),
            "posterior_mean_coef1": betas * abar_prev.sqrt() / (1.0 - abar),
            "posterior_mean_coef2": (1.0 - abar_prev) * alphas.sqrt() / (1.0 - abar),
        }

    # --- loading ---

    @classmethod
    def from_checkpoint(
        cls, path: str | PathLike[str], map_location: str | torch.device = "cpu", **overrides: Any
    ) -> DiffusionPrior:
        """Load a published prior checkpoint: a dict whose ``"model"`` entry is the state dict
        (a bare state dict also works). The architecture is inferred from the shapes;
        ``overrides`` set the fields that the weights do not determine (see
        ``PriorConfig.from_state_dict``). Keys of a bundled CLIP model (``clip.*``) are
        dropped: the engine brings its own CLIP."""
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
        state = ckpt["model"] if isinstance(ckpt, dict) and "model" in ckpt else ckpt
        clip_keys = [k for k in state if k.startswith("clip.")]
        if clip_keys:
            logger.info(
                "prior checkpoint %s: ignoring %d bundled CLIP tensors", path, len(clip_keys)
            )
            state = {k: v for k, v in state.items() if not k.startswith("clip.")}
        cfg = PriorConfig.from_state_dict(state, **overrides)
        logger.info("prior checkpoint %s: %s", path, asdict(cfg))
        prior = cls(cfg)
        prior.load_state_dict(state, strict=True)
        return prior.eval()

    # --- forward process ---

    def q_sample(self, x_start: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) noise. All (B, d), t (B,)."""
        return (
            _gather(self.sqrt_alphas_cumprod, t, x_start) * x_start
            + _gather(self.sqrt_one_minus_alphas_cumprod, t, x_start) * noise
        )

    def predict_start_from_noise(self, x_t: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """Invert ``q_sample`` for x_0. (B, d)"""
        return (
            _gather(self.sqrt_recip_alphas_cumprod, t, x_t) * x_t
            - _gather(self.sqrt_recipm1_alphas_cumprod, t, x_t) * noise
        )

    def q_posterior(self, x_start: Tensor, x_t: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Mean (B, d), variance and clipped log variance (B, 1) of q(x_{t-1} | x_t, x_0)."""
        mean = (
            _gather(self.posterior_mean_coef1, t, x_t) * x_start
            + _gather(self.posterior_mean_coef2, t, x_t) * x_t
        )
        return (
            mean,
            _gather(self.posterior_variance, t, x_t),
            _gather(self.posterior_log_variance_clipped, t, x_t),
        )

    # --- network ---

    def predict(
        self,
        x_t: Tensor,
        t: Tensor,
        text_embed: Tensor,
        cond_drop: bool | Tensor = False,
        text_encodings: Tensor | None = None,
        text_mask: Tensor | None = None,
    ) -> Tensor:
        """Network output (B, d) for scaled x_t (B, d) at steps t (B,): x_0 if
        ``cfg.predict_x_start`` else the noise. ``cond_drop`` True gives the unconditional
        output; a (B,) bool tensor drops the conditioning of the rows where it is True."""
        if isinstance(cond_drop, Tensor):
            keep = ~cond_drop.to(device=x_t.device, dtype=torch.bool)
        else:
            keep = torch.full((x_t.shape[0],), not cond_drop, dtype=torch.bool, device=x_t.device)
        return self.net(x_t, t, text_embed, keep, text_encodings, text_mask)

    def predict_guided(
        self,
        x_t: Tensor,
        t: Tensor,
        text_embed: Tensor,
        cond_scale: float = 1.0,
        cond_drop: bool | Tensor = False,
        **text: Any,
    ) -> Tensor:
        """Classifier-free guidance: null + cond_scale (cond - null); cond_scale 1 = cond.

        ``cond_drop`` as in ``predict``, for the conditional output: a dropped row's output is
        the unconditional one whatever the scale."""
        cond = self.predict(x_t, t, text_embed, cond_drop=cond_drop, **text)
        if cond_scale == 1.0:
            return cond
        null = self.predict(x_t, t, text_embed, cond_drop=True, **text)
        return null + (cond - null) * cond_scale

    def _x_start(self, x_t: Tensor, t: Tensor, pred: Tensor) -> Tensor:
        """The denoised estimate x_0 from a network output, with the reference's clamps."""
        if self.cfg.predict_x_start:
            if self.cfg.sampling_clamp_l2norm:
                return _l2norm(pred) * self.image_embed_scale
            return pred
        # The reference clamps noise-parametrised estimates to [-1, 1] (in the scaled space).
        return self.predict_start_from_noise(x_t, t, pred).clamp(-1.0, 1.0)

    def p_mean_variance(
        self, x_t: Tensor, t: Tensor, text_embed: Tensor, cond_scale: float = 1.0, **text: Any
    ) -> tuple[Tensor, Tensor]:
        """Model p(x_{t-1} | x_t): mean (B, d) and log variance (B, 1), conditioning kept."""
        x0 = self._x_start(x_t, t, self.predict_guided(x_t, t, text_embed, cond_scale, **text))
        mean, _, log_var = self.q_posterior(x0, x_t, t)
        return mean, log_var

    # --- sampling ---

    def _randn(self, shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
        # Draw on the generator's device so that a seed gives the same numbers wherever the model
        # runs, then move.
        device = generator.device if generator is not None else self.betas.device
        z = torch.randn(shape, generator=generator, device=device, dtype=self.betas.dtype)
        return z.to(self.betas.device)

    def _times(self, steps: int) -> Tensor:
        """Descending, distinct step indices from T - 1 to 0, evenly spread. (steps,)"""
        big_t = self.num_timesteps
        if not 1 <= steps <= big_t:
            raise ValueError(f"steps must be in 1..{big_t}, got {steps}")
        times = torch.linspace(big_t - 1, 0, steps, dtype=torch.float64).round().long()
        return torch.unique_consecutive(times).to(self.betas.device)

    def _draw_drops(
        self, batch: int, cond_drop_prob: float, generator: torch.Generator | None
    ) -> bool | Tensor:
        """Which of ``batch`` chains take this step unconditioned: a (B,) bool tensor, or a
        bool for all of them.

        Drawn as the reference's ``prob_mask_like``: one float32 uniform per chain, kept where
        it is below 1 - ``cond_drop_prob``; a probability of 0 or 1 draws nothing.
        """
        if not 0.0 <= cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {cond_drop_prob}")
        keep_prob = 1 - cond_drop_prob
        if keep_prob == 1:
            return False
        if keep_prob == 0:
            return True
        device = generator.device if generator is not None else self.betas.device
        uniform = torch.rand(batch, generator=generator, device=device, dtype=torch.float32)
        return ~(uniform < keep_prob).to(self.betas.device)

    def _candidates(self, text_embed: Tensor, n: int) -> Tensor:
        if n < 1:
            raise ValueError(f"num_samples_per_batch must be at least 1, got {n}")
        return text_embed.repeat_interleave(n, dim=0)

    def _select(self, x0: Tensor, text_embed: Tensor, n: int) -> Tensor:
        """Unscale, then per text keep the candidate most cosine-similar to the text embedding
        (dalle2-pytorch's ``sample()``, which samples 2 and keeps the best; CLIP-Mesh calls the
        sampling loop itself, one chain per text). x0 (B n, d) -> (B, d)."""
        if n == 1:
            return x0 / self.image_embed_scale
        cands = (x0 / self.image_embed_scale).unflatten(0, (-1, n))
        sims = F.cosine_similarity(cands, text_embed[:, None].to(cands), dim=-1)
        return cands[torch.arange(cands.shape[0], device=cands.device), sims.argmax(dim=1)]

    def _init_noise(self, shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
        x = self._randn(shape, generator)
        if self.cfg.init_image_embed_l2norm:
            x = _l2norm(x) * self.image_embed_scale
        return x

    @torch.no_grad()
    def sample(
        self,
        text_embed: Tensor,
        steps: int | None = None,
        cond_scale: float = 1.0,
        generator: torch.Generator | None = None,
        num_samples_per_batch: int = 1,
        cond_drop_prob: float = SAMPLING_COND_DROP_PROB,
        **text: Any,
    ) -> Tensor:
        """Ancestral (DDPM) sampling. text_embed (B, d) -> unit-scale image embeddings (B, d).

        With the defaults, dalle2-pytorch 0.1.9's ``p_sample_loop`` as CLIP-Mesh calls it: one
        chain per text, each step unconditioned with probability ``cond_drop_prob``, no
        guidance scale. ``steps`` None = all T steps (the paper's); fewer uses an evenly
        respaced sub-chain with the betas recomputed from alpha_bar (Nichol & Dhariwal 2021).
        ``cond_drop_prob`` 0 keeps the conditioning at every step; ``num_samples_per_batch``
        n > 1 samples n chains per text and keeps the one closest to the text (dalle2-pytorch's
        ``sample()``).

        Random draws, in this order, C = B * n chains: x_T (C, d); then per step, the drop
        (C,) uniforms (none when ``cond_drop_prob`` is 0 or 1) and the noise (C, d), drawn at
        the last step too, where it is not used, as the reference draws it.
        """
        n = num_samples_per_batch
        cond_text = self._candidates(text_embed, n)
        text = {k: self._candidates(v, n) for k, v in text.items() if v is not None}
        times = self._times(steps if steps is not None else self.num_timesteps)
        full = times.numel() == self.num_timesteps
        abar = self.alphas_cumprod.double()
        x = self._init_noise((cond_text.shape[0], self.cfg.dim), generator)
        for i, t_now in enumerate(times.tolist()):
            liveness.mark(liveness.SAMPLING_PRIOR, i)
            t = torch.full((x.shape[0],), t_now, dtype=torch.long, device=x.device)
            drop = self._draw_drops(x.shape[0], cond_drop_prob, generator)
            pred = self.predict_guided(x, t, cond_text, cond_scale, cond_drop=drop, **text)
            x0 = self._x_start(x, t, pred)
            if full:  # the stored tables, exactly as the reference
                mean, _, log_var = self.q_posterior(x0, x, t)
            else:
                # Respaced chain: step i goes from t_now to t_prev with beta = 1 - abar_t/abar_prev.
                a_t = abar[t_now]
                a_p = abar[times[i + 1]] if i + 1 < times.numel() else abar.new_tensor(1.0)
                beta = 1 - a_t / a_p
                c1 = (beta * a_p.sqrt() / (1 - a_t)).to(x.dtype)
                c2 = ((1 - a_p) * (1 - beta).sqrt() / (1 - a_t)).to(x.dtype)
                mean = c1 * x0 + c2 * x
                log_var = (beta * (1 - a_p) / (1 - a_t)).clamp(min=1e-20).log().to(x.dtype)
            noise = self._randn(tuple(x.shape), generator)
            x = mean + (0.5 * log_var).exp() * noise if t_now > 0 else mean
        return self._select(x, text_embed, n)

    @torch.no_grad()
    def sample_ddim(
        self,
        text_embed: Tensor,
        steps: int = 50,
        eta: float = 0.0,
        cond_scale: float = 1.0,
        generator: torch.Generator | None = None,
        num_samples_per_batch: int = 1,
        cond_drop_prob: float = SAMPLING_COND_DROP_PROB,
        **text: Any,
    ) -> Tensor:
        """DDIM sampling (Song et al. 2021) over ``steps`` evenly spaced steps: eta 0 is
        deterministic given x_T and the drops, eta 1 with steps = T is the ancestral sampler
        (same draws, same result up to rounding). The options and the order of the draws are
        ``sample``'s. text_embed (B, d) -> unit-scale image embeddings (B, d)."""
        n = num_samples_per_batch
        cond_text = self._candidates(text_embed, n)
        text = {k: self._candidates(v, n) for k, v in text.items() if v is not None}
        times = self._times(steps)
        abar = self.alphas_cumprod
        x = self._init_noise((cond_text.shape[0], self.cfg.dim), generator)
        for i, t_now in enumerate(times.tolist()):
            liveness.mark(liveness.SAMPLING_PRIOR, i)
            t = torch.full((x.shape[0],), t_now, dtype=torch.long, device=x.device)
            drop = self._draw_drops(x.shape[0], cond_drop_prob, generator)
            pred = self.predict_guided(x, t, cond_text, cond_scale, cond_drop=drop, **text)
            x0 = self._x_start(x, t, pred)
            a_t = abar[t_now]
            a_p = abar[times[i + 1]] if i + 1 < times.numel() else abar.new_tensor(1.0)
            # Noise implied by x0 (after any clamp), so that the update is consistent with it.
            eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
            sigma = eta * ((1 - a_p) / (1 - a_t) * (1 - a_t / a_p)).sqrt()
            direction = (1 - a_p - sigma**2).clamp(min=0).sqrt()
            noise = self._randn(tuple(x.shape), generator)
            x = a_p.sqrt() * x0 + direction * eps + sigma * noise
        return self._select(x, text_embed, n)

    # --- training ---

    def loss(
        self,
        image_embed: Tensor,
        text_embed: Tensor,
        t: Tensor | None = None,
        noise: Tensor | None = None,
        cond_drop_prob: float | None = None,
        generator: torch.Generator | None = None,
        text_encodings: Tensor | None = None,
        text_mask: Tensor | None = None,
    ) -> Tensor:
        """Denoising loss (scalar) for unit-norm CLIP image embeddings (B, d) given text (B, d).

        t (B,) defaults to uniform steps, noise (B, d) to Gaussian; the conditioning is dropped
        per sample with ``cond_drop_prob`` (default ``cfg.cond_drop_prob``, 0.1) so that the
        unconditional output used by classifier-free guidance is trained. (dalle2-pytorch
        0.1.9 silently trains with no dropout when predicting x_0; pass 0 to reproduce it.)
        """
        b, device = image_embed.shape[0], image_embed.device
        gdev = generator.device if generator is not None else device
        if t is None:
            t = torch.randint(0, self.num_timesteps, (b,), generator=generator, device=gdev)
        if noise is None:
            noise = torch.randn(image_embed.shape, generator=generator, device=gdev)
        t, noise = t.to(device), noise.to(device, image_embed.dtype)
        p = self.cfg.cond_drop_prob if cond_drop_prob is None else cond_drop_prob
        keep = torch.rand(b, generator=generator, device=gdev).to(device) >= p
        x_start = image_embed * self.image_embed_scale
        x_t = self.q_sample(x_start, t, noise)
        pred = self.net(x_t, t, text_embed, keep, text_encodings, text_mask)
        if self.cfg.predict_x_start and self.cfg.training_clamp_l2norm:
            pred = _l2norm(pred) * self.image_embed_scale
        target = x_start if self.cfg.predict_x_start else noise
        if self.cfg.loss_type == "l1":
            return F.l1_loss(pred, target)
        if self.cfg.loss_type == "huber":
            return F.smooth_l1_loss(pred, target)
        return F.mse_loss(pred, target)


__all__ = [
    "SAMPLING_COND_DROP_PROB",
    "CausalTransformer",
    "DiffusionPrior",
    "DiffusionPriorNetwork",
    "PriorConfig",
    "cosine_betas",
    "linear_betas",
]
