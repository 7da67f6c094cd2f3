"""Train the shipped shapes-and-colours CLIP models (docs/OFFLINE_MODEL.md; issue 7).

A small open_clip CLIP (custom config: a small ViT image tower, a small text tower with
open_clip's own 49408-token vocabulary) learns captions such as "a red cube" from renders made
by the project's own differentiable renderer (clipmesh.render): six closed primitives in nine
colours, from the optimizer's random views, lights, image offsets and backgrounds. The
vocabulary (SHAPES, COLOURS, TEMPLATES, classes, caption) is the library's
(clipmesh.guidance.offline_vocabulary), which the end-to-end judges share.

How the data is made, and why:

- Geometry and lighting are rendered once per view with a white, opaque albedo on black; the
  render of that view in colour ``c`` over background ``B`` is then ``c * S + B * (1 - A)``
  (``S`` the shaded white render, ``A`` its coverage): the renderer's shading is linear in
  the albedo. So every training step composites fresh colours and backgrounds onto a pool of
  renders at almost no cost. Evaluation renders every view in full, through ``render``.
- Views: a quarter of them exactly the optimizer's (clipmesh/optim/loop.py ``_render_views``:
  elevation 90 * Beta(1, 5), fov 30-90 deg, distance 5-12 bounding-sphere radii), what the
  guiding model is shown; three quarters "framed" (elevation uniform in 0-50 deg, fov 30-60 deg,
  distance 3-7 radii), where the object is large enough at the models' 64 px to tell a cube
  from a cylinder, and the held-out 45 deg evaluation pose is inside what the models know (as
  it is for a real CLIP). All with image offsets up to 0.25, cosine-sampled lights and
  ``random_backgrounds`` (made at 4x the input size and downsampled, as the optimizer's
  512^2 backgrounds reach CLIP).
- Grey 0.5 (the optimizer's untextured views) is one of the colours, and an extra loss teaches
  shape alone: an untextured grey render must rank "a <colour> <its shape>" first among the
  six shapes in that colour, so that untextured views pull the geometry toward the prompt's
  shape whatever its colour word.

Loss: the symmetric InfoNCE of CLIP with its learnable temperature (logit scale), on batches
holding each shape-colour class exactly once (so there are no false negatives). Everything is
seeded and single-threaded by default: the same arguments give the same weights, bit for bit.

Usage:
    python tools/train_offline_model.py --name offline-shapes --seed 1
    python tools/train_offline_model.py --name offline-shapes-eval --seed 2
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from clipmesh.geometry import TriangleMesh  # noqa: E402
from clipmesh.guidance.offline_vocabulary import (  # noqa: E402
    COLOURS,
    SHAPES,
    TEMPLATES,
    caption,
    classes,
)
from clipmesh.render.augment import random_backgrounds  # noqa: E402
from clipmesh.render.camera import (  # noqa: E402
    Cameras,
    held_out_camera,
    image_offsets,
    light_directions,
    sample_cameras,
)
from clipmesh.render.renderer import UNTEXTURED_GREY, RenderMesh, render  # noqa: E402

_logger = logging.getLogger("train_offline_model")

# Optimizer's view ranges (clipmesh/optim/config.py Config defaults).
FOV_DEG = (30.0, 90.0)
DISTANCE = (5.0, 12.0)
MAX_OFFSET = 0.25
# The framed views (module doc).
FRAMED_FOV_DEG = (30.0, 60.0)
FRAMED_DISTANCE = (3.0, 7.0)
FRAMED_ELEVATION_MAX = 50.0
# Backgrounds are made at this multiple of the input size, then downsampled.
BACKGROUND_SUPERSAMPLE = 4
# Colour jitter per channel (uniform +-), so that "red" is a range, not one value.
COLOUR_JITTER = 0.06


#: Image towers: open_clip's ModifiedResNet (a layers list) or its ViT. The shipped models use
#: the ResNet: from scratch on this data a small ViT learned far too slowly for the CPU budget
#: (about 20% batch accuracy after 600 steps, docs/OFFLINE_MODEL.md).
VISION_TOWERS = {
    "resnet": {"layers": [1, 1, 1, 1], "width": 16},
    "vit": {"patch_size": 8, "width": 128, "layers": 4, "head_width": 32, "mlp_ratio": 2.0},
}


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


def normalized_mesh(mesh: TriangleMesh, scale: Sequence[float] = (1.0, 1.0, 1.0)) -> RenderMesh:
    """A white, opaque RenderMesh of ``mesh`` scaled per axis, then framed as the optimizer
    frames a scene: bounding-box centre at the origin, bounding-sphere radius 1. Smooth
    (area-weighted) vertex normals."""
    v = mesh.vertices * np.asarray(scale, dtype=np.float64)
    v = v - (v.min(0) + v.max(0)) / 2
    v = v / np.linalg.norm(v, axis=1).max()
    f = mesh.faces
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, f[:, k], face_n)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return RenderMesh(
        positions=torch.tensor(v, dtype=torch.float32),
        normals=torch.tensor(normals, dtype=torch.float32),
        tris=torch.tensor(f, dtype=torch.int64),
        uvs=torch.tensor(mesh.uvs, dtype=torch.float32),
        uv_faces=torch.tensor(mesh.uv_faces, dtype=torch.int64),
        albedo=torch.ones(1, 1, 4),
    )


def framed_cameras(n: int, generator: torch.Generator) -> Cameras:
    """Random "framed" views (module doc): elevation U[0, 50] deg, fov 30-60, distance 3-7."""
    return sample_cameras(
        n,
        generator=generator,
        fov=FRAMED_FOV_DEG,
        distance=FRAMED_DISTANCE,
        elevation_max_deg=FRAMED_ELEVATION_MAX,
        elevation_beta=1.0,
    )


def _concat(parts: Sequence[Cameras]) -> Cameras:
    return Cameras(
        view=torch.cat([c.view for c in parts]),
        proj=torch.cat([c.proj for c in parts]),
        eye=torch.cat([c.eye for c in parts]),
        fov_deg=torch.cat([c.fov_deg for c in parts]),
        target=torch.cat([c.target for c in parts]),
    )


def training_cameras(n: int, generator: torch.Generator) -> Cameras:
    """n // 4 of the optimizer's views, then framed views (module doc)."""
    first = n // 4
    optimizer_views = sample_cameras(
        first, generator=generator, fov=FOV_DEG, distance=DISTANCE, elevation_max_deg=90.0
    )
    return _concat([optimizer_views, framed_cameras(n - first, generator)])


def backgrounds(n: int, size: int, generator: torch.Generator) -> torch.Tensor:
    """[n,size,size,3] random_backgrounds made at BACKGROUND_SUPERSAMPLE x size, downsampled."""
    big = size * BACKGROUND_SUPERSAMPLE
    return resize(random_backgrounds(n, big, big, generator), size)


def resize(images: torch.Tensor, size: int) -> torch.Tensor:
    """[B,H,W,C] -> [B,size,size,C], antialiased bicubic as ClipGuidance resizes renders."""
    x = images.permute(0, 3, 1, 2)
    x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False, antialias=True)
    return x.permute(0, 2, 3, 1)


@dataclass
class ShadingPool:
    """Per shape, renders of white opaque meshes on black: shading ``S`` [N,s,s,1] and
    coverage ``A`` [N,s,s,1] (float16, at the model's input size)."""

    shading: dict[str, torch.Tensor]
    coverage: dict[str, torch.Tensor]


def render_pool(
    views_per_shape: int, size: int, generator: torch.Generator, chunk: int = 24
) -> ShadingPool:
    """Render the geometry-and-lighting pool at twice ``size``, downsampled to ``size``.

    Each chunk of views gets its own mild per-axis stretch of the primitive (0.85-1.15), so the
    models see a family of cubes, not one cube.
    """
    res = 2 * size
    shading, coverage = {}, {}
    for name, make in SHAPES.items():
        mesh = make()
        s_parts, a_parts = [], []
        done = 0
        while done < views_per_shape:
            n = min(chunk, views_per_shape - done)
            stretch = 0.85 + 0.3 * torch.rand(3, generator=generator, dtype=torch.float64)
            if name in ("sphere", "cube", "torus"):
                # Their identity is their symmetry: keep x = y (a torus stays round).
                stretch[1] = stretch[0]
            rmesh = normalized_mesh(mesh, stretch.tolist())
            cameras = training_cameras(n, generator)
            lights = light_directions(cameras, generator)
            offsets = image_offsets(n, generator, MAX_OFFSET)
            with torch.no_grad():
                out = render(
                    rmesh,
                    cameras,
                    res,
                    torch.zeros(1, res, res, 3),
                    light_pos=lights,
                    layers=1,
                    offsets=offsets,
                )
            s_parts.append(resize(out.image[..., :1], size).half())
            a_parts.append(resize(out.alpha, size).clamp(0, 1).half())
            done += n
        shading[name] = torch.cat(s_parts)
        coverage[name] = torch.cat(a_parts)
    return ShadingPool(shading, coverage)


def jittered(colour: Sequence[float], n: int, generator: torch.Generator) -> torch.Tensor:
    """[n,3] colours within +-COLOUR_JITTER of ``colour``, clamped to [0, 1]."""
    base = torch.tensor(colour, dtype=torch.float32)
    noise = (2 * torch.rand(n, 3, generator=generator) - 1) * COLOUR_JITTER
    return (base + noise).clamp(0.0, 1.0)


def composite_batch(
    pool: ShadingPool,
    shapes: Sequence[str],
    colours: torch.Tensor,
    generator: torch.Generator,
) -> torch.Tensor:
    """[B,s,s,3] images: a random pool view of each shape, in each colour [B,3], over a fresh
    random background."""
    size = next(iter(pool.shading.values())).shape[1]
    images_s, images_a = [], []
    for shape in shapes:
        k = int(torch.randint(len(pool.shading[shape]), (1,), generator=generator))
        images_s.append(pool.shading[shape][k])
        images_a.append(pool.coverage[shape][k])
    s = torch.stack(images_s).float()
    a = torch.stack(images_a).float()
    background = backgrounds(len(shapes), size, generator)
    return colours[:, None, None, :] * s + background * (1.0 - a)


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
    pp = config["preprocess_cfg"]
    mean = torch.tensor(pp["mean"]).view(1, 3, 1, 1)
    std = torch.tensor(pp["std"]).view(1, 3, 1, 1)
    return (images.permute(0, 3, 1, 2) - mean) / std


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
    log_every: int = 50,
) -> tuple[torch.nn.Module, dict, dict]:
    """Train one model. Returns (model in eval mode, its open_clip config, a training log).

    Each step shows every (shape, colour) class ``views_per_class`` times: images are scored
    against the classes' captions (image -> text) and each caption against all images, its
    own class's views sharing the target (text -> image).
    """
    config = model_config(image_size, tower)
    generator = torch.Generator().manual_seed(seed)
    started = time.perf_counter()
    pool = render_pool(views_per_shape, image_size, generator)
    render_s = time.perf_counter() - started
    _logger.info("rendered %d pool views in %.1f s", views_per_shape * len(SHAPES), render_s)

    model = build_model(config, seed)
    tokenizer = _tokenizer(config)
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embedding" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embedding" not in n)]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": 0.05}, {"params": rest, "weight_decay": 0.0}],
        lr=lr,
        betas=(0.9, 0.98),
        eps=1e-6,
    )
    pairs = classes()
    shape_names = list(SHAPES)
    colour_names = list(COLOURS)
    log: dict = {"steps": [], "render_s": render_s}
    model.train()
    for step in range(steps):
        scale_lr = min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * step / steps))
        for group in optimizer.param_groups:
            group["lr"] = lr * scale_lr
        # Main batch: every (shape, colour) views_per_class times, a random template each.
        shown = pairs * views_per_class
        colours = torch.cat([jittered(COLOURS[c], 1, generator) for _, c in shown])
        images = composite_batch(pool, [s for s, _ in shown], colours, generator)
        templates = torch.randint(len(TEMPLATES), (len(pairs),), generator=generator)
        texts = [caption(s, c, int(t)) for (s, c), t in zip(pairs, templates, strict=True)]
        # Shape-only batch: untextured grey views against the six shapes in one colour word.
        grey_shapes = [s for s in shape_names for _ in range(grey_per_shape)]
        grey = composite_batch(
            pool, grey_shapes, torch.full((len(grey_shapes), 3), UNTEXTURED_GREY), generator
        )
        word = colour_names[int(torch.randint(len(colour_names), (1,), generator=generator))]
        shape_texts = [caption(s, word) for s in shape_names]

        tokens = tokenizer(texts + shape_texts)
        image_emb = F.normalize(model.encode_image(_normalize(torch.cat([images, grey]), config)))
        text_emb = F.normalize(model.encode_text(tokens))
        scale = model.logit_scale.exp().clamp(max=100.0)
        n, m = len(pairs), len(shown)
        logits = scale * image_emb[:m] @ text_emb[:n].T  # [m images, n captions]
        target = torch.arange(n).repeat(views_per_class)
        own = F.one_hot(target, n).T.float() / views_per_class  # [n, m]: a caption's views
        clip_loss = (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, own)) / 2
        shape_logits = scale * image_emb[m:] @ text_emb[n:].T
        shape_target = torch.tensor([shape_names.index(s) for s in grey_shapes])
        shape_loss = F.cross_entropy(shape_logits, shape_target)
        loss = clip_loss + 0.5 * shape_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            model.logit_scale.clamp_(0, math.log(100.0))
        if step % log_every == 0 or step == steps - 1:
            accuracy = float((logits.argmax(1) == target).float().mean())
            entry = {
                "step": step,
                "loss": round(float(loss.detach()), 4),
                "batch_accuracy": round(accuracy, 3),
                "logit_scale": round(float(scale), 2),
                "elapsed_s": round(time.perf_counter() - started, 1),
            }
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


# --------------------------------------------------------------------------------------------
# Evaluation on fresh renders (full renders through clipmesh.render.render).


def render_caption_views(
    shape: str,
    colour: str,
    n: int,
    generator: torch.Generator,
    *,
    res: int = 128,
    held_out: bool = False,
) -> torch.Tensor:
    """[n,res,res,3] full renders of a coloured primitive over random backgrounds.

    ``held_out``: the evaluation pose (45 deg elevation, fov 60, distance 10) at n azimuths
    spread round the object (plus a random phase), no image offset; else random framed views
    (``framed_cameras``) with image offsets.
    """
    rmesh = normalized_mesh(SHAPES[shape]())
    colour_rgb = jittered(COLOURS[colour], 1, generator)[0]
    rmesh.albedo = torch.cat([colour_rgb, torch.ones(1)]).view(1, 1, 4)
    if held_out:
        phase = float(torch.rand(1, generator=generator)) * 360.0
        cameras = _concat([held_out_camera(azimuth_deg=phase + 360.0 * k / n) for k in range(n)])
        offsets = None
    else:
        cameras = framed_cameras(n, generator)
        offsets = image_offsets(n, generator, MAX_OFFSET)
    lights = light_directions(cameras, generator)
    background = random_backgrounds(n, res, res, generator)
    with torch.no_grad():
        return render(
            rmesh, cameras, res, background, light_pos=lights, layers=2, offsets=offsets
        ).image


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


def evaluate_folder(folder: Path, seed: int, views_per_caption: int) -> dict:
    """Accuracies of the saved model in ``folder`` (loaded as ClipGuidance would load it)."""
    from clipmesh.guidance import ClipGuidance, ModelSpec

    guidance = ClipGuidance([ModelSpec(f"local-dir:{folder}", None)], offline=True)
    eight = tuple(c for c in COLOURS if c != "gray")
    return {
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--name", required=True, help="model folder name, e.g. offline-shapes")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "clipmesh" / "guidance" / "models",
        help="parent folder of the model folder (default: the shipped models)",
    )
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--views-per-shape", type=int, default=400)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--tower", choices=sorted(VISION_TOWERS), default="resnet")
    parser.add_argument("--views-per-class", type=int, default=2, help="views of each class a step")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (results depend)")
    parser.add_argument("--eval-views", type=int, default=4, help="fresh views per caption")
    parser.add_argument("--eval-seed", type=int, default=None, help="default: 1000 + seed")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    model, config, log = train(
        seed=args.seed,
        steps=args.steps,
        views_per_shape=args.views_per_shape,
        image_size=args.image_size,
        tower=args.tower,
        views_per_class=args.views_per_class,
    )
    folder = args.out / args.name
    path = save(model, config, folder)
    info = {
        "name": args.name,
        "seed": args.seed,
        "steps": args.steps,
        "views_per_shape": args.views_per_shape,
        "tower": args.tower,
        "views_per_class": args.views_per_class,
        "threads": args.threads,
        "torch": torch.__version__,
        "train_s": round(log["train_s"], 1),
        "pool_render_s": round(log["render_s"], 1),
        "weights_bytes": path.stat().st_size,
        "parameters": sum(p.numel() for p in model.parameters()),
        "log": log["steps"],
    }
    if args.eval_views > 0:
        started = time.perf_counter()
        eval_seed = 1000 + args.seed if args.eval_seed is None else args.eval_seed
        info.update(evaluate_folder(folder, eval_seed, args.eval_views))
        info["eval_s"] = round(time.perf_counter() - started, 1)
    (folder / "training.json").write_text(json.dumps(info, indent=2) + "\n")
    _logger.info(
        "%s: trained in %.1f s; %s",
        args.name,
        log["train_s"],
        {k: v for k, v in info.items() if k.startswith(("accuracy", "weights"))},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
