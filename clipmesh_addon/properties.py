"""The settings a user edits: per scene (the run) and per object (its part in the run).

``bpy.types.Scene.clipmesh`` holds :class:`CLIPMESH_PG_settings`, ``bpy.types.Object.clipmesh``
holds :class:`CLIPMESH_PG_object`. They are saved with the .blend; the worker never sees them,
only the start message built from them (``session.start_request``).
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..clipmesh.optim.config import FIELD_RULES, PRESETS, Config
from ..clipmesh.targets import MAX_TARGETS, MAX_WEIGHT

# The engine's presets (clipmesh/optim/config.py); choosing one fills in the schedule fields,
# the camera framing and the CLIP model.
PRESET_ITEMS = [
    ("draft", "Draft", "A first look in minutes on a CPU"),
    ("standard", "Standard", "Most of the paper's quality in under half its time"),
    ("paper", "Paper", "The paper's reference run (a GPU)"),
    (
        "offline",
        "Offline Model",
        "For the shipped offline models (offline-shapes): no download, a small run on a CPU",
    ),
]
# The schedule fields the panel shows, as named in the engine's Config.
SCHEDULE_FIELDS = ("iterations", "batch", "render_res", "texture_res")
# The camera-framing fields the panel shows: setting name -> the engine Config's (min, max).
FRAMING_FIELDS = {"camera_distance": "distance", "camera_fov": "fov_deg"}
_DRAFT = {**Config().to_dict(), **PRESETS["draft"]}  # the settings' defaults


def _apply_preset(settings, _context) -> None:
    values = {**Config().to_dict(), **PRESETS[settings.preset]}
    for name in SCHEDULE_FIELDS:
        setattr(settings, name, values[name])
    for name, field in FRAMING_FIELDS.items():
        setattr(settings, name, tuple(values[field]))
    # The panel holds one model: the preset's first (the offline preset's is a shipped one).
    model, tag = values["clip_models"][0]
    settings.clip_model, settings.clip_tag = model, tag or ""
    # The prior as the preset has it (the paper preset's: the published one, by name); a file
    # the user chose stays chosen.
    settings.use_prior = values["prior_checkpoint"] is not None
    settings.prior_weight = values["prior_weight"]
    settings.guidance = values["guidance"]
    settings.diffusion_model = values["diffusion_model"]
    settings.guidance_scale = values["guidance_scale"]


# Config.guidance's values: what scores the views.
GUIDANCE_ITEMS = [
    ("clip", "CLIP", "CLIP's similarity to the prompt, images and negatives (the paper's)"),
    (
        "sds",
        "Diffusion (SDS)",
        "Score distillation from a text-to-image diffusion model (Stable Diffusion): follows "
        "text closely; text only",
    ),
    ("clip+sds", "CLIP + Diffusion", "Both terms"),
]

DEVICE_ITEMS = [
    ("auto", "Auto", "CUDA, then Apple Metal (MPS), then the CPU"),
    ("cuda", "CUDA", "An NVIDIA GPU"),
    ("mps", "MPS", "Apple Metal"),
    ("cpu", "CPU", "The processor (slow, but always there)"),
]
# How the result's alpha is drawn once a run ends (clipmesh/io/alpha.py): the material's setup,
# which Blender's glTF exporter turns into the glTF's alphaMode.
ALPHA_ITEMS = [
    (
        "AUTO",
        "Clip / Opaque",
        "Opaque where the albedo's alpha is 1 everywhere, else alpha clip at 0.5: drawn right "
        "in every real-time engine, with no sorting (glTF alphaMode OPAQUE or MASK)",
    ),
    (
        "BLEND",
        "Blend",
        "Blended transparency, as the optimizer saw it: soft edges, but the mesh's triangles "
        "sort badly in real-time engines (glTF alphaMode BLEND)",
    ),
]
ROLE_ITEMS = [
    ("OPTIMIZE", "Optimize", "Shape and maps are generated from the prompt"),
    ("FROZEN", "Frozen", "Stays as it is and gives the others context"),
]


# A target's weight: above 0 (the engine refuses 0: a target that does nothing is a row to
# remove), 1 as strong as the prompt; beyond a few, one target drowns out the rest.
def _setting(field: str, **options):
    """An IntProperty for the Config field ``field``, its maximum the engine's own bound
    (``FIELD_RULES``): the panel never offers what the worker would refuse."""
    return IntProperty(max=int(FIELD_RULES[field].high), **options)


_WEIGHT = {
    "default": 1.0,
    "min": 0.01,
    "max": MAX_WEIGHT,
    "soft_min": 0.1,
    "soft_max": 5.0,
    "step": 10,
}


class CLIPMESH_PG_image_target(bpy.types.PropertyGroup):
    """One reference image row: an image datablock, its weight, and which way it pulls."""

    image: PointerProperty(
        type=bpy.types.Image,
        name="Image",
        description="A reference image (a file, a painted or generated image, or the Render "
        "Result); a row with no image is skipped",
    )
    weight: FloatProperty(
        name="Weight",
        description="Its pull beside the prompt's 1 (or its push, when negative)",
        **_WEIGHT,
    )
    negative: BoolProperty(
        name="Negative",
        description="Push the result away from this image instead of toward it",
        default=False,
    )


class CLIPMESH_PG_text_negative(bpy.types.PropertyGroup):
    """A further negative prompt beside the Negative Prompt field (the headless script's
    repeated --negative land here)."""

    text: StringProperty(name="Negative Prompt", description="What to push away from")
    weight: FloatProperty(name="Weight", description="How strongly to push away", **_WEIGHT)


class _Guidance:
    """Reference images and negatives, shared by the scene's settings and each object's: the
    scene's score every view, an object's only the views framed on it."""

    negative_prompt: StringProperty(
        name="Negative Prompt",
        description="What the result should not look like, e.g. 'blurry, low detail' (optional)",
        default="",
    )
    negative_weight: FloatProperty(
        name="Negative Weight",
        description="How strongly to push away from the negative prompt",
        **_WEIGHT,
    )
    negative_prompts: CollectionProperty(
        type=CLIPMESH_PG_text_negative,
        name="More Negative Prompts",
        description=f"Further negative prompts (with the negative images, at most "
        f"{MAX_TARGETS} negatives)",
    )
    image_targets: CollectionProperty(
        type=CLIPMESH_PG_image_target,
        name="Reference Images",
        description=f"Images to pull toward, or away from (at most {MAX_TARGETS} of each)",
    )


class CLIPMESH_PG_settings(_Guidance, bpy.types.PropertyGroup):
    """The run: prompt, reference images and negatives, schedule, cameras, model, prior,
    device, viewport updates, and how the result's alpha is drawn."""

    prompt: StringProperty(
        name="Prompt",
        description="What to generate (may be empty when a reference image is given)",
        default="",
    )
    preset: EnumProperty(
        name="Preset",
        description="Fills in the schedule, the cameras and the CLIP model; also sets what "
        "the panel does not show",
        items=PRESET_ITEMS,
        default="draft",
        update=_apply_preset,
    )
    iterations: _setting("iterations", name="Iterations", default=300, min=1, soft_max=10000)
    batch: _setting(
        "batch", name="Views", description="Views rendered per iteration", default=4, min=1
    )
    render_res: _setting(
        "render_res", name="Render Size", description="Side of each view in pixels", default=224,
        min=32,
    )  # fmt: skip
    texture_res: _setting(
        "texture_res", name="Texture Size", description="Side of the generated maps in pixels",
        default=256, min=8,
    )  # fmt: skip
    camera_distance: FloatVectorProperty(
        name="Camera Distance",
        description="Range of the views' distances (min, max), in radii of the optimized "
        "objects' bounding sphere",
        size=2,
        default=tuple(_DRAFT["distance"]),
        min=0.01,
        soft_min=1.0,
        soft_max=20.0,
    )
    camera_fov: FloatVectorProperty(
        name="Field of View",
        description="Range of the views' vertical fields of view (min, max), in degrees",
        size=2,
        default=tuple(_DRAFT["fov_deg"]),
        min=1.0,
        max=179.0,
        soft_min=10.0,
        soft_max=120.0,
    )
    clip_model: StringProperty(
        name="CLIP Model",
        description="An open_clip model name, an hf-hub:org/repo or local-dir:/path name",
        default="ViT-B-32",
    )
    clip_tag: StringProperty(
        name="Pretrained",
        description="open_clip pretrained tag or a local weights file (empty: none needed)",
        default="openai",
    )
    use_prior: BoolProperty(
        name="Diffusion Prior",
        description="Add the diffusion prior's loss (the Paper preset has it on)",
        default=False,
    )
    prior_checkpoint: StringProperty(
        name="Prior Weights",
        description="The prior's checkpoint file; empty: the paper's published prior, fetched "
        "into the model cache like CLIP's weights (not in Offline mode)",
        subtype="FILE_PATH",
    )
    prior_weight: FloatProperty(name="Prior Weight", default=0.33, min=0.0, soft_max=2.0)
    guidance: EnumProperty(name="Guidance", items=GUIDANCE_ITEMS, default=_DRAFT["guidance"])
    diffusion_model: StringProperty(
        name="Diffusion Model",
        description="sd-1.5, sd-2.1-base, a Hugging Face Hub id of the Stable Diffusion family "
        "(fetched into the model cache, not in Offline mode) or a local diffusers folder",
        default=_DRAFT["diffusion_model"],
    )
    guidance_scale: FloatProperty(
        name="Guidance Scale",
        description="Classifier-free guidance's scale for the diffusion model (DreamFusion's: 100)",
        default=_DRAFT["guidance_scale"],
        min=0.0,
        max=FIELD_RULES["guidance_scale"].high,
        soft_max=200.0,
    )
    seed: IntProperty(name="Seed", default=0, min=0)
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto")
    update_every: IntProperty(
        name="Update Every",
        description="Iterations between viewport updates",
        default=10,
        min=1,
    )
    alpha: EnumProperty(
        name="Transparency",
        description="How the result's alpha is drawn once the run ends (and exported to glTF)",
        items=ALPHA_ITEMS,
        default="AUTO",
    )


class CLIPMESH_PG_object(_Guidance, bpy.types.PropertyGroup):
    """One object's part in a run (with its own prompt, images and negatives, scored on the
    views framed on it), and what a run left on it."""

    role: EnumProperty(name="Role", items=ROLE_ITEMS, default="OPTIMIZE")
    train_shape: BoolProperty(name="Shape", description="Optimize the vertices", default=True)
    train_texture: BoolProperty(name="Texture", description="Optimize the albedo", default=True)
    train_normal: BoolProperty(name="Normal Map", description="Optimize the normals", default=True)
    level: IntProperty(
        name="Subdivision",
        description="Limit-surface level of the rendered mesh (0: as many vertices as the input)",
        default=0,
        min=0,
        max=3,
    )
    prompt: StringProperty(
        name="Own Prompt", description="A prompt for this object alone (optional)", default=""
    )
    # Set by a run: the user's mesh before it, kept with a fake user so that it survives saving.
    original_mesh: PointerProperty(type=bpy.types.Mesh, name="Original Mesh")


# Row groups first: a CollectionProperty's type must be registered before its owner.
classes = (
    CLIPMESH_PG_image_target,
    CLIPMESH_PG_text_negative,
    CLIPMESH_PG_settings,
    CLIPMESH_PG_object,
)


def attach() -> None:
    """Give scenes and objects their settings (after the classes are registered)."""
    bpy.types.Scene.clipmesh = PointerProperty(type=CLIPMESH_PG_settings)
    bpy.types.Object.clipmesh = PointerProperty(type=CLIPMESH_PG_object)


def detach() -> None:
    del bpy.types.Object.clipmesh
    del bpy.types.Scene.clipmesh
