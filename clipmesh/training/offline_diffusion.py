"""Training an offline text-to-image diffusion model of the shapes and colours
(docs/OFFLINE_MODEL.md, "The offline diffusion model": what it learns so far).

A small pixel-space text-to-image diffusion model learns the offline vocabulary
(``clipmesh.guidance.shipped``: six primitives in nine colours) from the images the offline CLIP
models learn from (``clipmesh.training.offline_renders``: the project's renderer's framed
views, here over a flat grey, and Blender's renders where a set is given), so that score
distillation can have a model to run end to end on machines that cannot fetch Stable
Diffusion.

- The model: diffusers' ``UNet2DConditionModel`` on RESOLUTION^2 RGB pixels scaled to [-1, 1]
  (no VAE), cross-attending to a small transformers ``CLIPTextModel`` over a character
  tokenizer, both trained from scratch; DDPM's linear noise schedule (Ho et al. 2020: betas
  1e-4 to 0.02 over 1000 steps), epsilon prediction.
- Captions: the vocabulary's templates ("a red cube", "a photo of a red cube", ...), half of
  them with the view suffix of the camera the image was rendered from (``guidance.sds.VIEWS``,
  Blender's renders never: their cameras are not kept), and ``UNCONDITIONAL_FRACTION`` of
  them dropped to "" for classifier-free guidance.
- Saved in the diffusers layout (``unet/``, ``text_encoder/``, ``tokenizer/``, ``scheduler/``,
  fp16 safetensors), loaded by ``clipmesh.guidance.diffusion.load_diffusion_model`` as any
  Stable Diffusion folder is.
- Seeded, with deterministic algorithms: the same arguments and thread count give the same
  weights.
"""

from __future__ import annotations

import json
import logging
import math
import string
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from ..guidance.sds import view_names, view_prompt
from ..guidance.shipped import COLOURS, TEMPLATES, caption, classes
from .offline_renders import (
    composite_batch,
    draw_rendered,
    framed_cameras,
    jittered,
    load_rendered_set,
    pooled,
    render_pool,
)

__all__ = [
    "RESOLUTION",
    "DiffusionTraining",
    "build_model",
    "character_text_encoder",
    "sample",
    "save",
    "train",
]

_logger = logging.getLogger(__name__)

#: Image side the model reads and makes, pixels.
RESOLUTION = 32
#: The tokenizer's padded length: the longest caption with a view suffix fits.
TEXT_LENGTH = 64
#: Captions dropped to "" (the unconditional branch of classifier-free guidance).
UNCONDITIONAL_FRACTION = 0.1
#: Captions given their view's suffix (of those from our renderer).
VIEW_SUFFIX_FRACTION = 0.5
#: The flat grey our renderer's views are composited over, uniform per image: a model that
#: denoises the training's noise backgrounds spends itself on them (the objects are a few
#: pixels of a 32^2 image) and learns little of the text.
BACKGROUND_GREY = (0.3, 1.0)
STEPS = 1000  # diffusion steps of the noise schedule
BETAS = (1e-4, 0.02)


@dataclass(frozen=True)
class DiffusionTraining:
    """One training run's settings (recorded beside the weights)."""

    seed: int = 0
    steps: int = 5000
    batch: int = 32
    lr: float = 2e-3
    warmup: int = 200
    views_per_shape: int = 600  # pool views of each shape (our renderer)
    rendered: tuple[str, ...] = ()  # Blender sets (tools/render_blender_shapes.py files)
    rendered_fraction: float = 0.25  # of each batch, from the rendered sets
    log_every: int = 100


def character_text_encoder(folder: Path, length: int, width: int, layers: int, heads: int) -> tuple:
    """(tokenizer, text encoder), fresh: a character vocabulary (CLIP's byte-level BPE with no
    merges: every character a token, word ends marked, enough for every caption of the
    vocabulary and its view suffixes) padded to ``length``, its files written into
    ``folder``, and a ``CLIPTextModel`` of ``layers`` layers of ``width`` over it."""
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for char in string.ascii_lowercase + string.digits + ",.-":
        vocab[char] = len(vocab)
        vocab[char + "</w>"] = len(vocab)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(
        str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=length
    )
    text = CLIPTextModel(
        CLIPTextConfig(
            vocab_size=len(vocab),
            hidden_size=width,
            intermediate_size=2 * width,
            num_hidden_layers=layers,
            num_attention_heads=heads,
            max_position_embeddings=length,
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        )
    )
    return tokenizer, text


def build_model(seed: int, folder: Path):
    """(unet, text encoder, tokenizer, scheduler), fresh from ``seed``; the tokenizer's files
    are written into ``folder``/tokenizer."""
    from diffusers import DDPMScheduler, UNet2DConditionModel

    torch.manual_seed(seed)
    tokenizer, text = character_text_encoder(folder / "tokenizer", TEXT_LENGTH, 64, 2, 4)
    unet = UNet2DConditionModel(
        sample_size=RESOLUTION,
        in_channels=3,
        out_channels=3,
        layers_per_block=1,
        block_out_channels=(16, 32, 64),
        norm_num_groups=8,
        cross_attention_dim=64,
        attention_head_dim=8,
        # Attention at 8^2 only (and in the middle block): at 16^2 it took half the step.
        down_block_types=("DownBlock2D", "DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D", "UpBlock2D"),
    )
    scheduler = DDPMScheduler(
        num_train_timesteps=STEPS, beta_schedule="linear", beta_start=BETAS[0], beta_end=BETAS[1]
    )
    return unet, text, tokenizer, scheduler


def _encode(text_model, tokenizer, prompts: Sequence[str]) -> torch.Tensor:
    tokens = tokenizer(
        list(prompts), padding="max_length", max_length=TEXT_LENGTH, truncation=True,
        return_tensors="pt",
    ).input_ids  # fmt: skip
    return text_model(tokens)[0]


def _batch(pool, other, settings: DiffusionTraining, generator: torch.Generator):
    """(images [B,s,s,3] in [0, 1], captions [B]): random classes, from our renderer's pool
    (with view suffixes) and, for ``rendered_fraction`` of the batch, from the rendered sets."""
    pairs = classes()
    n_other = round(settings.batch * settings.rendered_fraction) if other is not None else 0
    n_own = settings.batch - n_other
    labels = torch.randint(len(pairs), (settings.batch,), generator=generator).tolist()
    own = [pairs[k] for k in labels[:n_own]]
    colours = torch.cat([jittered(COLOURS[c], 1, generator) for _, c in own])
    picked: list[int] = []
    low, high = BACKGROUND_GREY
    grey = low + (high - low) * torch.rand(n_own, 1, 1, 1, generator=generator)
    images = composite_batch(pool, [s for s, _ in own], colours, generator, picked, grey)
    angles = torch.stack([pool.angles[s][k] for (s, _), k in zip(own, picked, strict=True)])
    views = view_names(angles[:, 0], angles[:, 1])
    templates = torch.randint(len(TEMPLATES), (settings.batch,), generator=generator).tolist()
    suffixed = (torch.rand(n_own, generator=generator) < VIEW_SUFFIX_FRACTION).tolist()
    texts = [
        view_prompt(caption(s, c, t), v if use else None)
        for (s, c), t, v, use in zip(own, templates[:n_own], views, suffixed, strict=True)
    ]
    if n_other:
        images = torch.cat([images, draw_rendered(other, labels[n_own:], generator, vary=True)])
        others = zip(labels[n_own:], templates[n_own:], strict=True)
        texts += [caption(*pairs[k], t) for k, t in others]
    dropped = (torch.rand(settings.batch, generator=generator) < UNCONDITIONAL_FRACTION).tolist()
    texts = ["" if drop else text for text, drop in zip(texts, dropped, strict=True)]
    return images, texts


def train(settings: DiffusionTraining, folder: Path):
    """Train the model; returns (unet, text encoder, tokenizer, scheduler, log). Needs
    diffusers and transformers."""
    generator = torch.Generator().manual_seed(settings.seed)
    started = time.perf_counter()
    # The framed views alone (3-7 radii): the optimizer's 5-12 leave the object a few pixels.
    pool = render_pool(settings.views_per_shape, RESOLUTION, generator, framed_cameras)
    render_s = time.perf_counter() - started
    rendered = [load_rendered_set(Path(p), RESOLUTION) for p in settings.rendered]
    other = pooled(rendered) if rendered else None
    unet, text, tokenizer, scheduler = build_model(settings.seed, folder)
    alphas = scheduler.alphas_cumprod
    parameters = [*unet.parameters(), *text.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=settings.lr, weight_decay=1e-4)
    log: dict = {"steps": [], "render_s": round(render_s, 1)}
    unet.train()
    text.train()
    for step in range(settings.steps):
        warm = min(1.0, (step + 1) / settings.warmup)
        for group in optimizer.param_groups:
            group["lr"] = settings.lr * warm * 0.5 * (1 + math.cos(math.pi * step / settings.steps))
        images, texts = _batch(pool, other, settings, generator)
        x0 = images.permute(0, 3, 1, 2) * 2.0 - 1.0
        t = torch.randint(STEPS, (len(x0),), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        a = alphas[t].view(-1, 1, 1, 1)
        noisy = a.sqrt() * x0 + (1 - a).sqrt() * noise
        predicted = unet(noisy, t, encoder_hidden_states=_encode(text, tokenizer, texts)).sample
        loss = F.mse_loss(predicted, noise)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
        if step % settings.log_every == 0 or step == settings.steps - 1:
            entry = {
                "step": step,
                "loss": round(float(loss.detach()), 4),
                "elapsed_s": round(time.perf_counter() - started, 1),
            }
            log["steps"].append(entry)
            _logger.info("%s", entry)
    log["train_s"] = round(time.perf_counter() - started, 1)
    unet.eval()
    text.eval()
    return unet, text, tokenizer, scheduler, log


@torch.no_grad()
def sample(model, prompts: Sequence[str], *, steps: int = 50, scale: float = 3.0, seed: int = 0):
    """[P,s,s,3] images in [0, 1] of ``prompts`` from a ``DiffusersModel`` of pixels: DDIM
    (eta 0) over ``steps`` evenly spaced steps, classifier-free guidance at ``scale``."""
    generator = torch.Generator().manual_seed(seed)
    side = model.resolution
    alphas = model.alphas_cumprod
    n = len(prompts)
    text = torch.cat([model.encode_text(list(prompts)), model.encode_text([""] * n)])
    x = torch.randn(n, 3, side, side, generator=generator)
    times = torch.linspace(len(alphas) - 1, 0, steps).round().long()
    for i, t in enumerate(times):
        eps_c, eps_u = model.predict_noise(torch.cat([x, x]), t.repeat(2 * n), text).chunk(2)
        eps = eps_u + scale * (eps_c - eps_u)
        a = alphas[t]
        x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-1, 1)
        a_next = alphas[times[i + 1]] if i + 1 < len(times) else torch.tensor(1.0)
        x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
    return ((x0 + 1) / 2).permute(0, 2, 3, 1).clamp(0, 1)


def save(unet, text, tokenizer, scheduler, folder: Path, record: dict) -> Path:
    """The diffusers folder (fp16 weights) and ``training.json`` (settings, log, figures)."""
    folder.mkdir(parents=True, exist_ok=True)
    unet.half().save_pretrained(folder / "unet")
    text.half().save_pretrained(folder / "text_encoder")
    unet.float()
    text.float()
    tokenizer.save_pretrained(folder / "tokenizer")
    scheduler.save_pretrained(folder / "scheduler")
    (folder / "training.json").write_text(json.dumps(record, indent=1) + "\n")
    return folder


def record_of(settings: DiffusionTraining, log: dict, figures: dict) -> dict:
    return {
        "settings": asdict(settings),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "log": log,
        "figures": figures,
    }


def sample_accuracy(model, *, per_class: int = 2, seed: int = 0) -> dict:
    """How often ``offline-shapes-eval`` captions the model's samples of each of the 54
    evaluation captions with that caption (and its shape, its colour): the samples upscaled
    to the judge's input."""
    from ..eval.judges import JUDGE_MODEL
    from ..guidance import ClipGuidance, ModelSpec
    from ..guidance.shipped import captions

    judge = ClipGuidance([ModelSpec(JUDGE_MODEL, None)], device="cpu")
    texts = captions()
    prompts = [text for text in texts for _ in range(per_class)]
    images = sample(model, prompts, seed=seed)
    with torch.no_grad():
        image_emb = F.normalize(judge.encode_images(images)[0], dim=-1)
        text_emb = F.normalize(judge.encode_text(texts)[0], dim=-1)
    picked = (image_emb @ text_emb.T).argmax(1).tolist()
    pairs = classes()
    own = [k for k in range(len(texts)) for _ in range(per_class)]
    right = [p == k for p, k in zip(picked, own, strict=True)]
    shape = [pairs[p][0] == pairs[k][0] for p, k in zip(picked, own, strict=True)]
    colour = [pairs[p][1] == pairs[k][1] for p, k in zip(picked, own, strict=True)]
    n = len(own)
    return {
        "samples": n,
        "caption_accuracy": round(sum(right) / n, 3),
        "shape_accuracy": round(sum(shape) / n, 3),
        "colour_accuracy": round(sum(colour) / n, 3),
    }


def train_and_save(settings: DiffusionTraining, out: Path) -> dict:
    """Train, save into ``out``, load the folder back as score distillation will, and judge
    its samples; returns the record written to ``out``/training.json."""
    from ..guidance.diffusion import load_diffusion_model

    unet, text, tokenizer, scheduler, log = train(settings, out)
    save(unet, text, tokenizer, scheduler, out, record_of(settings, log, {}))
    model = load_diffusion_model(out, torch.device("cpu"))
    started = time.perf_counter()
    figures = sample_accuracy(model)
    figures["sample_s"] = round(time.perf_counter() - started, 1)
    figures["size_bytes"] = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    record = record_of(settings, log, figures)
    (out / "training.json").write_text(json.dumps(record, indent=1) + "\n")
    return record
