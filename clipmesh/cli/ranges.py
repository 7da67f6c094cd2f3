"""The camera-range options every front shares (``--distance MIN MAX``, ``--fov MIN MAX``),
standard library only so that the headless Blender script can use them without torch."""

from __future__ import annotations

import argparse
import math

__all__ = ["RANGE_OPTIONS", "RangeAction", "add_range_options"]

#: Config fields of (min, max) ranges: option, field, exclusive upper bound (or None), help.
RANGE_OPTIONS = (
    (
        "--distance",
        "distance",
        None,
        "camera distance range, in radii of the optimized objects' bounding sphere "
        "(default: the preset's)",
    ),
    (
        "--fov",
        "fov_deg",
        180.0,
        "vertical field of view range of the cameras, in degrees (default: the preset's)",
    ),
)


class RangeAction(argparse.Action):
    """``--OPTION MIN MAX``: a range of positive finite numbers, MIN <= MAX, MAX below
    ``upper`` if one is given; anything else is a usage error (exit code 2) saying what."""

    def __init__(self, option_strings, dest, upper: float | None = None, **kwargs) -> None:
        self.upper = upper
        super().__init__(option_strings, dest, nargs=2, type=float, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        low, high = values
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise argparse.ArgumentError(
                self, f"MIN and MAX must be positive numbers, got {low:g} {high:g}"
            )
        if low > high:
            raise argparse.ArgumentError(self, f"MIN must not exceed MAX, got {low:g} {high:g}")
        if self.upper is not None and high >= self.upper:
            raise argparse.ArgumentError(self, f"MAX must be below {self.upper:g}, got {high:g}")
        setattr(namespace, self.dest, (low, high))


def add_range_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--distance`` and ``--fov``; their values land under the Config field names
    (``distance``, ``fov_deg``), None when not given."""
    for option, field, upper, text in RANGE_OPTIONS:
        parser.add_argument(
            option, dest=field, action=RangeAction, upper=upper, metavar=("MIN", "MAX"), help=text
        )
