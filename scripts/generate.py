"""Generate headless: the N-panel's run from a command line, for batch work.

    blender --background scene.blend --python scripts/generate.py -- \\
        --prompt "a wooden chair" --objects Chair --frozen Floor --out result.blend \\
        [--preset draft] [--distance 5 12] [--fov 30 90] [--glb result.glb] [--preview result.png]
        [--alpha auto|blend] [--image ref.png[:WEIGHT]] [--negative "blurry"[:WEIGHT]]
        [--negative-image bad.png[:WEIGHT]]

or the same with plain Python and the bpy module (``--scene`` opens the .blend)::

    python scripts/generate.py --scene scene.blend --prompt "a wooden chair" --out result.blend

Without ``--objects`` the paper's template sphere is added at the origin and optimized; without
a .blend, the scene starts empty. The scene's prompt, reference images and negatives are the
command line's (``--prompt`` may be left out when an ``--image`` is given; ``--image``,
``--negative`` and ``--negative-image`` repeat, each with an optional ``:WEIGHT``); the objects'
own come from the .blend. The run is the same session the panel drives
(``clipmesh_addon.session``), pumped in a loop since timers do not fire in background mode.
Exit codes: 0 done (or stopped), 1 the run failed, 2 bad arguments or objects.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

import bpy

# Blender's --python runs this file without putting its folder on sys.path (plain Python does):
# the extension loader sits beside it.
_SCRIPTS = str(Path(__file__).resolve().parent)
if _SCRIPTS not in sys.path:
    sys.path.insert(0, _SCRIPTS)

import extension_loader  # noqa: E402

PACKAGE = "clipmesh_headless"


def parse_args(argv: list[str], presets) -> argparse.Namespace:
    """The script's arguments; ``presets`` are the engine's (``--preset`` takes their names)."""
    parser = argparse.ArgumentParser(
        prog="generate.py", description="Generate textured meshes from a prompt, headless."
    )
    parser.add_argument("--prompt", help="what to make (optional with an --image)")
    parse_weighted = _engine_module("targets").parse_weighted

    def weighted(what: str):
        def parse(spec: str) -> tuple[str, float]:
            try:
                return parse_weighted(spec, what)
            except ValueError as error:
                raise argparse.ArgumentTypeError(str(error)) from None

        return parse

    guidance = (
        ("--image", "PATH[:WEIGHT]", "image", "a reference image to pull toward (repeatable)"),
        ("--negative", "TEXT[:WEIGHT]", "negative", "a text to push away from (repeatable)"),
        ("--negative-image", "PATH[:WEIGHT]", "image", "an image to push away from (repeatable)"),
    )
    for flag, metavar, what, help_text in guidance:
        help_text += "; WEIGHT (default 1) beside the prompt's 1"
        parser.add_argument(
            flag, action="append", default=[], type=weighted(what), metavar=metavar, help=help_text
        )
    parser.add_argument("--scene", type=Path, help="a .blend to open first (plain Python)")
    parser.add_argument("--objects", nargs="*", default=[], help="objects to optimize")
    parser.add_argument(
        "--paint",
        nargs="*",
        default=[],
        help="objects whose texture and normal map are made, their mesh kept as it is",
    )
    parser.add_argument("--frozen", nargs="*", default=[], help="objects that give context")
    parser.add_argument("--out", type=Path, required=True, help="the .blend to write")
    parser.add_argument("--glb", type=Path, help="also export the optimized objects as .glb")
    parser.add_argument("--preview", type=Path, help="also render a preview .png (Cycles)")
    parser.add_argument(
        "--alpha",
        choices=_engine_module("io.alpha").ALPHA_OPTIONS,
        help="how the result's alpha is drawn: auto (default: opaque, or alpha clip at 0.5 "
        "where the map has transparency) or blend (blended transparency, as optimized)",
    )
    parser.add_argument("--preset", choices=sorted(presets), default="draft")
    for name in ("iterations", "batch", "render_res", "texture_res", "seed", "update_every"):
        parser.add_argument("--" + name.replace("_", "-"), dest=name, type=int)
    # The engine's own range options (stdlib only): the same checks as its command line.
    _engine_module("cli.ranges").add_range_options(parser)
    parser.add_argument("--clip", help="CLIP model as NAME[:TAG], e.g. ViT-B-32:openai")
    parser.add_argument("--device", choices=("auto", "cuda", "mps", "cpu"))
    prior = parser.add_mutually_exclusive_group()
    prior.add_argument(
        "--prior",
        metavar="NAME|FILE",
        help="the diffusion prior: 'paper' (the published prior, fetched into the model cache; "
        "the paper preset's default) or a checkpoint file",
    )
    prior.add_argument(
        "--no-prior", action="store_true", help="without the diffusion prior (whatever the preset)"
    )
    # The engine's guidance options (stdlib only): method, model, scale.
    _engine_module("cli.guidance_options").add_guidance_options(parser, schedule=False)
    parser.add_argument("--python", help="the worker's Python (default: the preferences')")
    parser.add_argument("--offline", action="store_true", help="never download weights")
    parser.add_argument("--cache-dir", help="where model weights are cached")
    parser.add_argument(
        "--worker-timeout",
        type=float,
        help="seconds without a sign of life or of progress after which the worker counts as "
        "hung and is ended (default: the preferences', 60)",
    )
    # Blender passes the script's own arguments after "--"; plain Python passes them directly.
    args = parser.parse_args(argv[argv.index("--") + 1 :] if "--" in argv else argv[1:])
    if not (args.prompt or "").strip() and not args.image:
        parser.error("give a --prompt, an --image, or both")
    return args


def _enabled_extension():
    """The CLIP-Mesh extension registered in this Blender (the enabled one), or None: the copy
    whose settings class is registered, among any copies imported."""
    suffix = ".clipmesh_addon.properties"
    for name, module in list(sys.modules.items()):
        settings = getattr(module, "CLIPMESH_PG_settings", None) if name.endswith(suffix) else None
        if settings is not None and settings.is_registered:
            return sys.modules[name.removesuffix(suffix)]
    return None


def import_extension():
    """This folder's copy of the extension, imported once and not registered (its Blender side
    and the engine's pure-Python config: no torch)."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    # The folder this script sits in: scripts/ of the repository or of an installed copy.
    return extension_loader.load_extension(extension_loader.ROOT, PACKAGE)


def engine_presets() -> dict:
    """The engine's presets (``clipmesh.optim.config.PRESETS``) of the extension the run will
    use: the enabled one, else this folder's copy."""
    return _engine_module("optim.config").PRESETS


def _engine_module(name: str):
    """A pure-Python module of the engine (``clipmesh.<name>``) in the extension the run will
    use: the enabled one, else this folder's copy."""
    extension = _enabled_extension() or import_extension()
    return importlib.import_module(f"{extension.__name__}.clipmesh.{name}")


def load_extension():
    """(the extension, whether this script registered it): the enabled CLIP-Mesh extension,
    or this folder's copy, registered."""
    enabled = _enabled_extension()
    if enabled is not None:
        return enabled, False
    module = import_extension()
    module.register()
    return module, True


def configure(settings, args: argparse.Namespace, config) -> None:
    """Copy the arguments onto the scene's settings (what the panel would show); the images
    and negatives are ``set_guidance``'s."""
    settings.prompt = args.prompt or ""
    settings.preset = args.preset  # fills in the schedule, cameras and model
    for name in ("iterations", "batch", "render_res", "texture_res", "seed", "update_every"):
        if getattr(args, name) is not None:
            setattr(settings, name, getattr(args, name))
    if args.distance is not None:
        settings.camera_distance = args.distance
    if args.fov_deg is not None:
        settings.camera_fov = args.fov_deg
    if args.clip:
        name, tag = config.parse_clip_spec(args.clip)
        settings.clip_model, settings.clip_tag = name, tag or ""
    if args.device:
        settings.device = args.device
    if args.alpha:
        settings.alpha = args.alpha.upper()
    if args.prior:
        settings.use_prior = True
        # An empty field is the published prior (what the panel sends as its name).
        published = args.prior == config.PRESETS["paper"]["prior_checkpoint"]
        settings.prior_checkpoint = "" if published else str(Path(args.prior).resolve())
    if args.no_prior:
        settings.use_prior = False
    if args.guidance:
        settings.guidance = args.guidance
    if args.diffusion_model:
        folder = Path(args.diffusion_model).expanduser()
        settings.diffusion_model = (
            str(folder.resolve()) if folder.is_dir() else args.diffusion_model
        )
    if args.guidance_scale is not None:
        settings.guidance_scale = args.guidance_scale


def load_image(path: str, flag: str):
    """The image datablock of the file at ``path`` (an image already loaded from it is reused).

    Raises:
        ValueError: naming the flag and the file, when it is missing or no image Blender reads.
    """
    file = Path(path).expanduser()
    if not file.is_file():
        raise ValueError(f"{flag} {path!r}: no such file")
    try:
        image = bpy.data.images.load(str(file.resolve()), check_existing=True)
    except RuntimeError as error:
        raise ValueError(f"{flag} {path!r}: cannot be read ({error})") from None
    if len(image.pixels) == 0:  # loaded lazily: a file of another kind has no pixels
        bpy.data.images.remove(image)
        raise ValueError(f"{flag} {path!r}: not an image Blender can read")
    return image


def set_guidance(settings, args: argparse.Namespace) -> None:
    """The command line's reference images and negatives as the scene's rows (what the panel
    would show): --image and --negative-image, when given, in place of the .blend's image
    rows; --negative, when given, in place of its negative prompts (the first in the Negative
    Prompt field, the others as further ones). A list no flag names keeps the .blend's.
    Images load with Blender's own reader.

    Raises:
        ValueError: naming the flag, for an image file that is missing or unreadable, or a
            weight below what the panel's weight field holds.
    """
    lowest = settings.bl_rna.properties["negative_weight"].hard_min
    for flag, specs in (("--image", args.image), ("--negative", args.negative),
                        ("--negative-image", args.negative_image)):  # fmt: skip
        for value, weight in specs:
            if weight < lowest:
                raise ValueError(f"{flag} {value!r}: the weight {weight:g} is below {lowest:g}")
    images = [(load_image(p, "--image"), w, False) for p, w in args.image]
    images += [(load_image(p, "--negative-image"), w, True) for p, w in args.negative_image]
    if images:
        settings.image_targets.clear()
        for image, weight, negative in images:
            row = settings.image_targets.add()
            row.image, row.weight, row.negative = image, weight, negative
    if args.negative:
        (text, weight), *others = args.negative
        settings.negative_prompt, settings.negative_weight = text, weight
        settings.negative_prompts.clear()
        for text, weight in others:
            row = settings.negative_prompts.add()
            row.text, row.weight = text, weight


def pick_objects(args: argparse.Namespace) -> list:
    """The objects taking part, their roles set; LookupError naming any that are missing."""
    named = (*args.objects, *args.paint, *args.frozen)
    missing = [n for n in named if n not in bpy.data.objects]
    if missing:
        raise LookupError(f"no object named {', '.join(map(repr, missing))} in the scene")
    painted = [bpy.data.objects[n] for n in args.paint]
    if not args.objects and not painted:
        bpy.ops.clipmesh.add_template()
        optimized = [bpy.context.view_layer.objects.active]
        optimized[0].location = (0.0, 0.0, 0.0)
    else:
        optimized = [bpy.data.objects[n] for n in args.objects]
    frozen = [bpy.data.objects[n] for n in args.frozen]
    for obj in optimized:
        obj.clipmesh.role = "OPTIMIZE"
    for obj in painted:
        obj.clipmesh.role = "OPTIMIZE"
        obj.clipmesh.train_shape = False
        obj.clipmesh.train_texture = obj.clipmesh.train_normal = True
    for obj in frozen:
        obj.clipmesh.role = "FROZEN"
    return optimized + painted + frozen


def status_printer():
    """A callback for ``Session.run_blocking`` that prints a line per new iteration."""
    last = [None]

    def print_status(status) -> None:
        if status.state == "running" and status.iteration != last[0]:
            last[0] = status.iteration
            loss = "" if status.loss is None else f" loss {status.loss:.4f}"
            eta = "" if status.eta_s is None else f" eta {status.eta_s:.0f} s"
            print(f"iteration {status.iteration}/{status.iterations}{loss}{eta}", flush=True)

    return print_status


def export_glb(path: Path, objects: list) -> None:
    """Write the objects as binary glTF with Blender's own exporter (textures embedded).

    With MikkTSpace tangents (the frame the normal map was made in: an engine that generates
    its own may differ, and the Khronos validator warns of exactly that); the material's alpha
    mode is what the run's end set up (``result_objects.apply_alpha_mode``), which the exporter
    reads from the nodes."""
    bpy.ops.object.select_all(action="DESELECT")
    for obj in objects:
        obj.select_set(True)
    bpy.ops.export_scene.gltf(
        filepath=str(path), export_format="GLB", use_selection=True, export_tangents=True
    )


def main(argv: list[str]) -> int:
    args = parse_args(argv, engine_presets())
    if args.scene is not None:
        bpy.ops.wm.open_mainfile(filepath=str(args.scene))
    elif not bpy.data.filepath:
        # No .blend given: an empty scene, not the startup file's cube, camera and light.
        bpy.ops.wm.read_factory_settings(use_empty=True)
    extension, registered_here = load_extension()
    try:
        return run(args, extension)
    finally:
        # The bpy 4.2 module crashes at exit when an extension is left registered.
        if registered_here:
            extension.unregister()


def run(args: argparse.Namespace, extension) -> int:
    """The run itself; the exit code."""
    session_module = extension.clipmesh_addon.session
    worker_env = extension.clipmesh_addon.worker_env
    configure(bpy.context.scene.clipmesh, args, extension.clipmesh.optim.config)
    try:
        set_guidance(bpy.context.scene.clipmesh, args)
        objects = pick_objects(args)
    except (LookupError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    preferences = extension.clipmesh_addon.preferences.get_preferences(bpy.context)
    settings = worker_env.worker_settings(preferences)
    if args.python:
        settings.python = args.python
        settings.site_packages = str(worker_env.site_packages_dir(args.python))
    if args.offline:
        settings.offline = True
    if args.cache_dir:
        settings.cache_dir = args.cache_dir
    if args.worker_timeout is not None:
        settings.hang_timeout_s = args.worker_timeout
    try:
        session = session_module.Session.start(bpy.context, objects, settings)
    except session_module.SessionError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    status = session.run_blocking(status_printer())
    print(status.message, file=sys.stderr if status.state == "failed" else sys.stdout)
    optimized = [o for o in objects if o.clipmesh.role == "OPTIMIZE"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # The partial result of a failed run is saved too: it is what the user would have in the
    # viewport, and the original meshes stay restorable inside the file.
    bpy.ops.wm.save_as_mainfile(filepath=str(args.out.resolve()))
    print(f"wrote {args.out}")
    if args.glb is not None and status.state != "failed":
        args.glb.parent.mkdir(parents=True, exist_ok=True)
        export_glb(args.glb.resolve(), optimized)
        print(f"wrote {args.glb}")
    if args.preview is not None and status.state != "failed":
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        # Not imported by the extension itself: only headless runs render previews.
        preview = importlib.import_module(extension.__name__ + ".clipmesh_addon.preview_render")
        preview.render_preview(objects, args.preview)
        print(f"wrote {args.preview}")
    return 1 if status.state == "failed" else 0


if __name__ == "__main__":
    code = main(sys.argv)
    if not bpy.app.binary_path:
        # The bpy module (plain Python): the bpy 4.2 module crashes while the interpreter shuts
        # down after a glTF export (a segfault, exit code -11, after everything is written), so
        # end here, with the run's own code, once the output streams are flushed.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    # In Blender, sys.exit inside --python ends Blender with this code.
    sys.exit(code)
