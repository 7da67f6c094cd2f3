"""The optimizer's settings, its presets and the switches of the paper's ablation (Table 2)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["PRESETS", "Config", "parse_clip_spec", "preset"]


@dataclass
class Config:
    """Every number of a generation; the defaults are the paper's reference run.

    Attributes are grouped as the method is: schedule, views, maps, loss, ablation
    switches, and running (device, seed, reporting, checkpoints).
    """

    # Schedule (shared/DESIGN.md): Adam, lr * 10^(-lr_decay * it), the Laplacian weight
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
    # Repositioning: the object moves in the world by up to this fraction of distance[0]
    # along the horizontal x axis and the up axis (docs/FIDELITY.md: the reference's +-2 at
    # distance 5, seen through its truncated focal length, is our +-0.32 * 5 = 1.6 radii).
    reposition_limit: float = 0.32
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
    # generate(prior=...)); its weight is the paper's. prior_model is the CLIP model the prior
    # was trained for; prior_steps None samples fully (the paper's 1000 steps), else DDIM.
    prior_weight: float = 0.33
    prior_checkpoint: str | None = None
    prior_model: str = "ViT-B-32"
    prior_steps: int | None = None
    prior_cond_scale: float = 1.0

    # Ablation switches (the paper's Table 2); all on for the full method.
    limit_surface: bool = True  # off: render the control mesh itself
    backgrounds: bool = True  # off: a plain white background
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
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        positive = ("batch", "render_res", "texture_res", "layers", "blur_kernel", "progress_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.texture_filter not in ("linear", "linear-mipmap-linear"):
            raise ValueError(
                "texture_filter must be 'linear' or 'linear-mipmap-linear', "
                f"got {self.texture_filter!r}"
            )
        if self.initial_alpha is not None and not 0.0 <= self.initial_alpha <= 1.0:
            raise ValueError(f"initial_alpha must be in [0, 1] or None, got {self.initial_alpha}")
        if self.ambient < 0:
            raise ValueError(f"ambient must be >= 0, got {self.ambient}")
        if not 0.0 <= self.negative_margin <= 2.0:
            raise ValueError(f"negative_margin must be in [0, 2], got {self.negative_margin}")
        if self.reposition_limit < 0:
            raise ValueError(f"reposition_limit must be >= 0, got {self.reposition_limit}")
        if self.level < 0:
            raise ValueError(f"level must be >= 0, got {self.level}")
        if not self.clip_models:
            raise ValueError("at least one CLIP model is needed")
        self.clip_models = tuple(
            (str(n), None if t is None else str(t)) for n, t in self.clip_models
        )
        self.fov_deg = tuple(float(x) for x in self.fov_deg)
        self.distance = tuple(float(x) for x in self.distance)
        for name, low, high in (("distance", 0.0, math.inf), ("fov_deg", 0.0, 180.0)):
            pair = getattr(self, name)
            if len(pair) != 2 or not low < pair[0] <= pair[1] < high:
                raise ValueError(f"{name} must be (min, max) with {low} < min <= max < {high}, "
                                 f"got {pair}")  # fmt: skip

    def to_dict(self) -> dict:
        """JSON-ready copy (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Config:
        """Inverse of :meth:`to_dict`; unknown keys are an error that names them."""
        _check_known(data)
        values = dict(data)
        if "clip_models" in values:
            values["clip_models"] = tuple(tuple(m) for m in values["clip_models"])
        return cls(**values)

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


#: ``paper``: the reference run exactly. ``standard``: a shorter run that keeps most of the
#: quality. ``draft``: for a CPU, a first look in minutes. ``offline``: sized for the shipped
#: offline models, for machines without real CLIP weights.
PRESETS: dict[str, dict] = {
    "paper": {},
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
        # The paper preset's image-space offsets (mean 0.22 NDC) at these closer views.
        "reposition_limit": 0.22,
        # The shipped models were trained on opaque objects lit with some ambient light.
        "initial_alpha": 0.85,
        "ambient": 0.1,
        "clip_models": (("offline-shapes", None),),
    },
}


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
