"""``python -m clipmesh.eval run``: generate the shapes of a caption file (or of reference
images), resumably, by shards.

A **work unit** is one (ablation row, caption, sample). Sample ``s`` of every caption uses seed
``config.seed + s``: the paper makes 2 shapes per caption with different seeds, and every
ablation row gets the same seeds, so rows differ only by their switches. Each unit has its own
folder::

    DIR/captions.txt                                   the caption file used (the candidates)
    DIR/[<row>/]<caption index>-<slug>/<sample>/
        unit.json      the unit's inputs (caption, seed, config), written first
        checkpoint.pt  while it runs (every --checkpoint-every iterations), removed at the end
        sphere.obj, sphere.mtl, sphere_albedo.png, sphere_normal.png, preview.png
        error.json     only if the unit failed (message and traceback)
        result.json    the marker: written last, atomically, once everything else is there

With ``--images`` a unit is one (ablation row, reference image, sample) instead: the image is
the scene's reference target (``Scene.images``), its caption, if the list gives one, the
prompt (else the prompt is empty), and the folders are named after the image files::

    DIR/references.json                                the images used (the candidates)
    DIR/references/<image index>-<slug>.png            each image as it guided (8-bit sRGB)
    DIR/captions.txt                                   only if the list gives captions
    DIR/[<row>/]<image index>-<slug>/<sample>/
        reference.png  the unit's own reference image, as it guided; result.json names it
        ...            as above

A unit with ``result.json`` is finished and skipped by a rerun. One without it is redone: from
its checkpoint when ``unit.json`` holds the same config (an interrupted job continues where it
stopped), else from scratch.

``--shard K/N`` (0-based: K in 0..N-1) takes units K, K+N, K+2N, ... of the ordered unit list
(rows, then captions, then samples): the N shards partition the units, and consecutive units,
which are similar in cost, go to different shards.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import time
import traceback
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..cli.generate import (
    ABLATION_FLAGS,
    INT_OPTIONS,
    add_prior_options,
    build_scene,
    config_from_args,
)
from ..io.atomic import atomic_write
from ..io.export import write_json, write_objects, write_png, write_preview_grid
from ..optim.config import PRESETS, Config
from .captions import CAPTIONS_FILE, read_captions
from .paper import ABLATION_ROWS, AblationRow
from .references import (
    REFERENCE_FILE,
    REFERENCES_FILE,
    ReferenceImage,
    entry_name,
    read_references,
    write_references,
)

__all__ = [
    "CAPTIONS_FILE",
    "ERROR_FILE",
    "MARKER",
    "UNIT_FILE",
    "Unit",
    "add_parser",
    "parse_shard",
    "row_configs",
    "run",
    "run_unit",
    "shard",
    "work_units",
]

log = logging.getLogger(__name__)

MARKER = "result.json"
UNIT_FILE = "unit.json"
ERROR_FILE = "error.json"
CHECKPOINT = "checkpoint.pt"
PREVIEW_VIEWS = 8


@dataclass(frozen=True)
class Unit:
    """One shape to make: caption ``caption_index`` of the file, sample ``sample``, in ``row``
    (an ablation row's name, or None outside ``--ablation``); with ``reference`` (``--images``)
    ``caption_index`` counts the images and ``caption`` is the image's, maybe ""."""

    caption_index: int
    caption: str
    sample: int
    row: str | None = None
    reference: ReferenceImage | None = None

    def folder(self, root: str | os.PathLike, captions: int) -> Path:
        """``root/[row/]<index>-<slug>/<sample>``; the index is zero-padded to the width of
        ``captions - 1`` (at least 3 digits), so folders sort in caption order; the slug is
        the caption's, or the image file's name's for a reference image."""
        name = entry_name(
            self.caption_index,
            self.caption if self.reference is None else self.reference.name,
            captions,
        )
        parts = [] if self.row is None else [self.row]
        return Path(root).joinpath(*parts, name, str(self.sample))


def work_units(
    captions: list[str],
    per_caption: int,
    rows: list[str | None] | None = None,
    references: list[ReferenceImage] | None = None,
) -> list[Unit]:
    """Every unit in a fixed order: rows, then captions (or images), then samples.

    Args:
        references: one per caption (``--images``; their captions), or None.
    """
    if per_caption < 1:
        raise ValueError(f"--per-caption must be at least 1, got {per_caption}")
    if references is not None and len(references) != len(captions):
        raise ValueError(f"{len(references)} reference images for {len(captions)} captions")
    return [
        Unit(index, caption, sample, row, None if references is None else references[index])
        for row in (rows or [None])
        for index, caption in enumerate(captions)
        for sample in range(per_caption)
    ]


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` -> (K, N) with 0 <= K < N; ``ValueError`` with the accepted form otherwise."""
    index, sep, count = text.partition("/")
    try:
        k, n = int(index), int(count)
    except ValueError:
        k = n = -1
    if not sep or n < 1 or not 0 <= k < n:
        raise ValueError(
            f"--shard {text!r}: expected K/N with N >= 1 and 0 <= K < N (0-based: the first "
            "of 4 shards is 0/4)"
        )
    return k, n


def shard(units: list[Unit], index: int, count: int) -> list[Unit]:
    """Units ``index``, ``index + count``, ... : shards 0..count-1 partition ``units``."""
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard {index} of {count} does not exist")
    return units[index::count]


def row_configs(
    base: Config, ablation: bool, prior: str | None
) -> list[tuple[AblationRow | None, Config]]:
    """(row, config) per row to run: just ``(None, base with the prior)`` outside the ablation.

    Ablation rows get their switches; every row but the prior's runs without a prior, the
    prior's row only when a prior checkpoint is given (it is skipped with a message if not).
    """
    if not ablation:
        return [(None, base.replace(prior_checkpoint=prior))]
    rows = []
    for row in ABLATION_ROWS:
        if row.prior and not prior:
            log.warning(
                "ablation row %r skipped: it needs a diffusion prior (--prior NAME|FILE)",
                row.name,
            )
            continue
        config = base.replace(**row.switches, prior_checkpoint=prior if row.prior else None)
        rows.append((row, config))
    return rows


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def run_unit(
    unit: Unit,
    folder: Path,
    config: Config,
    guidance: Any,
    *,
    preview: bool = True,
    show_progress: bool = False,
) -> bool:
    """Make one shape in ``folder`` unless it is finished; True if it was made, False if
    skipped. Raises whatever the generation raises (the caller records it)."""
    if (folder / MARKER).is_file() and _read_json(folder / MARKER) is not None:
        return False
    from ..optim.loop import NumericalError, OutOfMemory, generate
    from ..optim.preview import orbit_cameras, render_result

    folder.mkdir(parents=True, exist_ok=True)
    inputs = {
        "caption": unit.caption,
        "caption_index": unit.caption_index,
        "sample": unit.sample,
        "row": unit.row,
        "seed": config.seed,
        "config": config.to_dict(),
    }
    if unit.reference is not None:
        inputs["reference"] = unit.reference.record()
    changed = _read_json(folder / UNIT_FILE) != json.loads(json.dumps(inputs))
    if unit.reference is not None and (changed or not (folder / REFERENCE_FILE).is_file()):
        write_png(folder / REFERENCE_FILE, unit.reference.image)  # before unit.json names it
    if changed:
        # Another config made that checkpoint (or none did): it must not seed this run.
        (folder / CHECKPOINT).unlink(missing_ok=True)
        write_json(folder / UNIT_FILE, inputs)
    elif (folder / CHECKPOINT).exists():
        log.info("%s: continuing from its checkpoint", folder)

    if unit.reference is None:
        scene = build_scene(unit.caption, [], [])
    else:
        from ..scene import Scene, template_sphere

        scene = Scene([template_sphere()], unit.caption, images=[unit.reference.target()])
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=config.iterations, desc="iterations", unit="it", leave=False)

    def on_progress(progress) -> None:
        if bar is not None:
            bar.n = progress.iteration
            bar.set_postfix(loss=f"{progress.loss:.4f}")
            bar.refresh()

    start = time.perf_counter()
    try:
        result = generate(
            scene,
            config,
            guidance=guidance,
            on_progress=on_progress,
            checkpoint_dir=folder,
            resume=True,
        )
    except NumericalError as error:
        raise RuntimeError(f"the optimization diverged: {error}") from error
    except OutOfMemory as error:
        raise RuntimeError(str(error)) from error
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - start

    write_objects(folder, result.objects)
    centre, radius = scene.bounding_sphere()
    if preview:
        images = render_result(scene, result.objects, orbit_cameras(centre, radius, PREVIEW_VIEWS))
        write_preview_grid(folder / "preview.png", images.numpy(), columns=4)
    (folder / CHECKPOINT).unlink(missing_ok=True)
    (folder / ERROR_FILE).unlink(missing_ok=True)
    write_json(
        folder / MARKER,
        {
            **inputs,
            "objects": [obj.name for obj in result.objects],
            # The frame the training cameras orbited (scene centre and radius): the
            # held-out view of `score` uses the same one.
            "centre": [float(x) for x in centre],
            "radius": float(radius),
            "iterations": result.iterations,
            "final_loss": result.losses[-1] if result.losses else None,
            "time_s": round(seconds, 3),
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "host": socket.gethostname(),
        },
    )
    return True


def _record_failure(folder: Path, error: BaseException) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_json(
            folder / ERROR_FILE,
            {
                "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exception(error),
                "time": datetime.now(UTC).isoformat(timespec="seconds"),
            },
        )
    except OSError as write_error:  # the failure itself is already logged
        log.error("could not record the failure in %s: %s", folder, write_error)


def _write_captions(root: Path, captions: list[str], *, images: bool = False) -> None:
    """``DIR/captions.txt``: the candidate set ``score`` ranks against. A folder run with
    another caption list, or (``images`` False) with reference images, is refused, so that
    shapes of two lists never mix."""
    text = "\n".join(captions) + "\n"
    path = root / CAPTIONS_FILE
    if not images and (root / REFERENCES_FILE).is_file():
        raise ValueError(
            f"{root} holds a reference-image run ({root / REFERENCES_FILE}); use another "
            "--out folder"
        )
    if path.is_file():
        if path.read_text(encoding="utf-8") != text:
            raise ValueError(
                f"{root} was run with other captions ({path}); use another --out folder"
            )
        return
    root.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "run",
        help="generate the shapes of a caption file or of reference images (resumable, shardable)",
        description="Generate --per-caption shapes for every caption (default: the paper's 153 "
        "COCO captions), or for every reference image (--images), each in its own folder "
        "under --out; finished shapes are skipped.",
    )
    parser.add_argument("--captions", type=Path, help="caption file, one a line")
    parser.add_argument(
        "--images",
        action="append",
        metavar="DIR|LIST.txt|PATH[:WEIGHT]",
        help="generate from reference images instead of captions, one unit per image "
        "(repeatable): a folder (its image files, by name), a list file (a line "
        "PATH[:WEIGHT], optionally a tab and a caption: the prompt beside the image) or one "
        "image file",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--per-caption",
        type=int,
        default=2,
        help="shapes per caption (or image), seeds seed+0.. (2)",
    )
    parser.add_argument(
        "--shard",
        default="0/1",
        metavar="K/N",
        help="run only shard K of N, 0-based (e.g. $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT "
        "with --array=0-(N-1), or $JOB_COMPLETION_INDEX/N)",
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="the rows of the paper's Table 2, each into OUT/<row>/ (the prior row needs --prior)",
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument(
        "--clip",
        action="append",
        default=[],
        metavar="MODEL[:TAG]",
        help="generation model(s), open_clip name and tag (default ViT-B-32:openai)",
    )
    for name in INT_OPTIONS:
        parser.add_argument("--" + name.replace("_", "-"), type=int)
    parser.add_argument("--device", help="auto (default), cpu, cuda or mps")
    add_prior_options(parser)
    for flag, switch in ABLATION_FLAGS.items():
        parser.add_argument(
            "--" + flag.replace("_", "-"),
            action="store_true",
            help="switch off " + switch.replace("_", " ") + " (not with --ablation)",
        )
    parser.add_argument("--no-preview", action="store_true", help="write no preview.png")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """The ``run`` command; exit code 0, 1 if any unit failed, 2 for bad input."""
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from ..guidance import ClipGuidance, ModelSpec, OfflineError
    from ..optim.loop import pick_device

    if args.ablation and any(getattr(args, flag) for flag in ABLATION_FLAGS):
        raise ValueError("--ablation sets the switches itself: drop the --no-... options")
    index, count = parse_shard(args.shard)
    references: list[ReferenceImage] | None = None
    if getattr(args, "images", None):
        if args.captions is not None:
            raise ValueError(
                "--captions and --images do not go together: caption the images in an "
                "--images list file (PATH, a tab, the caption)"
            )
        references = read_references(args.images)
        captions = [ref.caption for ref in references]
    else:
        captions = read_captions(args.captions)
    base = config_from_args(args)
    # The preset's prior (the paper preset's published one) unless --prior or --no-prior say
    # otherwise; the rows decide where it goes.
    prior = base.prior_checkpoint
    rows = row_configs(base, args.ablation, prior)
    if args.ablation and not prior:
        log.warning(
            "without --prior the ablation has %d of its %d rows", len(rows), len(ABLATION_ROWS)
        )
    configs = {None if row is None else row.name: config for row, config in rows}
    units = work_units(captions, args.per_caption, list(configs), references)
    mine = shard(units, index, count)
    if references is None:
        _write_captions(args.out, captions)
    else:
        write_references(args.out, references)
        if any(ref.caption for ref in references):
            _write_captions(args.out, [ref.caption for ref in references if ref.caption],
                            images=True)  # fmt: skip
    log.info(
        "%d units (%d %s x %d samples x %d rows); shard %d/%d has %d",
        len(units),
        len(captions),
        "captions" if references is None else "images",
        args.per_caption,
        len(configs),
        index,
        count,
        len(mine),
    )
    todo = [u for u in mine if not (u.folder(args.out, len(captions)) / MARKER).is_file()]
    if not todo:
        log.info("nothing to do: every unit of this shard is finished")
        return 0

    try:
        guidance = ClipGuidance(
            [ModelSpec(name, tag) for name, tag in base.clip_models],
            device=pick_device(base.device),
        )
    except OfflineError as error:
        log.error("error: %s", error)
        return 2

    made = skipped = 0
    failed: list[Path] = []
    with logging_redirect_tqdm(), tqdm(mine, desc="shapes", unit="shape") as bar:
        for unit in bar:
            folder = unit.folder(args.out, len(captions))
            what = unit.caption or (unit.reference.name if unit.reference else "")
            bar.set_postfix_str(f"{unit.row + ' ' if unit.row else ''}{what[:30]}")
            config = configs[unit.row].replace(seed=base.seed + unit.sample)
            try:
                if run_unit(
                    unit,
                    folder,
                    config,
                    guidance,
                    preview=not args.no_preview,
                    show_progress=bar.disable is False,
                ):
                    made += 1
                    log.info("finished %s", folder)
                else:
                    skipped += 1
            except KeyboardInterrupt:
                raise
            except Exception as error:  # one shape failing must not stop the others
                log.error("failed %s: %s: %s", folder, type(error).__name__, error)
                _record_failure(folder, error)
                failed.append(folder)
    log.info("%d made, %d already finished, %d failed", made, skipped, len(failed))
    for folder in failed:
        log.error("failed: %s (see %s)", folder, folder / ERROR_FILE)
    return 1 if failed else 0
