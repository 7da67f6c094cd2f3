"""The optimizer's settings, its presets and the switches of the paper's ablation (Table 2)."""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
from dataclasses import dataclass

from ..scene import MAX_LEVEL

__all__ = ["FIELD_RULES", "MAX_CLIP_MODELS", "PRESETS", "Config", "parse_clip_spec", "preset"]


@dataclass(frozen=True)
class Number:
    """The values of a numeric Config field: ``kind`` (int or float; never a bool) in
    [low, high], ``low`` itself excluded with ``open_low``; None too with ``optional``."""

    kind: type
    low: float
    high: float
    open_low: bool = False
    optional: bool = False

    def describe(self) -> str:
        show = (lambda x: str(int(x))) if self.kind is int else (lambda x: f"{x:g}")
        kind = "an integer" if self.kind is int else "a number"
        text = f"{kind} in {'(' if self.open_low else '['}{show(self.low)}, {show(self.high)}]"
        return text + " or None" if self.optional else text

    def check(self, name: str, value: object) -> int | float | None:
        """``value`` as ``kind`` (None where optional); ValueError naming ``name`` else."""
        if value is None and self.optional:
            return None
        typed = isinstance(value, numbers.Integral if self.kind is int else numbers.Real)
        if typed and not isinstance(value, bool) and math.isfinite(value):
            above = value > self.low if self.open_low else value >= self.low
            if above and value <= self.high:
                return self.kind(value)
        raise ValueError(f"{name} must be {self.describe()}, got {value!r}")


@dataclass(frozen=True)
class Choice:
    """A string Config field: one of ``values``, or a full match of ``pattern``; None too
    with ``optional``; at most ``max_length`` characters."""

    values: tuple[str, ...] = ()
    pattern: str | None = None
    optional: bool = False
    max_length: int = 4096

    def describe(self) -> str:
        parts = [repr(v) for v in self.values]
        if self.pattern is not None:
            parts.append(f"a match of {self.pattern!r}")
        if not parts:
            parts = [f"a string of 1 to {self.max_length} characters"]
        if self.optional:
            parts.append("None")
        return parts[0] if len(parts) == 1 else f"{', '.join(parts[:-1])} or {parts[-1]}"

    def check(self, name: str, value: object) -> str | None:
        if value is None and self.optional:
            return None
        if isinstance(value, str) and 0 < len(value) <= self.max_length:
            if not self.values and self.pattern is None:
                return value
            if value in self.values or (self.pattern and re.fullmatch(self.pattern, value)):
                return value
        raise ValueError(f"{name} must be {self.describe()}, got {value!r}")


@dataclass(frozen=True)
class Switch:
    """A bool Config field: True or False, nothing that merely reads as one."""

    def check(self, name: str, value: object) -> bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"{name} must be True or False, got {value!r}")


#: Most CLIP models one run scores with (each is a forward and backward an iteration).
MAX_CLIP_MODELS = 8


@dataclass
class Config:
    """Every number of a generation; the defaults are the paper's reference run.

    Attributes are grouped as the method is: schedule, views, maps, loss, ablation
    switches, and running (device, seed, reporting, checkpoints).
    """

    # Schedule (docs/METHOD.md): Adam, lr * 10^(-lr_decay * it), the Laplacian weight
    # decaying from laplacian_start toward laplacian_min by 10^(-laplacian_decay * it).
    iterations: int = 5000
    lr: float = 0.01
    lr_decay: float = 0.0002
    laplacian_start: float = 30.0
    laplacian_min: float = 0.6
    laplacian_decay: float = 1e-6

    # Views per iteration and how they are drawn.
    batch: int = 25
    render_res: int = 512
    layers: int = 2
    elevation_max_deg: float = 90.0
    elevation_beta: float = 5.0
    fov_deg: tuple[float, float] = (30.0, 90.0)
    distance: tuple[float, float] = (5.0, 12.0)  # in bounding-sphere radii
    # How a sampled field of view is rendered (render/camera.py): "reference", the reference
    # code's integer focal length (its objects fill less of the image: the paper's views), or
    # "exact", the sampled field of view itself.
    lens: str = "reference"
    # Repositioning: the object moves in the world by up to this fraction of distance[0]
    # along the horizontal x axis and the up axis (the reference's dist_min // 2: +-2 at 5).
    reposition_limit: float = 0.4
    untextured_until: float = 0.5  # fraction of the run with half of each batch flat grey
    texture_filter: str = "linear-mipmap-linear"  # trilinear, as the reference; or "linear"
    # The light's ambient fraction of the albedo: the reference's Lambert has none; the
    # shipped offline models were trained on renders with 0.1 (their preset keeps it).
    ambient: float = 0.0

    # Maps.
    texture_res: int = 512
    initial_alpha: float | None = None  # None: uniform random, as the reference code starts
    blur_kernel: int = 5
    blur_sigma: float = 3.0
    level: int = 0  # limit-surface level; the paper's operator is level 0

    # Loss.
    clip_models: tuple[tuple[str, str | None], ...] = (("ViT-B-32", "openai"),)
    clip_weight: float = 1.0
    # The hinge of a negative target, in cosine units (clipmesh/guidance/objective.py): a
    # view is pushed from a negative until it is this much closer to the prompt and images.
    negative_margin: float = 0.1
    # The diffusion prior's loss, active when a prior is given (prior_checkpoint, or
    # generate(prior=...)); its weight is the paper's. prior_checkpoint is a published prior's
    # name (clipmesh/weights/names.py: "paper", the reference's ViT-B/32 prior, fetched into
    # the Hugging Face cache) or a checkpoint file; None here, so a Config of its own runs
    # without a prior, while the paper preset sets "paper". prior_model is the CLIP model the
    # prior was trained for (ViT-B/32 and ViT-B-32 are one); prior_steps None samples fully
    # (the paper's 1000 steps), else DDIM.
    prior_weight: float = 0.33
    prior_checkpoint: str | None = None
    prior_model: str = "ViT-B-32"
    prior_steps: int | None = None
    prior_cond_scale: float = 1.0

    # Which guidance drives the run: "clip" (the paper's), "sds" (score distillation from a
    # text-to-image diffusion model, clipmesh/guidance/sds.py) or "clip+sds", each term at its
    # weight (clip_weight, sds_weight). diffusion_model: a published name (weights/names.py),
    # a Hugging Face Hub id of the Stable Diffusion family or a local diffusers folder. The
    # schedule is threestudio's (docs/GUIDANCE.md): t ~ U[sds_t_min, upper] of the model's
    # steps, the upper end falling from sds_t_max to sds_t_max_end over the run.
    guidance: str = "clip"
    sds_weight: float = 1.0
    diffusion_model: str = "sd-1.5"
    guidance_scale: float = 100.0
    sds_t_min: float = 0.02
    sds_t_max: float = 0.98
    sds_t_max_end: float = 0.5
    sds_weighting: str = "sds"
    view_prompts: bool = True  # ", front view", ... by each view's azimuth and elevation

    # Ablation switches (the paper's Table 2); all on for the full method.
    limit_surface: bool = True  # off: render the control mesh itself
    backgrounds: bool = True  # off: a plain white background
    # How the backgrounds are made (render/augment.py): "reference", the reference code's
    # (nearly flat grey noise, smooth checkerboards), or "contrast" (visible noise at every
    # blur, hard-edged checkerboards: what the shipped offline models were trained on).
    background_style: str = "reference"
    reposition: bool = True  # off: the object stays centred in the image
    high_res: bool = True  # off: render at the CLIP input size instead of render_res

    # Running.
    seed: int = 0
    device: str = "auto"  # auto, cpu, cuda, mps
    # Same seed, device and thread count -> bit-identical result (torch's deterministic
    # algorithms during the run, on the CPU; see README "Reproducibility"). Off: not
    # reproducible with more than one thread (and no measurably faster at the draft's size).
    deterministic: bool = True
    progress_every: int = 10  # iterations between progress callbacks (with a state snapshot)
    checkpoint_every: int = 100  # iterations between checkpoints (0: never)
    object_views: int | None = None  # views framed on each object with its own prompt

    def __post_init__(self) -> None:
        """One check per field (``FIELD_RULES``), each naming its field and what it takes;
        values come out as their declared types (a numpy integer as an int, ...)."""
        for name, rule in FIELD_RULES.items():
            setattr(self, name, rule.check(name, getattr(self, name)))
        self.fov_deg = _range("fov_deg", self.fov_deg, 0.0, 179.0)
        self.distance = _range("distance", self.distance, 0.0, 1e3)
        self.clip_models = _clip_models(self.clip_models)
        if not self.sds_t_min <= min(self.sds_t_max, self.sds_t_max_end):
            raise ValueError(
                f"sds_t_min ({self.sds_t_min:g}) must be at most sds_t_max "
                f"({self.sds_t_max:g}) and sds_t_max_end ({self.sds_t_max_end:g})"
            )

    @property
    def uses_clip(self) -> bool:
        """Whether CLIP scores the views (``guidance`` "clip" or "clip+sds")."""
        return "clip" in self.guidance.split("+")

    @property
    def uses_sds(self) -> bool:
        """Whether a diffusion model scores the views (``guidance`` "sds" or "clip+sds")."""
        return "sds" in self.guidance.split("+")

    def to_dict(self) -> dict:
        """JSON-ready copy (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Config:
        """Inverse of :meth:`to_dict`; unknown keys are an error that names them."""
        _check_known(data)
        return cls(**data)

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


#: ``paper``: the reference run exactly, its diffusion prior included (the published one,
#: fetched by name). ``standard``: a shorter run that keeps most of the quality. ``draft``: for
#: a CPU, a first look in minutes. ``offline``: sized for the shipped offline models, for
#: machines without real CLIP weights.
PRESETS: dict[str, dict] = {
    "paper": {"prior_checkpoint": "paper"},
    "standard": {
        "iterations": 2000,
        "batch": 16,
        "render_res": 384,
        "texture_res": 512,
        "level": 1,
    },
    "draft": {"iterations": 300, "batch": 4, "render_res": 224, "texture_res": 256},
    # The shipped 64-pixel offline models (docs/OFFLINE_MODEL.md): renders at their input
    # size, views closer than the paper's 5-12 radii (which would leave the object a few
    # pixels wide), a learning rate that starts higher and falls tenfold so that a few hundred
    # iterations reach what thousands do at the paper's rate, a stronger Laplacian to keep
    # those larger steps smooth, and grey views all along for the shape. The end-to-end test,
    # the quality benchmark and `make demo` run it.
    "offline": {
        "iterations": 600,
        "batch": 8,
        "render_res": 64,
        "texture_res": 64,
        "lr": 0.04,
        "lr_decay": 1.0 / 600,
        "laplacian_start": 100.0,
        "untextured_until": 1.0,
        "distance": (3.0, 6.0),
        "fov_deg": (30.0, 60.0),
        # The shipped models' views: the exact lens, image-space offsets of mean 0.22 NDC (the
        # reference's) at these closer views, the backgrounds they were trained on.
        "lens": "exact",
        "reposition_limit": 0.22,
        "background_style": "contrast",
        # The shipped models were trained on opaque objects lit with some ambient light.
        "initial_alpha": 0.85,
        "ambient": 0.1,
        "clip_models": (("offline-shapes", None),),
    },
}


#: The check of every Config field but the pairs (fov_deg, distance) and clip_models. The
#: bounds leave room far past any preset and stop what no machine could run (a 10^9 texture)
#: or no run could mean (a negative learning rate) before anything is allocated.
FIELD_RULES: dict[str, Number | Choice | Switch] = {
    "iterations": Number(int, 0, 1_000_000),
    "lr": Number(float, 0.0, 10.0),
    "lr_decay": Number(float, 0.0, 1.0),
    "laplacian_start": Number(float, 0.0, 1e6),
    "laplacian_min": Number(float, 0.0, 1e6),
    "laplacian_decay": Number(float, 0.0, 1.0),
    "batch": Number(int, 1, 256),
    "render_res": Number(int, 1, 4096),
    "layers": Number(int, 1, 8),
    "elevation_max_deg": Number(float, 0.0, 90.0),
    "elevation_beta": Number(float, 0.0, 100.0, open_low=True),
    # render.camera.LENSES and render.augment.BACKGROUND_STYLES, spelled out here: the
    # Blender side reads this module without torch.
    "lens": Choice(("reference", "exact")),
    "reposition_limit": Number(float, 0.0, 10.0),
    "untextured_until": Number(float, 0.0, 1.0),
    "texture_filter": Choice(("linear", "linear-mipmap-linear")),
    "ambient": Number(float, 0.0, 1.0),
    "texture_res": Number(int, 1, 8192),
    "initial_alpha": Number(float, 0.0, 1.0, optional=True),
    "blur_kernel": Number(int, 1, 63),
    "blur_sigma": Number(float, 0.0, 100.0, open_low=True),
    "level": Number(int, 0, MAX_LEVEL),
    "clip_weight": Number(float, 0.0, 1e3),
    "negative_margin": Number(float, 0.0, 2.0),
    "prior_weight": Number(float, 0.0, 1e3),
    # A published prior's name or a path: any string (a path is only looked for when the run
    # loads it, in the process that reads the file).
    "prior_checkpoint": Choice(optional=True),
    "prior_model": Choice(max_length=256),
    "prior_steps": Number(int, 1, 1000, optional=True),
    "prior_cond_scale": Number(float, 0.0, 100.0),
    "guidance": Choice(("clip", "sds", "clip+sds")),
    "sds_weight": Number(float, 0.0, 1e3),
    "diffusion_model": Choice(max_length=4096),
    "guidance_scale": Number(float, 0.0, 1e3),
    "sds_t_min": Number(float, 0.0, 1.0),
    "sds_t_max": Number(float, 0.0, 1.0),
    "sds_t_max_end": Number(float, 0.0, 1.0),
    # clipmesh.guidance.sds.WEIGHTINGS, spelled out here (no torch on the Blender side).
    "sds_weighting": Choice(("sds", "uniform", "fantasia3d")),
    "view_prompts": Switch(),
    "limit_surface": Switch(),
    "backgrounds": Switch(),
    "background_style": Choice(("reference", "contrast")),
    "reposition": Switch(),
    "high_res": Switch(),
    "seed": Number(int, 0, 2**63 - 1),
    "device": Choice(("auto", "cpu", "mps"), pattern=r"cuda(:[0-9]{1,3})?"),
    "deterministic": Switch(),
    "progress_every": Number(int, 1, 1_000_000),
    "checkpoint_every": Number(int, 0, 1_000_000),
    "object_views": Number(int, 1, 256, optional=True),
}


def _range(name: str, value: object, low: float, high: float) -> tuple[float, float]:
    """(min, max) of finite numbers with low < min <= max <= high, as floats."""
    if isinstance(value, list | tuple) and len(value) == 2:
        pair = [Number(float, low, high, open_low=True).check(name, x) for x in value]
        if pair[0] <= pair[1]:
            return pair[0], pair[1]
    raise ValueError(f"{name} must be (min, max) with {low:g} < min <= max <= {high:g}, "
                     f"got {value!r}")  # fmt: skip


def _clip_models(value: object) -> tuple[tuple[str, str | None], ...]:
    """1 to MAX_CLIP_MODELS (name, tag or None) pairs of strings."""
    if isinstance(value, list | tuple) and 0 < len(value) <= MAX_CLIP_MODELS:
        name, tag = Choice(max_length=1024), Choice(optional=True, max_length=4096)
        models = []
        for i, model in enumerate(value):
            if not isinstance(model, list | tuple) or len(model) != 2:
                break
            models.append((name.check(f"clip_models[{i}] name", model[0]),
                           tag.check(f"clip_models[{i}] tag", model[1])))  # fmt: skip
        else:
            return tuple(models)
    raise ValueError(f"clip_models must be 1 to {MAX_CLIP_MODELS} (name, tag or None) pairs, "
                     f"got {value!r}")  # fmt: skip


def _check_known(keys) -> None:
    """Raises ValueError naming the keys that are not Config fields."""
    unknown = set(keys) - {f.name for f in dataclasses.fields(Config)}
    if unknown:
        raise ValueError(f"unknown config keys: {sorted(unknown)}")


def preset(name: str, **overrides) -> Config:
    """The named preset with ``overrides`` applied; ValueError for an unknown name or key."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    _check_known(overrides)
    return Config(**{**PRESETS[name], **overrides})


def parse_clip_spec(spec: str) -> tuple[str, str | None]:
    """'NAME[:TAG]' -> a ``clip_models`` entry (name, tag). open_clip's own 'hf-hub:' and
    'local-dir:' names hold a colon and carry their weights: they have no tag."""
    if spec.startswith(("hf-hub:", "local-dir:")):
        return spec, None
    name, _, tag = spec.partition(":")
    return name, tag or None
