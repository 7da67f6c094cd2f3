"""``python -m clipmesh.eval <run|score>``: the paper's CLIP R-precision evaluation.

Commands:
    run     generate shapes for a caption file, N per caption, resumable, ``--shard K/N``;
            ``--images`` generates from reference images instead, N per image
    score   render the finished shapes from held-out views and print CLIP R-precision
            (and, for shapes made from reference images, the image R-precision)
"""

from __future__ import annotations

from ..cli import main as _main
from . import run, score


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; the exit code."""
    return _main("python -m clipmesh.eval", __doc__, (run, score), argv)


if __name__ == "__main__":
    raise SystemExit(main())
