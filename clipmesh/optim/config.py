"""The optimizer's settings, its presets and the switches of the paper's ablation (Table 2)."""

from __future__ import annotations

import dataclasses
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
    max_offset: float = 0.25  # NDC units (1 = half the image)
    untextured_until: float = 0.5  # fraction of the run with half of each batch flat grey

    # Maps.
    texture_res: int = 512
    blur_kernel: int = 5
    blur_sigma: float = 3.0
    level: int = 0  # limit-surface level; the paper's operator is level 0

    # Loss.
    clip_models: tuple[tuple[str, str | None], ...] = (("ViT-B-32", "openai"),)
    clip_weight: float = 1.0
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
        if self.level < 0:
            raise ValueError(f"level must be >= 0, got {self.level}")
        if not self.clip_models:
            raise ValueError("at least one CLIP model is needed")
        self.clip_models = tuple(
            (str(n), None if t is None else str(t)) for n, t in self.clip_models
        )
        self.fov_deg = tuple(self.fov_deg)
        self.distance = tuple(self.distance)

    def to_dict(self) -> dict:
        """JSON-ready copy (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Config:
        """Inverse of :meth:`to_dict`; unknown keys are an error that names them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        values = dict(data)
        if "clip_models" in values:
            values["clip_models"] = tuple(tuple(m) for m in values["clip_models"])
        return cls(**values)

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


#: ``paper``: the reference run exactly. ``standard``: a shorter run that keeps most of the
#: quality. ``draft``: for a CPU, a first look in minutes.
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
}


def preset(name: str, **overrides) -> Config:
    """The named preset with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return Config(**{**PRESETS[name], **overrides})


def parse_clip_spec(spec: str) -> tuple[str, str | None]:
    """'NAME[:TAG]' -> a ``clip_models`` entry (name, tag). open_clip's own 'hf-hub:' and
    'local-dir:' names hold a colon and carry their weights: they have no tag."""
    if spec.startswith(("hf-hub:", "local-dir:")):
        return spec, None
    name, _, tag = spec.partition(":")
    return name, tag or None
