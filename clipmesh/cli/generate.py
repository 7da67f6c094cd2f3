"""``python -m clipmesh generate``: a prompt or reference images (and optional meshes and
negatives) in, OBJ + MTL + PNG and a .glb per object out.

The .glb is always written, beside the object's OBJ (``{name}.glb``): the output is a folder
of per-object files already, and the .glb is the one of them a game engine loads as it is
(tangents for the normal map, the alpha mode, the maps embedded), for the cost of a second
copy of the maps. ``--alpha`` picks how both draw the alpha (``clipmesh/io/alpha.py``); with
``--resume`` it writes a finished result again, drawn the new way.

The run's inputs are written to ``DIR/run.json`` first, so ``--resume DIR`` can rebuild the
same scene and continue from ``DIR/checkpoint.pt``.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from pathlib import Path

from ..geometry import triangulate_loops
from ..io import read_obj
from ..io.alpha import ALPHA_OPTIONS
from ..io.export import write_json, write_objects, write_preview_grid
from ..io.images import image_target
from ..optim.config import PRESETS, Config, parse_clip_spec, preset
from ..scene import TRAINABLE, Scene, SceneObject, template_sphere
from ..targets import Target, parse_weighted
from ..weights.names import PUBLISHED_PRIORS
from .guidance_options import SCHEDULE_FIELDS, add_guidance_options
from .ranges import RANGE_OPTIONS, add_range_options

log = logging.getLogger("clipmesh")

RUN_FILE = "run.json"
#: Config fields that the command line can override directly.
INT_OPTIONS = (
    "iterations",
    "batch",
    "render_res",
    "texture_res",
    "level",
    "seed",
    "checkpoint_every",
)
#: The ablation switches (the paper's Table 2): flag -> the Config field it turns off.
ABLATION_FLAGS = {
    "no_limit": "limit_surface",
    "no_backgrounds": "backgrounds",
    "no_reposition": "reposition",
    "no_high_res": "high_res",
}


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "generate",
        help="optimize meshes and maps toward a prompt",
        description="Optimize the template sphere (or the given meshes) and their texture and "
        "normal maps until their renders match the prompt under CLIP, then write OBJ + MTL + "
        "PNG maps and a .glb per object, the config as JSON and a preview grid.",
    )
    parser.add_argument("--prompt", help="what to make, e.g. 'a red chair'")
    parser.add_argument(
        "--image",
        action="append",
        default=[],
        metavar="PATH[:WEIGHT]",
        help="a reference image the result should look like (repeatable; with or without "
        "--prompt; WEIGHT beside the prompt's 1, default 1)",
    )
    parser.add_argument(
        "--negative",
        action="append",
        default=[],
        metavar="TEXT[:WEIGHT]",
        help="what the result should not look like, e.g. 'blurry' (repeatable; default weight 1)",
    )
    parser.add_argument(
        "--negative-image",
        action="append",
        default=[],
        metavar="PATH[:WEIGHT]",
        help="an image the result should not look like (repeatable)",
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="standard")
    parser.add_argument(
        "--mesh",
        type=Path,
        action="append",
        default=[],
        help="an .obj to optimize (repeatable; default: the template sphere)",
    )
    parser.add_argument(
        "--paint",
        type=Path,
        action="append",
        default=[],
        help="an .obj whose texture and normal map are made from the prompt, its vertices, "
        "faces and UVs kept (repeatable)",
    )
    parser.add_argument(
        "--frozen",
        type=Path,
        action="append",
        default=[],
        help="an .obj kept as it is, as context (repeatable)",
    )
    parser.add_argument("--out", type=Path, help="output folder")
    parser.add_argument(
        "--resume",
        type=Path,
        metavar="DIR",
        help="continue the run in DIR from its last checkpoint",
    )
    parser.add_argument(
        "--clip",
        action="append",
        default=[],
        metavar="MODEL[:TAG]",
        help="open_clip model and pretrained tag or weights file (repeatable: "
        "an ensemble); default ViT-B-32:openai",
    )
    for name in INT_OPTIONS:
        parser.add_argument("--" + name.replace("_", "-"), type=int)
    add_range_options(parser)
    parser.add_argument("--device", help="auto (default), cpu, cuda or mps")
    parser.add_argument(
        "--alpha",
        choices=ALPHA_OPTIONS,
        help="how the exported alpha is drawn: auto (default: opaque, or a mask at 0.5 where "
        "the albedo has transparency) or blend (blended, as optimized)",
    )
    parser.add_argument(
        "--offline",
        action="store_true",
        help="never download weights: only cached and local ones (sets HF_HUB_OFFLINE=1)",
    )
    add_prior_options(parser)
    add_guidance_options(parser)
    for flag in ABLATION_FLAGS:
        parser.add_argument(
            "--" + flag.replace("_", "-"),
            action="store_true",
            help="ablation: switch off " + ABLATION_FLAGS[flag].replace("_", " "),
        )
    parser.set_defaults(run=run)


def add_prior_options(parser: argparse.ArgumentParser) -> None:
    """The diffusion prior's options (``--prior``, ``--no-prior``, ``--prior-model``,
    ``--prior-steps``) as ``config_from_args`` reads them: ``generate`` and ``eval run``."""
    prior = parser.add_mutually_exclusive_group()
    prior.add_argument(
        "--prior",
        metavar="NAME|FILE",
        dest="prior_checkpoint",
        help="the diffusion prior (adds the paper's prior loss): a published prior's name "
        f"({', '.join(sorted(PUBLISHED_PRIORS))}: the reference's ViT-B/32 prior, fetched into "
        "the Hugging Face cache; the paper preset's default) or a checkpoint file",
    )
    prior.add_argument(
        "--no-prior",
        action="store_true",
        help="run without the diffusion prior (the paper preset has it on)",
    )
    parser.add_argument(
        "--prior-model", help="the CLIP model the prior was trained for (default ViT-B-32)"
    )
    parser.add_argument(
        "--prior-steps",
        type=int,
        help="DDIM steps for the prior's sampling (default: full sampling)",
    )


#: The guidance options ``config_from_args`` copies into the config as they are.
GUIDANCE_FIELDS = ("guidance", "guidance_scale", *SCHEDULE_FIELDS)


def config_from_args(args: argparse.Namespace) -> Config:
    overrides = {}
    names = (*INT_OPTIONS, *(field for _, field, _, _ in RANGE_OPTIONS), "device")
    for name in (*names, "prior_checkpoint", "prior_model", "prior_steps", *GUIDANCE_FIELDS):
        # Fronts that share these arguments need not offer every one (eval run: no framing).
        if getattr(args, name, None) is not None:
            overrides[name] = getattr(args, name)
    prior = overrides.get("prior_checkpoint")
    if prior and prior not in PUBLISHED_PRIORS:  # a file: found wherever the run goes on
        overrides["prior_checkpoint"] = str(Path(prior).resolve())
    if getattr(args, "no_prior", False):
        overrides["prior_checkpoint"] = None
    model = getattr(args, "diffusion_model", None)
    if model is not None:
        # A folder is found wherever the run goes on; a name or hub id stays as it is.
        folder = Path(model).expanduser()
        overrides["diffusion_model"] = str(folder.resolve()) if folder.is_dir() else model
    if getattr(args, "no_view_prompts", False):
        overrides["view_prompts"] = False
    if args.clip:
        models = []
        for spec in args.clip:
            models.append(parse_clip_spec(spec))
        overrides["clip_models"] = tuple(models)
    for flag, switch in ABLATION_FLAGS.items():
        if getattr(args, flag):
            overrides[switch] = False
    return preset(args.preset, **overrides)


#: What trains on the command line's meshes: --mesh, --paint, --frozen.
OPTIMIZED, PAINTED, FROZEN = TRAINABLE, frozenset({"texture", "normal_map"}), frozenset()


def _load_object(path: Path, trainable: frozenset[str]) -> SceneObject:
    mesh = read_obj(path)
    tris = triangulate_loops(mesh.loop_vertices, mesh.loop_totals, mesh.vertices)
    uv_faces = None if mesh.loop_uvs is None else mesh.loop_uvs[tris.corners]
    return SceneObject(
        path.stem,
        mesh.vertices,
        tris.faces,
        mesh.uvs,
        uv_faces,
        trainable=trainable,
    )


def build_scene(
    prompt: str,
    meshes: list[Path],
    frozen: list[Path],
    images: Sequence[Target] = (),
    negatives: Sequence[Target] = (),
    painted: Sequence[Path] = (),
) -> Scene:
    """The scene of a command line: the meshes (or, with neither meshes nor painted ones, the
    template sphere), the painted meshes (maps only) and frozen context, scored against the
    prompt, the reference images and the negatives."""
    objects = [_load_object(p, OPTIMIZED) for p in meshes]
    objects += [_load_object(p, PAINTED) for p in painted]
    objects = objects or [template_sphere()]
    objects += [_load_object(p, FROZEN) for p in frozen]
    names = [o.name for o in objects]
    for i, obj in enumerate(objects):  # file stems may repeat: make names unique
        if names.count(obj.name) > 1:
            obj.name = f"{obj.name}_{i}"
    return Scene(objects, prompt, list(images), list(negatives))


def target_specs(args: argparse.Namespace) -> dict[str, list[str]]:
    """The --image, --negative and --negative-image arguments as ``run.json`` keeps them:
    absolute paths, every weight written out (so that ``VALUE:WEIGHT`` reads back the same
    even for a file or a text that ends in a colon and a number).

    Raises:
        ValueError: for a weight that is not a finite number above 0.
    """

    def spec(value: str, what: str, path: bool) -> str:
        value, weight = parse_weighted(value, what)
        return f"{Path(value).resolve() if path else value}:{weight!r}"

    return {
        "images": [spec(v, "--image", True) for v in args.image],
        "negatives": [spec(v, "--negative", False) for v in args.negative],
        "negative_images": [spec(v, "--negative-image", True) for v in args.negative_image],
    }


def read_targets(specs: dict[str, list[str]]) -> tuple[list[Target], list[Target]]:
    """(images, negatives) of ``target_specs``; the image files are read here.

    Raises:
        FileNotFoundError, ValueError: for a missing or unreadable image, or a bad weight.
    """
    images = [image_target(s) for s in specs.get("images", [])]
    negatives = []
    for text_spec in specs.get("negatives", []):
        text, weight = parse_weighted(text_spec, "--negative")
        negatives.append(Target(text=text, weight=weight))
    negatives += [image_target(s) for s in specs.get("negative_images", [])]
    return images, negatives


def run(args: argparse.Namespace) -> int:
    if args.offline:
        # What the headless script's --offline sets for the worker. The environment, before
        # the engine is imported: the guidance reads it whenever it resolves weights, and
        # huggingface_hub (imported with the guidance, below) once, at its import.
        os.environ["HF_HUB_OFFLINE"] = "1"
    from tqdm import tqdm

    from ..guidance import OfflineError
    from ..optim.loop import NumericalError, OutOfMemory, generate
    from ..optim.preview import orbit_cameras, render_result

    if args.resume:
        out = args.resume
        saved = _read_run(out)
        prompt, meshes, frozen = saved["prompt"], saved["meshes"], saved["frozen"]
        painted = saved.get("painted", [])
        config = Config.from_dict(saved["config"])
        # Run files written before --alpha or --image existed: the defaults.
        alpha = args.alpha or saved.get("alpha", "auto")
    else:
        if not (args.prompt or args.image) or not args.out:
            log.error("error: --prompt (or --image) and --out are needed (or --resume DIR)")
            return 2
        out, prompt = args.out, args.prompt or ""
        meshes = [str(p.resolve()) for p in args.mesh]
        painted = [str(p.resolve()) for p in args.paint]
        frozen = [str(p.resolve()) for p in args.frozen]
        config = config_from_args(args)
        alpha = args.alpha or "auto"
    try:
        # Read before anything is written: a bad image or weight leaves no folder behind.
        specs = saved.get("targets", {}) if args.resume else target_specs(args)
        images, negatives = read_targets(specs)
    except (ValueError, FileNotFoundError) as error:  # or a resumed run's image moved away
        log.error("error: %s", error)
        return 2
    if not args.resume:
        out.mkdir(parents=True, exist_ok=True)
        write_json(
            out / RUN_FILE,
            {
                "prompt": prompt,
                "meshes": meshes,
                "painted": painted,
                "frozen": frozen,
                "targets": specs,
                "config": config.to_dict(),
                "alpha": alpha,
            },
        )
    scene = build_scene(
        prompt,
        [Path(p) for p in meshes],
        [Path(p) for p in frozen],
        images,
        negatives,
        painted=[Path(p) for p in painted],
    )
    write_json(out / "config.json", {"prompt": prompt, "targets": specs, **config.to_dict()})

    bars = []  # made on the first report, so that nothing shows before the models load

    def on_progress(progress) -> None:
        if not bars:
            bars.append(
                tqdm(
                    total=config.iterations,
                    desc="generating",
                    unit="it",
                    dynamic_ncols=True,
                    initial=progress.iteration,
                )
            )
        bar = bars[0]
        bar.n = progress.iteration
        bar.set_postfix(loss=f"{progress.loss:.4f}")
        bar.refresh()

    failed = None
    try:
        result = generate(
            scene, config, on_progress=on_progress, checkpoint_dir=out, resume=bool(args.resume)
        )
    except OfflineError as error:
        log.error(
            "error: %s\nOn the command line, a local weights file is --clip NAME:/path/to/file "
            "(CLIP), --prior /path/to/file (the diffusion prior) or --diffusion /path/to/folder "
            "(score distillation).",
            error,
        )
        return 2
    except (NumericalError, OutOfMemory) as error:
        failed, result = error, error.result
    finally:
        for bar in bars:
            bar.close()

    write_objects(out, result.objects, alpha=alpha, glb=True)
    centre, radius = scene.bounding_sphere()
    images = render_result(scene, result.objects, orbit_cameras(centre, radius, 8))
    write_preview_grid(out / "preview.png", images.numpy(), columns=4)
    log.info(
        "%d iterations, final loss %.4f; wrote %s",
        result.iterations,
        result.losses[-1] if result.losses else float("nan"),
        out,
    )
    if failed is not None:
        log.error("error: %s", failed)
        return 3
    return 0


def _read_run(folder: Path) -> dict:
    import json

    path = folder / RUN_FILE
    if not path.exists():
        raise ValueError(f"{folder} holds no run to resume ({RUN_FILE} is missing)")
    return json.loads(path.read_text(encoding="utf-8"))
