"""``python -m clipmesh.training prior``: train a diffusion prior on paired CLIP embeddings;
``python -m clipmesh.training diffusion``: train the offline text-to-image diffusion model
(docs/OFFLINE_MODEL.md, "The offline diffusion model") into a diffusers folder.

Errors in the input (missing files, mismatched rows or widths, a --resume without a checkpoint
or with one of another run) are reported in one line and exit with status 2, no traceback. On
success the last line on stdout is a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import fields
from pathlib import Path

from ..optim.checkpoint import CheckpointError
from .prior import PriorTrainingError, TrainSettings, train_prior

log = logging.getLogger("clipmesh.training")


def _parser() -> argparse.ArgumentParser:
    defaults = TrainSettings()
    parser = argparse.ArgumentParser(prog="python -m clipmesh.training", description=__doc__)
    parser.add_argument("-q", "--quiet", action="store_true", help="only print errors")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser(
        "prior",
        help="train a diffusion prior",
        description="Train a diffusion prior; the checkpoint is OUT/prior.pt.",
    )
    train.add_argument("--text-emb", type=Path, required=True, help="[N, d] .npy of text embeds")
    train.add_argument("--image-emb", type=Path, required=True, help="[N, d] .npy of image embeds")
    train.add_argument("--out", type=Path, required=True, help="output folder")
    train.add_argument("--resume", action="store_true", help="continue from OUT/prior.pt")
    train.add_argument("--steps", type=int, default=defaults.steps, help="total steps")
    train.add_argument("--batch", type=int, default=defaults.batch)
    train.add_argument("--lr", type=float, default=defaults.lr)
    train.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    train.add_argument("--grad-clip", type=float, default=defaults.grad_clip, help="0 = none")
    arch = train.add_argument_group("prior architecture (PriorConfig; defaults: the published)")
    arch.add_argument("--dim", type=int, default=None, help="default: the embeddings' width")
    arch.add_argument("--depth", type=int, default=None)
    arch.add_argument("--heads", type=int, default=None)
    arch.add_argument("--dim-head", type=int, default=None)
    arch.add_argument("--timesteps", type=int, default=None)
    train.add_argument("--val-fraction", type=float, default=defaults.val_fraction)
    train.add_argument("--val-every", type=int, default=defaults.val_every)
    train.add_argument("--val-max", type=int, default=defaults.val_max, help="rows validated")
    train.add_argument("--val-steps", type=int, default=defaults.val_steps, help="DDIM steps")
    train.add_argument("--ema-decay", type=float, default=defaults.ema_decay)
    train.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every)
    train.add_argument("--seed", type=int, default=defaults.seed)
    train.add_argument("--device", default=defaults.device, help="torch device (default cpu)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    _diffusion_parser(sub)
    return parser


def _diffusion_parser(sub) -> None:
    from .offline_diffusion import DiffusionTraining

    defaults = DiffusionTraining()
    diffusion = sub.add_parser(
        "diffusion",
        help="train the offline diffusion model",
        description="Train the offline text-to-image diffusion model into OUT (diffusers "
        "layout), then sample every caption and judge the samples with offline-shapes-eval.",
    )
    diffusion.add_argument("--out", type=Path, required=True, help="output folder")
    for name in ("seed", "steps", "batch", "warmup", "views_per_shape", "log_every"):
        diffusion.add_argument(
            "--" + name.replace("_", "-"), type=int, default=getattr(defaults, name)
        )
    for name in ("lr", "rendered_fraction"):
        diffusion.add_argument(
            "--" + name.replace("_", "-"), type=float, default=getattr(defaults, name)
        )
    diffusion.add_argument(
        "--threads", type=int, default=1, help="torch threads (the result depends on it)"
    )
    diffusion.add_argument(
        "--rendered", action="append", default=[], type=Path, metavar="FILE",
        help="a Blender set of tools/render_blender_shapes.py (repeatable)",
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.ERROR if args.quiet else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command == "diffusion":
        return _train_diffusion(args)
    # Every TrainSettings field has its option of the same name.
    settings = TrainSettings(**{f.name: getattr(args, f.name) for f in fields(TrainSettings)})
    try:
        result = train_prior(
            args.text_emb,
            args.image_emb,
            args.out,
            settings,
            resume=args.resume,
            progress=not (args.quiet or args.no_progress),
            dim=args.dim,
            depth=args.depth,
            heads=args.heads,
            dim_head=args.dim_head,
            timesteps=args.timesteps,
        )
    except (PriorTrainingError, CheckpointError) as error:
        log.error("%s", error)
        return 2
    sys.stdout.write(json.dumps(result.summary()) + "\n")
    return 0


def _train_diffusion(args: argparse.Namespace) -> int:
    import torch

    from .offline_diffusion import DiffusionTraining, train_and_save

    missing = [p for p in args.rendered if not p.is_file()]
    if missing:
        log.error("no rendered set at %s (make one with tools/render_blender_shapes.py)", missing)
        return 2
    names = [f.name for f in fields(DiffusionTraining) if f.name != "rendered"]
    settings = DiffusionTraining(
        **{name: getattr(args, name) for name in names},
        rendered=tuple(str(p.resolve()) for p in args.rendered),
    )
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    record = train_and_save(settings, args.out)
    sys.stdout.write(json.dumps(record["figures"]) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
