"""``python -m clipmesh.eval score``: CLIP R-precision of finished shapes (the paper's Table 1).

Every finished shape (a folder with ``result.json``, see :mod:`clipmesh.eval.run`) is rendered
from the held-out views: 45 degree elevation, where training elevations are 90 deg * Beta(1, 5)
(mostly below 30 deg), at ``azimuths`` evenly spaced azimuths starting at the front (-Y), with
the reference configuration's logging camera (field of view 60 deg, distance 10 radii of the
frame the training cameras orbited), lit from the camera, on white. Each render is one query:
its own caption should rank first among all captions of the file by cosine similarity under
the evaluation model. R-precision is the mean over renders of that event; a tie at the top
between the own caption and k - 1 others counts 1/k (the expectation under a random
tie-break), so the score never depends on the order of the caption file.

Shapes generated from reference images (``run --images``: their folders hold
``reference.png``) are also scored against images: each render is a query, the candidates are
all the reference images of the run (``DIR/references.json``'s and every shape's, one per
distinct picture), embedded by the evaluation model as the guidance embeds a reference
(``ClipGuidance.encode_reference``); the **image R-precision** is the share of renders whose
own reference image ranks first, with the same tie rule. A shape with a caption beside its
image counts in the text R-precision too; one without counts only in the image one.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..cli.generate import parse_clip_spec
from ..io.export import sanitize_name, write_json
from .captions import read_captions
from .paper import ABLATION_ROWS, TABLE1, TABLE2, TABLE2_GENERATION_MODEL, paper_model
from .references import ReferenceCandidates, reference_candidates
from .run import CAPTIONS_FILE, MARKER

__all__ = [
    "DEFAULT_EVAL_MODELS",
    "FinishedShape",
    "add_parser",
    "find_shapes",
    "format_tables",
    "held_out_views",
    "own_caption_credit",
    "own_caption_rank",
    "r_precision",
    "rank_renders",
    "run",
    "score",
]

log = logging.getLogger(__name__)

#: The evaluation models of the paper's Table 1 (OpenAI weights).
DEFAULT_EVAL_MODELS = ("ViT-B-32:openai", "ViT-B-16:openai")
SCORES_FILE = "scores.json"


# --------------------------------------------------------------------------------------------
# The metric.


def _check(similarity: Any, targets: Any) -> tuple[np.ndarray, np.ndarray]:
    sim = np.asarray(similarity, dtype=np.float64)
    own = np.asarray(targets, dtype=np.int64)
    if sim.ndim != 2 or own.shape != (sim.shape[0],):
        raise ValueError(f"similarity [R,C] and targets [R] expected, got {sim.shape}, {own.shape}")
    if own.size and (own.min() < 0 or own.max() >= sim.shape[1]):
        raise ValueError("a target caption index is out of range")
    if np.isnan(sim).any():
        raise ValueError("the similarities hold NaN")
    return sim, own


def own_caption_credit(similarity: Any, targets: Any) -> np.ndarray:
    """[R] credit per query: 1 if its own caption alone scores highest, 1/k if it ties with
    k - 1 others at the top, 0 otherwise.

    Args:
        similarity: [R,C] similarity of each render (query) to each caption.
        targets: [R] index of each render's own caption.
    """
    sim, own = _check(similarity, targets)
    top = sim.max(axis=1)
    own_score = sim[np.arange(len(own)), own]
    tied = (sim == top[:, None]).sum(axis=1)
    return np.where(own_score == top, 1.0 / tied, 0.0)


def own_caption_rank(similarity: Any, targets: Any) -> np.ndarray:
    """[R] rank of each query's own caption, 1 = first (captions scoring strictly higher + 1)."""
    sim, own = _check(similarity, targets)
    own_score = sim[np.arange(len(own)), own]
    return (sim > own_score[:, None]).sum(axis=1) + 1


def r_precision(similarity: Any, targets: Any) -> float:
    """CLIP R-precision (R = 1) in [0, 1]: the mean of :func:`own_caption_credit`."""
    credit = own_caption_credit(similarity, targets)
    if not credit.size:
        raise ValueError("no queries to score")
    return float(credit.mean())


def rank_renders(
    renders: Sequence[np.ndarray], candidates: np.ndarray, own: Sequence[int]
) -> tuple[float, np.ndarray, np.ndarray]:
    """R-precision of shapes' renders against candidate embeddings (captions or images).

    Args:
        renders: per shape [A,D] unit embeddings of its A held-out renders (A the same for all).
        candidates: [C,D] unit embeddings of the candidates.
        own: per shape the index of its own candidate.

    Returns:
        (R-precision in [0, 1] over all renders, [S] mean credit per shape, [S,A] rank of the
        own candidate per render), ties as :func:`own_caption_credit`.
    """
    if not renders:
        raise ValueError("no shapes to score")
    azimuths = len(renders[0])
    similarity = np.concatenate(renders) @ np.asarray(candidates).T
    targets = np.repeat(np.asarray(own, dtype=np.int64), azimuths)
    credit = own_caption_credit(similarity, targets).reshape(len(renders), azimuths)
    ranks = own_caption_rank(similarity, targets).reshape(len(renders), azimuths)
    return r_precision(similarity, targets), credit.mean(axis=1), ranks


# --------------------------------------------------------------------------------------------
# Finished shapes and their held-out renders.


@dataclass(frozen=True)
class FinishedShape:
    """A unit folder with its marker (``result.json``) as :func:`run.run_unit` wrote it."""

    folder: Path
    marker: dict

    @property
    def caption(self) -> str:
        return self.marker["caption"]

    @property
    def row(self) -> str | None:
        return self.marker.get("row")

    @property
    def reference(self) -> Path | None:
        """Its reference image (``run --images``: ``reference.png``), or None."""
        record = self.marker.get("reference")
        return None if not record else self.folder / record["file"]


def find_shapes(root: str | Path) -> list[FinishedShape]:
    """Every finished shape under ``root``, in folder order; unfinished folders are ignored."""
    import json

    shapes = []
    for marker in sorted(Path(root).rglob(MARKER)):
        shapes.append(FinishedShape(marker.parent, json.loads(marker.read_text("utf-8"))))
    return shapes


def _read_image(path: Path, channels: int) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGBA" if channels == 4 else "RGB"), dtype=np.float64)
    return pixels / 255.0


def load_shape(shape: FinishedShape):
    """(Scene, [ObjectResult]) of a finished shape, read back from its OBJ and PNG files."""
    from ..geometry import triangulate_loops, vertex_normals
    from ..io import read_obj
    from ..optim.loop import ObjectResult
    from ..scene import Scene, SceneObject

    objects, results = [], []
    for name in shape.marker["objects"]:
        base = shape.folder / sanitize_name(name)
        mesh = read_obj(base.with_suffix(".obj"))
        if mesh.loop_uvs is None:
            raise ValueError(f"{base}.obj has no UVs")
        tris = triangulate_loops(mesh.loop_vertices, mesh.loop_totals, mesh.vertices)
        uv_faces = mesh.loop_uvs[tris.corners]
        albedo = _read_image(Path(f"{base}_albedo.png"), 4)
        normal_path = Path(f"{base}_normal.png")
        if normal_path.is_file():
            normal_map = _read_image(normal_path, 3)
        else:
            normal_map = np.broadcast_to(np.array([0.5, 0.5, 1.0]), (*albedo.shape[:2], 3))
        objects.append(SceneObject(name, mesh.vertices, tris.faces, mesh.uvs, uv_faces))
        results.append(
            ObjectResult(
                name,
                mesh.vertices,
                vertex_normals(mesh.vertices, tris.faces),
                tris.faces,
                mesh.uvs,
                uv_faces,
                mesh.vertices,
                albedo,
                normal_map,
            )
        )
    # The scene only carries the objects to the renderer: a shape made from an image alone
    # has no prompt, and the Scene wants one (or an image target) to be valid.
    return Scene(objects, shape.caption or "(reference image)"), results


def held_out_views(
    centre: Sequence[float],
    radius: float,
    azimuths: int,
    elevation_deg: float = 45.0,
    fov_deg: float = 60.0,
    distance: float = 10.0,
):
    """``azimuths`` held-out cameras (``render.held_out_camera``), azimuth 0 (front) and then
    every 360/azimuths degrees; ``distance`` in units of ``radius``."""
    import torch

    from ..render.camera import Cameras, held_out_camera

    if azimuths < 1:
        raise ValueError(f"azimuths must be at least 1, got {azimuths}")
    views = [
        held_out_camera(centre, radius, elevation_deg, 360.0 * i / azimuths, fov_deg, distance)
        for i in range(azimuths)
    ]
    return Cameras(
        torch.cat([v.view for v in views]),
        torch.cat([v.proj for v in views]),
        torch.cat([v.eye for v in views]),
        torch.cat([v.fov_deg for v in views]),
        torch.cat([v.target for v in views]),
    )


# --------------------------------------------------------------------------------------------
# Scoring a folder.


def _generation(marker: dict) -> str:
    models = marker["config"]["clip_models"]
    return " + ".join(name if tag is None else f"{name}:{tag}" for name, tag in models)


def score(
    root: str | Path,
    models: Sequence[str] = DEFAULT_EVAL_MODELS,
    captions: Sequence[str] | None = None,
    *,
    azimuths: int = 8,
    elevation_deg: float = 45.0,
    fov_deg: float = 60.0,
    distance: float = 10.0,
    resolution: int = 512,
    device: str = "auto",
) -> dict:
    """Scores of every finished shape under ``root`` with each evaluation model.

    Args:
        models: open_clip ``NAME[:TAG]`` specs (``--clip`` syntax), each scored on its own.
        captions: the candidates; default ``root/captions.txt`` (what ``run`` used), else the
            shipped 153 COCO captions.

    Returns:
        A JSON-ready dict: the view settings, the models, and per row (None outside the
        ablation) the R-precision per model in [0, 1], the paper's figure where it has one
        (in %), and per shape its mean credit and the rank of its caption per view. Where
        shapes have reference images: ``references`` (the image candidates) and per row
        ``image_r_precision`` per model, ``image_shapes`` and ``text_shapes`` (how many
        shapes each ranking counts; ``r_precision`` is None where no shape has a caption),
        and per shape ``reference``, ``image_credit`` and ``image_rank``.
    """
    root = Path(root)
    shapes = find_shapes(root)
    if not shapes:
        raise ValueError(f"{root}: no finished shapes ({MARKER}) found")
    captioned = [s for s in shapes if s.caption]
    candidates = _candidates(root, captioned, captions) if captioned else []
    references = reference_candidates(
        root, {s.folder: s.reference for s in shapes if s.reference is not None}
    )
    views = _HeldOut(azimuths, elevation_deg, fov_deg, distance, resolution)
    embedded = _embed(
        shapes, candidates, [] if references is None else references.images, models, views, device
    )
    index = {caption: i for i, caption in enumerate(candidates)}
    rows = [
        _score_row(row, shapes, index, references, embedded, models, root, azimuths)
        for row in _row_order(shapes)
    ]
    scores = {
        "version": 1,
        "captions": len(candidates),
        "views": views.as_dict(),
        "models": list(models),
        "rows": rows,
    }
    if references is not None:
        scores["references"] = len(references.images)
    return scores


def _candidates(
    root: Path, shapes: Sequence[FinishedShape], captions: Sequence[str] | None
) -> list[str]:
    """The candidate captions (default ``root/captions.txt``, else the shipped ones); raises
    ``ValueError`` if a shape's own caption is not among them."""
    if captions is None:
        file = root / CAPTIONS_FILE
        captions = read_captions(file if file.is_file() else None)
    candidates = list(captions)
    known = set(candidates)
    missing = sorted({s.caption for s in shapes if s.caption not in known})
    if missing:
        raise ValueError(f"captions of shapes under {root} are not candidates: {missing[:3]}")
    return candidates


@dataclass(frozen=True)
class _HeldOut:
    """The held-out views every shape is rendered from (``held_out_views``), and their size."""

    azimuths: int
    elevation_deg: float
    fov_deg: float
    distance: float
    resolution: int

    def cameras(self, shape: FinishedShape):
        """The views framed on the shape's training frame (its marker's centre and radius)."""
        return held_out_views(
            shape.marker.get("centre", (0.0, 0.0, 0.0)),
            float(shape.marker.get("radius", 1.0)),
            self.azimuths,
            self.elevation_deg,
            self.fov_deg,
            self.distance,
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "elevation_deg": self.elevation_deg,
            "azimuths_deg": [360.0 * i / self.azimuths for i in range(self.azimuths)],
            "fov_deg": self.fov_deg,
            "distance_radii": self.distance,
            "resolution": self.resolution,
            "background": "white",
        }


@dataclass(frozen=True)
class _Embedded:
    """What each evaluation model (index k) saw: ``text[k]`` [C,D] the candidates' embeddings
    (None without captioned shapes), ``images[k][i]`` [A,D] those of shape i's held-out
    renders, one row per azimuth, ``references[k]`` [N,D] those of the reference images (None
    without)."""

    text: list[np.ndarray | None]
    images: list[list[np.ndarray]]
    references: list[np.ndarray | None] | None = None


def _embed(
    shapes: Sequence[FinishedShape],
    candidates: Sequence[str],
    references: Sequence[np.ndarray],
    models: Sequence[str],
    views: _HeldOut,
    device: str,
) -> _Embedded:
    """Load each evaluation model, embed the candidates (captions and reference images), and
    render and embed every shape."""
    import torch
    from tqdm import tqdm

    from ..guidance import ClipGuidance, ModelSpec
    from ..optim.loop import pick_device
    from ..optim.preview import render_result

    torch_device = pick_device(device)
    members = [
        ClipGuidance([ModelSpec(*parse_clip_spec(spec))], device=torch_device) for spec in models
    ]
    text = [
        g.encode_text(list(candidates))[0].cpu().numpy() if candidates else None for g in members
    ]
    refs = [
        g.encode_reference(list(references))[0].cpu().numpy() if references else None
        for g in members
    ]
    images: list[list[np.ndarray]] = [[] for _ in members]
    for shape in tqdm(shapes, desc="scoring", unit="shape"):
        scene, objects = load_shape(shape)
        rendered = render_result(
            scene, objects, views.cameras(shape), res=views.resolution, background=1.0
        )
        with torch.no_grad():
            for k, guidance in enumerate(members):
                embedded = guidance.encode_images(rendered.to(torch_device))[0]
                images[k].append(embedded.cpu().numpy())
    return _Embedded(text, images, refs)


def _row_order(shapes: Sequence[FinishedShape]) -> list[str | None]:
    """The rows the shapes belong to: the plain run (None) first, then the ablation rows in
    the paper's order, then any others."""
    known = [row.name for row in ABLATION_ROWS]
    rows = list(dict.fromkeys(s.row for s in shapes))
    rows.sort(key=lambda r: -1 if r is None else known.index(r) if r in known else len(known))
    return rows


def _score_row(
    row: str | None,
    shapes: Sequence[FinishedShape],
    index: dict[str, int],
    references: ReferenceCandidates | None,
    embedded: _Embedded,
    models: Sequence[str],
    root: Path,
    azimuths: int,
) -> dict[str, Any]:
    """One row's entry of the scores: its shapes, and per model the R-precision, the paper's
    figure and each shape's mean credit and per-view ranks; the image R-precision and its
    credits and ranks where shapes have reference images."""
    labels = {r.name: r.label for r in ABLATION_ROWS}
    picked = [i for i, s in enumerate(shapes) if s.row == row]
    generation = sorted({_generation(shapes[i].marker) for i in picked})
    own = {} if references is None else references.own
    texted = [n for n, i in enumerate(picked) if shapes[i].caption]
    imaged = [n for n, i in enumerate(picked) if shapes[i].folder in own]
    entry: dict[str, Any] = {
        "row": row,
        "label": labels.get(row, row) if row else None,
        "generation": generation,
        "shapes": len(picked),
        "renders": len(picked) * azimuths,
        "r_precision": {} if texted else None,
        "paper": {},
        "details": [
            {"folder": str(shapes[i].folder.relative_to(root)), "caption": shapes[i].caption}
            for i in picked
        ],
    }
    if imaged:
        entry.update(image_r_precision={}, image_shapes=len(imaged), text_shapes=len(texted))
        for n in imaged:
            entry["details"][n]["reference"] = references.labels[own[shapes[picked[n]].folder]]

    def rank(spec: str, numbers: list[int], candidates, own: list[int], prefix: str) -> None:
        """The R-precision of shapes ``numbers`` (of ``picked``) against ``candidates``, into
        ``entry[prefix + "r_precision"]`` and each shape's ``prefix`` credit and rank."""
        value, credit, ranks = rank_renders(
            [embedded.images[k][picked[n]] for n in numbers], candidates, own
        )
        entry[f"{prefix}r_precision"][spec] = value
        for n, c, r in zip(numbers, credit, ranks, strict=True):
            entry["details"][n].setdefault(f"{prefix}credit", {})[spec] = float(c)
            entry["details"][n].setdefault(f"{prefix}rank", {})[spec] = [int(x) for x in r]

    for k, spec in enumerate(models):
        # The paper's figures are for text-to-shape; an image-guided row is no match for them.
        entry["paper"][spec] = None if imaged else _paper_figure(row, generation, spec)
        if texted:
            own_captions = [index[shapes[picked[n]].caption] for n in texted]
            rank(spec, texted, embedded.text[k], own_captions, "")
        if imaged:
            own_images = [own[shapes[picked[n]].folder] for n in imaged]
            rank(spec, imaged, embedded.references[k], own_images, "image_")
    return entry


def _paper_figure(row: str | None, generation: list[str], spec: str) -> dict[str, float] | None:
    """The paper's figures (%) comparable to ours: per method for Table 1, or Table 2's."""
    evaluation = paper_model(parse_clip_spec(spec)[0])
    if evaluation is None:
        return None
    if row is not None:
        value = TABLE2.get(row, {}).get(evaluation)
        return None if value is None else {"CLIP-Mesh": value}
    if len(generation) != 1 or " + " in generation[0]:
        return None
    generator = paper_model(parse_clip_spec(generation[0])[0])
    figures = {
        method: table[generator][evaluation]
        for method, table in TABLE1.items()
        if generator in table and evaluation in table[generator]
    }
    return figures or None


# --------------------------------------------------------------------------------------------
# Tables.


def _grid(lines: list[list[str]]) -> str:
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    return "\n".join(
        "  ".join(cell.ljust(width) for cell, width in zip(line, widths, strict=True)).rstrip()
        for line in lines
    )


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def format_tables(scores: dict) -> str:
    """The scores as the paper's tables: Table 1 (a plain run: models as rows, ours beside
    the paper's CLIP-Mesh and Dream Fields figures) and Table 2 (ablation rows, ours and the
    paper's per evaluation model). Percentages."""
    views = scores["views"]
    candidates = f"{scores['captions']} candidate captions"
    if "references" in scores:
        candidates = (
            f"{scores['references']} reference images"
            if not scores["captions"]
            else f"{candidates} and {scores['references']} reference images"
        )
    head = (
        f"CLIP R-precision (%): {candidates}, held-out views at "
        f"{views['elevation_deg']:g} deg elevation, {len(views['azimuths_deg'])} azimuth(s)"
    )
    out = [head]
    plain = [r for r in scores["rows"] if r["row"] is None]
    ablation = [r for r in scores["rows"] if r["row"] is not None]
    for row in plain:
        if "image_r_precision" in row:
            out += ["", *_image_table(row, scores["models"])]
            continue
        out += [
            "",
            f"Table 1: {row['shapes']} shapes, {row['renders']} renders; generated with "
            + ", ".join(row["generation"]),
        ]
        lines = [["evaluation model", "ours", "CLIP-Mesh (paper)", "Dream Fields (paper)"]]
        for spec in scores["models"]:
            paper = row["paper"].get(spec) or {}
            lines.append(
                [
                    spec,
                    _pct(row["r_precision"][spec]),
                    *(
                        "-" if method not in paper else f"{paper[method]:.1f}"
                        for method in ("CLIP-Mesh", "Dream Fields")
                    ),
                ]
            )
        out.append(_grid(lines))
    if ablation:
        generation = sorted({g for r in ablation for g in r["generation"]})
        out += [
            "",
            f"Table 2 (ablation): generated with {', '.join(generation)} (paper: "
            f"{TABLE2_GENERATION_MODEL}); ours / paper per evaluation model",
        ]
        images = any("image_r_precision" in row for row in ablation)
        lines = [["row", "shapes", *scores["models"]]]
        if images:
            lines[0] += [f"image {spec}" for spec in scores["models"]]
        for row in ablation:
            cells = [row["label"], str(row["shapes"])]
            for spec in scores["models"]:
                paper = (row["paper"].get(spec) or {}).get("CLIP-Mesh")
                cells.append(
                    f"{_pct(_text_value(row, spec))} / {'-' if paper is None else f'{paper:.1f}'}"
                )
            if images:
                cells += [
                    _pct((row.get("image_r_precision") or {}).get(spec))
                    for spec in scores["models"]
                ]
            lines.append(cells)
        out.append(_grid(lines))
    return "\n".join(out) + "\n"


def _text_value(row: dict, spec: str) -> float | None:
    return None if row["r_precision"] is None else row["r_precision"][spec]


def _image_table(row: dict, models: Sequence[str]) -> list[str]:
    """The lines of a plain row of image-guided shapes: text and image R-precision per model
    (no paper figures: the paper's are for text-to-shape)."""
    title = (
        f"Reference images: {row['shapes']} shapes, {row['renders']} renders "
        f"({row['image_shapes']} shapes with a reference image, {row['text_shapes']} with a "
        "caption); generated with " + ", ".join(row["generation"])
    )
    lines = [["evaluation model", "text R-precision", "image R-precision"]]
    for spec in models:
        lines.append([spec, _pct(_text_value(row, spec)), _pct(row["image_r_precision"].get(spec))])
    return [title, _grid(lines)]


# --------------------------------------------------------------------------------------------
# The command.


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "score",
        help="CLIP R-precision of the shapes of a run folder (Table 1 / Table 2)",
        description="Render every finished shape under DIR from the held-out views, rank all "
        "captions (and, for shapes made from reference images, all reference images) for "
        "each render with each evaluation model, print the tables and write the scores as "
        "JSON.",
    )
    parser.add_argument("dir", type=Path, metavar="DIR", help="a `run` output folder")
    parser.add_argument(
        "--clip",
        action="append",
        metavar="MODEL[:TAG]",
        help="evaluation model (repeatable; default "
        + " and ".join(DEFAULT_EVAL_MODELS)
        + "); any open_clip name, tag, weights file, hf-hub: or local-dir: name",
    )
    parser.add_argument("--captions", type=Path, help="candidates (default DIR/captions.txt)")
    parser.add_argument("--json", type=Path, help=f"where to write the scores (DIR/{SCORES_FILE})")
    parser.add_argument("--azimuths", type=int, default=8, help="held-out views per shape (8)")
    parser.add_argument("--elevation", type=float, default=45.0, help="degrees (45)")
    parser.add_argument("--fov", type=float, default=60.0, help="vertical field of view (60)")
    parser.add_argument("--distance", type=float, default=10.0, help="in frame radii (10)")
    parser.add_argument("--res", type=int, default=512, help="render size before CLIP (512)")
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda or mps")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..guidance import OfflineError

    try:
        scores = score(
            args.dir,
            args.clip or DEFAULT_EVAL_MODELS,
            None if args.captions is None else read_captions(args.captions),
            azimuths=args.azimuths,
            elevation_deg=args.elevation,
            fov_deg=args.fov,
            distance=args.distance,
            resolution=args.res,
            device=args.device,
        )
    except OfflineError as error:
        log.error("error: %s", error)
        return 2
    path = write_json(args.json or args.dir / SCORES_FILE, scores)
    sys.stdout.write(format_tables(scores))
    log.info("wrote %s", path)
    return 0
