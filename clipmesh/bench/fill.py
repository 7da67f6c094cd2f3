"""The map fill's cost (``maps.TexelFill``: unseen texels, bake margin, seams) against one
optimizer iteration of the draft preset, measured in the same run.

Cases: the draft's own object (the template icosphere, 1,280 triangles, with its UVs) at the
draft's 256^2 and at 512^2 and 1024^2; and a 100k-triangle UV sphere whose rings are cut into
8 charts with gutters (so the margin, the seams and the island coverage all have work) at
1024^2. ``build_s`` is the once-per-object set-up (coverage, islands, the margin's lookups),
``fill_ms`` one call on an RGBA map with half its texels seen, what every streamed update and
the final result pay per trained map. ``fill_per_iteration`` is ``fill_ms`` over the draft's
``iteration_ms`` (``bench iteration``, ViT-B-32 with random weights).
"""

from __future__ import annotations

import platform

import numpy as np
import torch

from ..geometry import uv_sphere
from ..maps import TexelFill
from ..scene import template_sphere
from .timing import median_seconds


def banded_sphere(segments: int = 250, rings: int = 200, charts: int = 8):
    """(faces [F,3], uvs [T,2], uv_faces [F,3]) of a UV sphere whose equirectangular map is
    cut into ``charts`` bands of rings, stacked in v with a gutter of 2 % of the map between
    them: 2 x segments x (rings - 1) triangles (99,500 by default)."""
    mesh = uv_sphere(segments, rings)
    corner_v = mesh.uvs[mesh.uv_faces][..., 1]  # [F,3]
    band = np.minimum(((1.0 - corner_v.mean(1)) * charts).astype(np.int64), charts - 1)
    # One UV point per (point, band): faces of different bands share none.
    key = mesh.uv_faces * charts + band[:, None]
    unique, uv_faces = np.unique(key.reshape(-1), return_inverse=True)
    point, owner = unique // charts, unique % charts
    u, v = mesh.uvs[point, 0], mesh.uvs[point, 1]
    height = (1.0 - 0.02 * (charts - 1)) / charts  # each band's share of the map
    top = 1.0 - owner * (height + 0.02)
    local = np.clip((1.0 - v) * charts - owner, 0.0, 1.0)  # 0 at the band's top ring
    uvs = np.stack([0.01 + 0.98 * u, top - local * height], axis=1)
    return mesh.faces, uvs, uv_faces.reshape(-1, 3)


def _case(name: str, faces, uvs, uv_faces, size: int, repeats: int, device) -> dict:
    faces = torch.as_tensor(faces, dtype=torch.int64, device=device)
    uvs = torch.as_tensor(np.asarray(uvs), dtype=torch.float32, device=device)
    uv_faces = torch.as_tensor(uv_faces, dtype=torch.int64, device=device)
    build_s = median_seconds(
        lambda: TexelFill.build(faces, uvs, uv_faces, size, size),
        repeats=1,
        warmup=0,
        device=device,
    )
    fill = TexelFill.build(faces, uvs, uv_faces, size, size)
    generator = torch.Generator().manual_seed(0)
    tex = torch.rand(size, size, 4, generator=generator).to(device)
    seen = (torch.rand(size, size, generator=generator) < 0.5).to(device)
    fill_s = median_seconds(lambda: fill(tex, seen), repeats, device=device)
    return {
        "case": name,
        "faces": len(faces),
        "size": size,
        "margin": fill.margin,
        "island_share": round(float(fill.island.float().mean()), 3),
        "margin_texels": len(fill.target),
        "across_seam_share": round(float(fill.across.float().mean()), 3) if len(fill.target) else 0,
        "build_s": round(build_s, 3),
        "fill_ms": round(1e3 * fill_s, 2),
    }


def run(
    repeats: int = 5, device: str = "cpu", iteration: bool = True, threads: int | None = None
) -> dict:
    """Time every case (and, with ``iteration``, one draft iteration); returns JSON.

    Args:
        repeats: timed fill calls per case (builds are timed once).
        device: where the fill runs.
        iteration: also time the draft preset's iteration and report each case's share of it.
        threads: torch intra-op threads (default: torch's own choice).
    """
    if threads is not None:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    draft = template_sphere()
    results = [
        _case(f"template{size}", draft.faces, draft.uvs, draft.uv_faces, size, repeats, dev)
        for size in (256, 512, 1024)
    ]
    results.append(_case("mesh100k", *banded_sphere(), 1024, repeats, dev))
    out = {
        "benchmark": "fill",
        "device": str(dev),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "results": results,
    }
    if iteration:
        from . import iteration as bench_iteration

        step = bench_iteration.run("draft", iterations=4, device=device, repeats=1)
        out["draft_iteration_ms"] = step["iteration_ms"]
        for row in results:
            row["fill_per_iteration"] = round(row["fill_ms"] / step["iteration_ms"], 4)
    return out
