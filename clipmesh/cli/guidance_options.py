"""The guidance options the fronts share (``--guidance``, ``--diffusion``, ``--guidance-scale``
and, on the engine's command line, score distillation's schedule), standard library only so
that the headless Blender script can use them without torch."""

from __future__ import annotations

import argparse

from ..weights.names import PUBLISHED_DIFFUSION_MODELS

__all__ = ["GUIDANCES", "SCHEDULE_FIELDS", "add_guidance_options"]

#: Config.guidance's values.
GUIDANCES = ("clip", "sds", "clip+sds")
#: The schedule's options (``--sds-weight``, ...): the Config field each sets, and its help.
SCHEDULE_FIELDS = {
    "sds_weight": "the sds term's weight (default 1)",
    "sds_t_min": "the lowest noise level drawn, a fraction of the model's steps (default 0.02)",
    "sds_t_max": "the highest noise level at the start (default 0.98)",
    "sds_t_max_end": "the highest noise level at the end (default 0.5)",
}


def add_guidance_options(parser: argparse.ArgumentParser, schedule: bool = True) -> None:
    """``--guidance``, ``--diffusion`` (dest ``diffusion_model``) and ``--guidance-scale``
    (dest ``guidance_scale``); with ``schedule``, also the SCHEDULE_FIELDS options and
    ``--no-view-prompts``. Every default is None (False): the preset's value stands."""
    parser.add_argument(
        "--guidance",
        choices=GUIDANCES,
        help="what scores the views: clip (the paper's), sds (score distillation from a "
        "text-to-image diffusion model) or clip+sds (default: the preset's)",
    )
    parser.add_argument(
        "--diffusion",
        metavar="NAME|HUB_ID|DIR",
        dest="diffusion_model",
        help="the diffusion model for sds: a published name "
        f"({', '.join(sorted(PUBLISHED_DIFFUSION_MODELS))}; default sd-1.5), a Hugging Face "
        "Hub id of the Stable Diffusion family, or a local diffusers folder",
    )
    parser.add_argument(
        "--guidance-scale",
        type=float,
        help="classifier-free guidance's scale for sds (default 100)",
    )
    if not schedule:
        return
    for field, what in SCHEDULE_FIELDS.items():
        parser.add_argument("--" + field.replace("_", "-"), type=float, help=what)
    parser.add_argument(
        "--no-view-prompts",
        action="store_true",
        help="no ', front view' / ', side view' / ... suffixes on the sds prompt",
    )
