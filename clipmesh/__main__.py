"""Command line of the engine: ``python -m clipmesh <command>``.

Commands:
    limit-surface   write the Loop limit surface of an OBJ mesh (what the optimizer renders)
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("clipmesh")


def _limit_surface(args: argparse.Namespace) -> int:
    import torch

    from .geometry import LimitSurface, MeshError, triangulate_loops, validate_mesh
    from .io import read_obj, write_obj

    mesh = read_obj(args.mesh)
    tris = triangulate_loops(mesh.loop_vertices, mesh.loop_totals, mesh.vertices)
    try:
        validate_mesh(mesh.vertices, tris.faces)
    except MeshError as error:
        log.error("%s: %s", args.mesh, error)
        return 2
    uv_faces = None if mesh.loop_uvs is None else mesh.loop_uvs[tris.corners]
    surface = LimitSurface(
        tris.faces,
        len(mesh.vertices),
        args.levels,
        uvs=mesh.uvs,
        uv_faces=uv_faces,
        dtype=torch.float64,
    )
    control = torch.from_numpy(mesh.vertices)
    write_obj(
        args.out,
        surface(control).numpy(),
        surface.faces,
        uvs=surface.uvs,
        uv_faces=surface.uv_faces,
        normals=surface.normals(control).numpy(),
    )
    log.info(
        "%s: %d control vertices -> %d limit-surface vertices, %d triangles (level %d) -> %s",
        args.mesh, len(mesh.vertices), surface.n_points, len(surface.faces), args.levels, args.out,
    )  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m clipmesh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="only print errors")
    sub = parser.add_subparsers(dest="command", required=True)
    limit = sub.add_parser(
        "limit-surface",
        help="write the Loop limit surface of a mesh",
        description="Write the Loop limit surface of an OBJ mesh (quads and n-gons are "
        "triangulated) as OBJ with exact limit normals and the UVs carried along.",
    )
    limit.add_argument("mesh", type=Path, help="input .obj")
    limit.add_argument("--levels", type=int, default=0, help="subdivision level k (default 0)")
    limit.add_argument("--out", type=Path, required=True, help="output .obj")
    limit.set_defaults(run=_limit_surface)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.ERROR if args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr
    )
    if getattr(args, "levels", 0) < 0:
        parser.error("--levels must be >= 0")
    try:
        return args.run(args)
    except (OSError, ValueError) as error:
        log.error("error: %s", error)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
