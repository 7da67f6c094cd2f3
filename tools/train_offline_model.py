"""Train the shipped shapes-and-colours CLIP models (docs/OFFLINE_MODEL.md).

The command line of ``clipmesh.training.offline_clip.train_and_save``: the data, the model and
the loss are described there and in ``clipmesh.training.offline_renders``. The model folder
(``open_clip_config.json``, ``open_clip_model.safetensors`` and the run's ``training.json``)
goes to OUT/NAME, by default among the shipped models.

Blender's share of the training images comes from the sets of its training rigs (``train``,
``studio``), each rendered once by ``tools/render_blender_shapes.py`` into the project's cache
(``$CLIPMESH_CACHE``, else ~/.cache/clipmesh) the first time it is needed, then read from there;
``--rendered`` names the rigs or files to draw from (repeatable: the sets are pooled), ``--rendered
none`` trains on our renderer's images alone. The models are evaluated on the held-out Blender
sets shipped in tests/data as well.

Usage:
    python tools/train_offline_model.py --name offline-shapes --seed 1
    python tools/train_offline_model.py --name offline-shapes-eval --seed 2
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from clipmesh.cache import cache_root  # noqa: E402
from clipmesh.guidance.shipped import MODELS_DIR  # noqa: E402
from clipmesh.training.offline_clip import VISION_TOWERS, TrainingRun, train_and_save  # noqa: E402
from tools.render_blender_shapes import TRAINING_RIGS, render_set  # noqa: E402

#: Blender's training sets: views of each of the 54 classes, and the stored size, of every rig.
BLENDER_SET_VIEWS_PER_CLASS = 96
BLENDER_SET_SIZE = 128
#: The held-out sets the models are measured on (tools/render_blender_shapes.py made them).
EVAL_SETS = (
    f"blender_held_out={ROOT / 'tests/data/blender_held_out.npz'}",
    f"blender_outdoor={ROOT / 'tests/data/blender_outdoor.npz'}",
    f"blender_default={ROOT / 'tests/data/blender_default.npz'}",
)


def cached_rendered_set(rig: str) -> Path:
    """The cached Blender training set of ``rig``, rendered first if it is not there yet."""
    views, size = BLENDER_SET_VIEWS_PER_CLASS, BLENDER_SET_SIZE
    path = cache_root() / "offline-renders" / f"blender-{rig}-{views}x54-{size}px.npz"
    if not path.is_file():
        logging.info("rendering Blender's %s set into %s (once)", rig, path)
        render_set(rig, views, size, path)
    return path


def rendered_sets(choices: Sequence[str]) -> tuple[str, ...]:
    """``--rendered``'s values as files: a training rig's name is its cached set."""
    if list(choices) == ["none"]:
        return ()
    if "none" in choices:
        raise ValueError("--rendered none cannot be combined with other sets")
    return tuple(str(cached_rendered_set(c)) if c in TRAINING_RIGS else c for c in choices)


def _parser() -> argparse.ArgumentParser:
    defaults = {f.name: f.default for f in fields(TrainingRun)}
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--name", required=True, help="model folder name, e.g. offline-shapes")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument(
        "--out",
        type=Path,
        default=MODELS_DIR,
        help="parent folder of the model folder (default: the shipped models)",
    )
    parser.add_argument("--steps", type=int, default=defaults["steps"])
    parser.add_argument("--views-per-shape", type=int, default=defaults["views_per_shape"])
    parser.add_argument("--image-size", type=int, default=defaults["image_size"])
    parser.add_argument("--tower", choices=sorted(VISION_TOWERS), default=defaults["tower"])
    parser.add_argument(
        "--views-per-class",
        type=int,
        default=defaults["views_per_class"],
        help="views of each class a step",
    )
    parser.add_argument(
        "--rendered",
        action="append",
        default=None,
        help=(
            f"a Blender training set: a rig's name ({', '.join(TRAINING_RIGS)}; its set is"
            " rendered into the cache once), a file, or 'none'; repeat to pool sets"
            " (default: train)"
        ),
    )
    parser.add_argument(
        "--rendered-views-per-class",
        type=int,
        default=defaults["rendered_views_per_class"],
        help="of the views of each class a step, how many from the rendered set",
    )
    parser.add_argument(
        "--no-vary-rendered",
        dest="vary_rendered",
        action="store_false",
        help="draw the rendered set's images as they are (mirrored only), not varied",
    )
    parser.add_argument(
        "--init",
        default=None,
        help="go on training from this model: a shipped model's name or a model folder",
    )
    parser.add_argument("--lr", type=float, default=defaults["lr"], help="peak learning rate")
    parser.add_argument(
        "--warmup", type=int, default=defaults["warmup"], help="steps of learning-rate warm-up"
    )
    parser.add_argument(
        "--class-shape-weight",
        type=float,
        default=defaults["class_shape_weight"],
        help="weight of the shape-only loss on the coloured class views (0: grey views only)",
    )
    parser.add_argument(
        "--threads", type=int, default=defaults["threads"], help="torch threads (results depend)"
    )
    parser.add_argument(
        "--eval-views", type=int, default=defaults["eval_views"], help="fresh views per caption"
    )
    parser.add_argument("--eval-seed", type=int, default=None, help="default: 1000 + seed")
    parser.add_argument(
        "--eval-set",
        dest="eval_sets",
        action="append",
        default=None,
        help="NAME=FILE of held-out renders (repeatable; default: the shipped Blender sets)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        args.rendered = rendered_sets(args.rendered or ["train"])
    except ValueError as error:
        parser.error(str(error))
    args.eval_sets = tuple(EVAL_SETS if args.eval_sets is None else args.eval_sets)
    if args.init is not None and not Path(args.init).is_dir():
        if not (MODELS_DIR / args.init).is_dir():
            parser.error(f"--init: {args.init!r} is neither a model folder nor a shipped model")
        args.init = str(MODELS_DIR / args.init)
    # Every TrainingRun field has its option of the same name.
    run = TrainingRun(**{f.name: getattr(args, f.name) for f in fields(TrainingRun)})
    train_and_save(run, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
