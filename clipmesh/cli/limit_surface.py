"""``python -m clipmesh limit-surface``: the Loop limit surface of an OBJ mesh."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("clipmesh")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "limit-surface",
        help="write the Loop limit surface of a mesh",
        description="Write the Loop limit surface of an OBJ mesh (quads and n-gons are "
        "triangulated) as OBJ with exact limit normals and the UVs carried along.",
    )
    parser.add_argument("mesh", type=Path, help="input .obj")
    parser.add_argument("--levels", type=int, default=0, help="subdivision level k (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="output .obj")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.levels < 0:
        log.error("--levels must be >= 0")
        return 2
    import torch

    from ..geometry import LimitSurface, MeshError, triangulate_loops, validate_mesh
    from ..io import read_obj, write_obj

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
