"""Training and evaluating the shipped shapes-and-colours CLIP models (docs/OFFLINE_MODEL.md).

A small open_clip CLIP (custom config: a small image tower, a small text tower with open_clip's
own 49408-token vocabulary) learns captions such as "a red cube" from renders of the
vocabulary of ``clipmesh.guidance.shipped`` (``clipmesh.training.offline_renders``: how the
images are made). ``tools/train_offline_model.py`` is the command line of ``train_and_save``.

- Grey 0.5 (``UNTEXTURED_GREY``, the optimizer's untextured views) is one of the colours, and
  an extra loss teaches shape alone: an untextured grey render must rank "a <colour> <its
  shape>" first among the six shapes in that colour, so that untextured views pull the
  geometry toward the prompt's shape whatever its colour word.
- Two renderers: with another renderer's set (``RenderedSet``, Blender's Cycles), the last
  ``rendered_views_per_class`` of each class's views a step come from it, each draw varied in
  view and tone (``vary_rendered``), the others from the project's renderer.
- Training can go on from a saved model (``init``), as the shipped models' later stages do.
- Loss: the symmetric InfoNCE of CLIP with its learnable temperature (logit scale), on batches
  holding each shape-colour class exactly once per ``views_per_class`` (so there are no false
  negatives); optionally (``class_shape_weight``) the same shape-only ranking for the coloured
  views too, among the six shapes' captions in each view's own colour, which weighs the
  within-colour mistakes (a cone taken for a pyramid) more than the InfoNCE alone does.
- Everything is seeded, and ``train_and_save`` runs single-threaded with torch's deterministic
  algorithms by default: the same arguments give the same weights, bit for bit.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from ..guidance.shipped import COLOURS, SHAPES, TEMPLATES, caption, classes
from ..render.renderer import UNTEXTURED_GREY
from .offline_renders import (
    RenderedSet,
    ShadingPool,
    composite_batch,
    draw_rendered,
    jittered,
    load_rendered_set,
    pooled,
    render_caption_views,
    render_pool,
)

__all__ = [
    "VISION_TOWERS",
    "TrainingRun",
    "build_model",
    "evaluate_folder",
    "grey_shape_accuracy",
    "model_config",
    "rendered_set_accuracy",
    "resized_pool_positions",
    "retrieval_accuracy",
    "save",
    "train",
    "train_and_save",
]

_logger = logging.getLogger(__name__)

#: Image towers: open_clip's ModifiedResNet (a layers list) or its ViT. The shipped models use
#: the ResNet: from scratch on this data a small ViT learned far too slowly for the CPU budget
#: (about 20% batch accuracy after 600 steps, docs/OFFLINE_MODEL.md).
VISION_TOWERS = {
    "resnet": {"layers": [1, 1, 1, 1], "width": 16},
    "vit": {"patch_size": 8, "width": 128, "layers": 4, "head_width": 32, "mlp_ratio": 2.0},
}
# Weight of the shape-only loss on untextured grey views against the CLIP loss.
SHAPE_LOSS_WEIGHT = 0.5
# CLIP's cap on the learnable logit scale (temperature).
MAX_LOGIT_SCALE = 100.0


def model_config(image_size: int = 64, tower: str = "resnet") -> dict:
    """The open_clip_config.json of the shipped models: a small image tower (VISION_TOWERS)
    and a 2-layer, 32-wide text transformer on open_clip's vocabulary; 64-dim embedding."""
    return {
        "model_cfg": {
            "embed_dim": 64,
            "vision_cfg": {"image_size": image_size, **VISION_TOWERS[tower]},
            "text_cfg": {
                "context_length": 16,
                "vocab_size": 49408,
                "width": 32,
                "heads": 4,
                "layers": 2,
                "mlp_ratio": 2.0,
            },
        },
        "preprocess_cfg": {
            "mean": [0.5, 0.5, 0.5],
            "std": [0.25, 0.25, 0.25],
            "interpolation": "bicubic",
            "resize_mode": "shortest",
        },
    }


def build_model(config: dict, seed: int) -> torch.nn.Module:
    """An open_clip CLIP of ``config``, initialized from ``seed``."""
    import open_clip

    torch.manual_seed(seed)
    return open_clip.model.CLIP(**config["model_cfg"])


def _tokenizer(config: dict):
    import open_clip

    return open_clip.tokenizer.SimpleTokenizer(
        context_length=config["model_cfg"]["text_cfg"]["context_length"]
    )


def _normalize(images: torch.Tensor, config: dict) -> torch.Tensor:
    """[B,s,s,3] in [0, 1] -> [B,3,s,s] normalized with the config's mean and std."""
    pp = config["preprocess_cfg"]
    mean = torch.tensor(pp["mean"]).view(1, 3, 1, 1)
    std = torch.tensor(pp["std"]).view(1, 3, 1, 1)
    return (images.permute(0, 3, 1, 2) - mean) / std


def _optimizer(model: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
    """AdamW with weight decay on the weight matrices only (not on embeddings, biases, norms)."""
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embedding" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embedding" not in n)]
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": 0.05}, {"params": rest, "weight_decay": 0.0}],
        lr=lr,
        betas=(0.9, 0.98),
        eps=1e-6,
    )


@dataclass
class _Batch:
    """One step's images and captions: ``images`` [m + g, s, s, 3], the m class views first,
    then the g untextured grey views; ``texts`` the n class captions, then the six shape
    captions in one colour word."""

    images: torch.Tensor
    texts: list[str]
    classes: int  # n
    class_views: int  # m = n * views_per_class
    grey_shapes: list[str]


def _draw_batch(
    pool: ShadingPool,
    views_per_class: int,
    grey_per_shape: int,
    generator: torch.Generator,
    rendered: RenderedSet | None = None,
    rendered_views_per_class: int = 0,
    vary_rendered: bool = True,
) -> _Batch:
    """Every (shape, colour) class ``views_per_class`` times with a random template each (the
    last ``rendered_views_per_class`` times from ``rendered``, each varied by
    ``offline_renders.vary_rendered`` if ``vary_rendered``), and ``grey_per_shape``
    untextured grey views of each shape against the six shapes in one random colour word."""
    pairs = classes()
    shape_names = list(SHAPES)
    colour_names = list(COLOURS)
    own = pairs * (views_per_class - rendered_views_per_class)
    colours = torch.cat([jittered(COLOURS[c], 1, generator) for _, c in own])
    images = composite_batch(pool, [s for s, _ in own], colours, generator)
    if rendered_views_per_class:
        labels = list(range(len(pairs))) * rendered_views_per_class
        drawn = draw_rendered(rendered, labels, generator, vary=vary_rendered)
        images = torch.cat([images, drawn])
    templates = torch.randint(len(TEMPLATES), (len(pairs),), generator=generator)
    texts = [caption(s, c, int(t)) for (s, c), t in zip(pairs, templates, strict=True)]
    grey_shapes = [s for s in shape_names for _ in range(grey_per_shape)]
    untextured = torch.full((len(grey_shapes), 3), UNTEXTURED_GREY)
    grey = composite_batch(pool, grey_shapes, untextured, generator)
    word = colour_names[int(torch.randint(len(colour_names), (1,), generator=generator))]
    shape_texts = [caption(s, word) for s in shape_names]
    return _Batch(
        torch.cat([images, grey]),
        texts + shape_texts,
        len(pairs),
        len(pairs) * views_per_class,
        grey_shapes,
    )


def _batch_loss(
    model: torch.nn.Module,
    tokenizer,
    config: dict,
    batch: _Batch,
    views_per_class: int,
    class_shape_weight: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, class logits [m, n], their targets [m], logit scale) of one batch: the symmetric
    InfoNCE over the class views (image -> caption, and caption -> its class's views) plus
    the shape-only loss on the grey views and, at ``class_shape_weight``, on the class views
    (each against the batch's captions of its own colour: one per shape)."""
    n, m = batch.classes, batch.class_views
    image_emb = F.normalize(model.encode_image(_normalize(batch.images, config)))
    text_emb = F.normalize(model.encode_text(tokenizer(batch.texts)))
    scale = model.logit_scale.exp().clamp(max=MAX_LOGIT_SCALE)
    logits = scale * image_emb[:m] @ text_emb[:n].T  # [m images, n captions]
    target = torch.arange(n).repeat(views_per_class)
    own = F.one_hot(target, n).T.float() / views_per_class  # [n, m]: a caption's views
    clip_loss = (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, own)) / 2
    shape_logits = scale * image_emb[m:] @ text_emb[n:].T
    shape_names = list(SHAPES)
    shape_target = torch.tensor([shape_names.index(s) for s in batch.grey_shapes])
    shape_loss = F.cross_entropy(shape_logits, shape_target)
    loss = clip_loss + SHAPE_LOSS_WEIGHT * shape_loss
    if class_shape_weight:
        loss = loss + class_shape_weight * F.cross_entropy(_same_colour(logits, target), target)
    return loss, logits, target, scale


def _same_colour(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Class logits [m, n] (columns in ``classes()``'s order) with every caption of another
    colour than the view's own class (``target`` [m]) at -inf: what is left ranks the six
    shapes in the view's colour."""
    colour_names = list(COLOURS)
    colour = torch.tensor([colour_names.index(c) for _, c in classes()])
    same = colour[None, :] == colour[target][:, None]
    return logits.masked_fill(~same, float("-inf"))


def train(
    *,
    seed: int,
    steps: int,
    views_per_shape: int,
    image_size: int = 64,
    tower: str = "resnet",
    lr: float = 2e-3,
    warmup: int = 100,
    grey_per_shape: int = 2,
    views_per_class: int = 1,
    rendered: Sequence[Path] = (),
    rendered_views_per_class: int = 1,
    vary_rendered: bool = True,
    init: Path | None = None,
    class_shape_weight: float = 0.0,
    log_every: int = 50,
) -> tuple[torch.nn.Module, dict, dict]:
    """Train one model. Returns (model in eval mode, its open_clip config, a training log).

    Each step shows every (shape, colour) class ``views_per_class`` times, the last
    ``rendered_views_per_class`` of them from the other renderer's sets at ``rendered``
    (``tools/render_blender_shapes.py`` files, pooled; none: our renderer's only; each draw
    varied by ``offline_renders.vary_rendered`` if ``vary_rendered``): images are scored
    against the classes' captions (image -> text) and each caption against all images, its
    own class's views sharing the target (text -> image). The learning rate warms up over
    ``warmup`` steps, then decays on a cosine. ``init``: a saved model folder to go on
    training from (its config must be this run's, or a ResNet's at another input size:
    ``_load_weights``), instead of fresh weights from ``seed``.
    ``class_shape_weight``: the weight of the shape-only loss on the class views (0: none).
    """
    config = model_config(image_size, tower)
    generator = torch.Generator().manual_seed(seed)
    started = time.perf_counter()
    pool = render_pool(views_per_shape, image_size, generator)
    render_s = time.perf_counter() - started
    _logger.info("rendered %d pool views in %.1f s", views_per_shape * len(SHAPES), render_s)
    other = pooled([load_rendered_set(path, image_size) for path in rendered]) if rendered else None
    other_views = rendered_views_per_class if other is not None else 0
    if not 0 <= other_views < views_per_class:
        raise ValueError(
            f"rendered_views_per_class must be in [0, {views_per_class}), got {other_views}"
        )

    model = build_model(config, seed)
    if init is not None:
        _load_weights(model, config, init)
    tokenizer = _tokenizer(config)
    optimizer = _optimizer(model, lr)
    log: dict = {"steps": [], "render_s": render_s}
    model.train()
    for step in range(steps):
        scale_lr = min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * step / steps))
        for group in optimizer.param_groups:
            group["lr"] = lr * scale_lr
        batch = _draw_batch(
            pool, views_per_class, grey_per_shape, generator, other, other_views, vary_rendered
        )
        loss, logits, target, scale = _batch_loss(
            model, tokenizer, config, batch, views_per_class, class_shape_weight
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            model.logit_scale.clamp_(0, math.log(MAX_LOGIT_SCALE))
        if step % log_every == 0 or step == steps - 1:
            right = (logits.argmax(1) == target).float()
            entry = {
                "step": step,
                "loss": round(float(loss.detach()), 4),
                "batch_accuracy": round(float(right.mean()), 3),
                "logit_scale": round(float(scale.detach()), 2),
                "elapsed_s": round(time.perf_counter() - started, 1),
            }
            if other_views:
                entry["rendered_batch_accuracy"] = round(
                    float(right[-other_views * batch.classes :].mean()), 3
                )
            log["steps"].append(entry)
            _logger.info("%s", entry)
    log["train_s"] = time.perf_counter() - started
    model.eval()
    return model, config, log


def save(model: torch.nn.Module, config: dict, folder: Path) -> Path:
    """Write ``folder``/open_clip_config.json and open_clip_model.safetensors (float16)."""
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "open_clip_config.json").write_text(json.dumps(config, indent=2) + "\n")
    state = {k: v.detach().to(torch.float16).contiguous() for k, v in model.state_dict().items()}
    path = folder / "open_clip_model.safetensors"
    save_file(state, str(path))
    path.chmod(0o644)  # safetensors writes 0600; package data must be readable by all
    return path


#: The image tower's one tensor that depends on the input size: the attention pool's
#: positions, [1 + g * g, width] for a g x g grid of features (input / 32 for the ResNet).
_POOL_POSITIONS = "visual.attnpool.positional_embedding"


def _with_image_size(config: dict, size: int) -> dict:
    """``config`` with the image tower's input size replaced by ``size``."""
    model = config["model_cfg"]
    vision = {**model["vision_cfg"], "image_size": size}
    return {**config, "model_cfg": {**model, "vision_cfg": vision}}


def resized_pool_positions(positions: torch.Tensor, grid: int) -> torch.Tensor:
    """The ResNet attention pool's positions [1 + g * g, w] for a ``grid`` x ``grid`` feature
    map: the first row (the pooled token's) kept, the g x g rows resampled bicubically, as
    one image of w channels, to the new grid (align_corners False: each row is the centre
    of its cell)."""
    side = math.isqrt(len(positions) - 1)
    if side * side != len(positions) - 1:
        raise ValueError(f"{len(positions) - 1} positions are not a square grid")
    cells = positions[1:].T.reshape(1, -1, side, side)
    cells = F.interpolate(cells, size=(grid, grid), mode="bicubic", align_corners=False)
    return torch.cat([positions[:1], cells.reshape(-1, grid * grid).T])


def _load_weights(model: torch.nn.Module, config: dict, folder: Path) -> None:
    """Load a folder written by ``save`` into ``model`` (float32), its config checked first.

    A ResNet model saved at another input size goes on at this run's: its weights are the
    same but for the attention pool's positions, which are resampled to the new feature grid
    (``resized_pool_positions``)."""
    from safetensors.torch import load_file

    saved = json.loads((folder / "open_clip_config.json").read_text())
    vision = config["model_cfg"]["vision_cfg"]
    size, resnet = vision["image_size"], isinstance(vision.get("layers"), list)
    if saved != config and not (resnet and _with_image_size(saved, size) == config):
        raise ValueError(f"{folder} holds a model of another config than this run's")
    weights = load_file(str(folder / "open_clip_model.safetensors"))
    state = {k: v.float() for k, v in weights.items()}
    if saved != config:
        state[_POOL_POSITIONS] = resized_pool_positions(state[_POOL_POSITIONS], size // 32)
    model.load_state_dict(state)


# --------------------------------------------------------------------------------------------
# Evaluation on fresh renders (full renders through clipmesh.render.render).


def retrieval_accuracy(
    guidance,
    *,
    seed: int,
    views_per_caption: int,
    colours: Sequence[str] = tuple(COLOURS),
    held_out: bool = False,
    res: int = 128,
) -> float:
    """Share of fresh renders whose own caption ("a red cube") ranks first among all
    shape x colour captions of ``colours``, under the first model of a ClipGuidance."""
    generator = torch.Generator().manual_seed(seed)
    pairs = classes(colours)
    texts = [caption(s, c) for s, c in pairs]
    text_emb = guidance.encode_text(texts)[0]
    correct = total = 0
    for index, (shape, colour) in enumerate(pairs):
        images = render_caption_views(
            shape, colour, views_per_caption, generator, res=res, held_out=held_out
        )
        with torch.no_grad():
            image_emb = guidance.encode_images(images)[0]
        correct += int((image_emb @ text_emb.T).argmax(1).eq(index).sum())
        total += len(images)
    return correct / total


def rendered_set_accuracy(guidance, path: Path) -> float:
    """Share of another renderer's images (a ``tools/render_blender_shapes.py`` file) whose own
    caption ranks first among the 54 captions, under the first model of a ClipGuidance (which
    resizes them to its input as it resizes any reference image)."""
    pairs = classes()
    text_emb = guidance.encode_text([caption(s, c) for s, c in pairs])[0]
    rendered = load_rendered_set(path)
    with torch.no_grad():
        image_emb = guidance.encode_images(rendered.images.float())[0]
    return float((image_emb @ text_emb.T).argmax(1).eq(rendered.labels).float().mean())


def grey_shape_accuracy(guidance, *, seed: int, views_per_shape: int, res: int = 128) -> float:
    """Share of untextured grey renders (the optimizer's views before a texture has grown:
    albedo ``UNTEXTURED_GREY``, framed views, random backgrounds) whose shape ranks first among
    the six "a gray <shape>" captions."""
    generator = torch.Generator().manual_seed(seed)
    shape_names = list(SHAPES)
    text_emb = guidance.encode_text([caption(s, "gray") for s in shape_names])[0]
    correct = total = 0
    for index, shape in enumerate(shape_names):
        images = render_caption_views(shape, "gray", views_per_shape, generator, res=res)
        with torch.no_grad():
            image_emb = guidance.encode_images(images)[0]
        correct += int((image_emb @ text_emb.T).argmax(1).eq(index).sum())
        total += len(images)
    return correct / total


def evaluate_folder(
    folder: Path, seed: int, views_per_caption: int, rendered_sets: dict[str, Path] | None = None
) -> dict:
    """Accuracies of the saved model in ``folder`` (loaded as ClipGuidance would load it): on
    fresh renders of our renderer, on its untextured grey views, and on each of
    ``rendered_sets`` (name -> another renderer's file) as ``accuracy_<name>``."""
    from ..guidance import ClipGuidance, ModelSpec

    guidance = ClipGuidance([ModelSpec(f"local-dir:{folder}", None)], offline=True)
    eight = tuple(c for c in COLOURS if c != "gray")
    rendered = {
        f"accuracy_{name}": rendered_set_accuracy(guidance, path)
        for name, path in (rendered_sets or {}).items()
    }
    return {
        **rendered,
        "accuracy_grey_shapes": grey_shape_accuracy(
            guidance, seed=seed + 3, views_per_shape=4 * views_per_caption
        ),
        "eval_seed": seed,
        "views_per_caption": views_per_caption,
        "accuracy_54": retrieval_accuracy(guidance, seed=seed, views_per_caption=views_per_caption),
        "accuracy_48_no_gray": retrieval_accuracy(
            guidance, seed=seed + 1, views_per_caption=views_per_caption, colours=eight
        ),
        "accuracy_54_held_out_45deg": retrieval_accuracy(
            guidance, seed=seed + 2, views_per_caption=views_per_caption, held_out=True
        ),
    }


# --------------------------------------------------------------------------------------------
# A whole run: train, save, evaluate, log.


@dataclass(frozen=True)
class TrainingRun:
    """One shipped model's training, as ``tools/train_offline_model.py`` takes it (its options
    have these names and defaults). ``rendered``: another renderer's training sets
    (``tools/render_blender_shapes.py`` files, pooled; none: our renderer's images only), the
    source of ``rendered_views_per_class`` of each class's ``views_per_class`` a step, each
    draw varied (``offline_renders.vary_rendered``) if ``vary_rendered``. ``init``: a saved
    model folder to go on training from (None: fresh weights); ``lr`` the peak learning rate
    after ``warmup`` steps. ``eval_views`` fresh views per caption are evaluated after
    training (0: none), from ``eval_seed`` (None: 1000 + ``seed``), and each of ``eval_sets``
    ("name=path" of another renderer's files). ``class_shape_weight``: the shape-only loss on
    the class views, against the CLIP loss (0: only the grey views have one)."""

    name: str
    seed: int
    steps: int = 3500
    views_per_shape: int = 400
    image_size: int = 64
    tower: str = "resnet"
    views_per_class: int = 3
    rendered: tuple[str, ...] = ()
    rendered_views_per_class: int = 1
    vary_rendered: bool = True
    init: str | None = None
    lr: float = 2e-3
    warmup: int = 100
    class_shape_weight: float = 0.0
    threads: int = 1
    eval_views: int = 4
    eval_seed: int | None = None
    eval_sets: tuple[str, ...] = ()

    def eval_set_paths(self) -> dict[str, Path]:
        """``eval_sets`` as name -> path."""
        pairs = [entry.partition("=") for entry in self.eval_sets]
        bad = [entry for entry, (_, sep, _) in zip(self.eval_sets, pairs, strict=True) if not sep]
        if bad:
            raise ValueError(f"eval sets are name=path, got {bad}")
        return {name: Path(path) for name, _, path in pairs}


def _record(run: TrainingRun, model: torch.nn.Module, log: dict, weights: Path) -> dict:
    """The training part of a run's ``training.json``: its settings, times, sizes and log."""
    return {
        "name": run.name,
        "seed": run.seed,
        "steps": run.steps,
        "views_per_shape": run.views_per_shape,
        "tower": run.tower,
        "views_per_class": run.views_per_class,
        "rendered": [Path(path).name for path in run.rendered],
        "rendered_views_per_class": run.rendered_views_per_class if run.rendered else 0,
        "vary_rendered": run.vary_rendered if run.rendered else None,
        "lr": run.lr,
        "warmup": run.warmup,
        "class_shape_weight": run.class_shape_weight,
        "image_size": run.image_size,
        "threads": run.threads,
        "torch": torch.__version__,
        "train_s": round(log["train_s"], 1),
        "pool_render_s": round(log["render_s"], 1),
        "weights_bytes": weights.stat().st_size,
        "parameters": sum(p.numel() for p in model.parameters()),
        "log": log["steps"],
    }


def _training_record(folder: Path) -> dict | None:
    """A saved model's ``training.json``, or None where it has none."""
    path = folder / "training.json"
    return json.loads(path.read_text()) if path.is_file() else None


def train_and_save(run: TrainingRun, out: Path) -> dict:
    """Train ``run`` on ``run.threads`` torch threads with deterministic algorithms (both
    restored afterwards), save the model as ``out/<name>/`` and evaluate it there; writes and
    returns the run's record (``training.json`` in that folder)."""
    init = Path(run.init) if run.init else None
    # The starting model's own record, read before ``out`` may be overwritten by this run.
    init_record = _training_record(init) if init is not None else None
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(run.threads)
    torch.use_deterministic_algorithms(True)
    try:
        model, config, log = train(
            seed=run.seed,
            steps=run.steps,
            views_per_shape=run.views_per_shape,
            image_size=run.image_size,
            tower=run.tower,
            views_per_class=run.views_per_class,
            rendered=[Path(path) for path in run.rendered],
            rendered_views_per_class=run.rendered_views_per_class,
            vary_rendered=run.vary_rendered,
            init=init,
            lr=run.lr,
            warmup=run.warmup,
            class_shape_weight=run.class_shape_weight,
        )
        folder = out / run.name
        info = _record(run, model, log, save(model, config, folder))
        if init is not None:
            info["init"] = {"folder": init.name, "record": init_record}
        if run.eval_views > 0:
            started = time.perf_counter()
            eval_seed = 1000 + run.seed if run.eval_seed is None else run.eval_seed
            info.update(evaluate_folder(folder, eval_seed, run.eval_views, run.eval_set_paths()))
            info["eval_s"] = round(time.perf_counter() - started, 1)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
    (folder / "training.json").write_text(json.dumps(info, indent=2) + "\n")
    _logger.info(
        "%s: trained in %.1f s; %s",
        run.name,
        log["train_s"],
        {k: v for k, v in info.items() if k.startswith(("accuracy", "weights"))},
    )
    return info
