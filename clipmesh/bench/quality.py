"""Quality of the method: how often a prompt of the offline vocabulary becomes that object.

The end-to-end test's generation and both of its judges (``clipmesh.eval.judges``: the same
END_TO_END_SETTINGS, ``CaptionJudge`` with ``offline-shapes-eval``, ``shape_distances``) over
PROMPTS, twelve shape-and-colour captions fixed here: every shape of the vocabulary twice (the
first six are one of each), in varied colours, none of them one of the end-to-end test's.
Prompt ``i`` runs with seed ``i``, under ``end_to_end_mode`` (one torch thread, deterministic
algorithms, both restored after): the figures are the same from one run to the next on one
machine and torch version.

With ``references`` (a file of Blender renders, ``tools/render_blender_shapes.py``: the shipped
``tests/data/blender_default.npz`` is a new user's default scene), each prompt's run has no text
at all: its one reference image is that file's render of the prompt's shape and colour, and the
judges are asked whether the result is what the image shows.

Counts: ``caption_right``, the judge's top caption is the prompt; ``colour_right``, its colour
word is the prompt's; ``shape_right``, the chamfer-closest primitive is the prompt's shape (so
``caption_right`` <= ``colour_right``). Progress goes to the ``logging`` logger of this module
(stderr), the JSON alone to stdout.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from ..eval.judges import (
    AZIMUTHS,
    JUDGE_DISTANCE,
    JUDGE_MODEL,
    CaptionJudge,
    end_to_end_mode,
    end_to_end_run,
    end_to_end_settings,
    shape_distances,
)
from ..guidance.shipped import caption, classes, parse_caption
from ..targets import Target

__all__ = ["PROMPTS", "run"]

log = logging.getLogger(__name__)

#: (shape, colour) of the prompts, in order; prompt i is ``caption(*PROMPTS[i])``, seed i.
PROMPTS = (
    ("cube", "green"),
    ("sphere", "red"),
    ("cylinder", "yellow"),
    ("cone", "blue"),
    ("torus", "orange"),
    ("pyramid", "purple"),
    ("cube", "white"),
    ("sphere", "black"),
    ("cylinder", "gray"),
    ("cone", "red"),
    ("torus", "blue"),
    ("pyramid", "yellow"),
)


def reference_images(path: Path) -> dict[tuple[str, str], np.ndarray]:
    """(shape, colour) -> the first [H,W,3] float32 sRGB image of that class in a file of
    ``tools/render_blender_shapes.py``."""
    pairs = classes()
    with np.load(path) as data:
        images, labels = data["images"], data["labels"]
    found: dict[tuple[str, str], np.ndarray] = {}
    for image, label in zip(images, labels, strict=True):
        found.setdefault(pairs[int(label)], image.astype(np.float32) / 255.0)
    return found


def run(
    prompts: int | None = None, iterations: int | None = None, references: Path | None = None
) -> dict:
    """Generate and judge the first ``prompts`` of PROMPTS (all by default); returns JSON.

    ``iterations`` overrides the end-to-end settings' 600 (a smoke test of the plumbing; the
    figures are then not the benchmark's). ``references``: generate from each prompt's render
    in that file alone, no text (module doc).
    """
    if prompts is not None and prompts < 1:
        raise ValueError(f"prompts must be at least 1, got {prompts}")
    chosen = PROMPTS if prompts is None else PROMPTS[:prompts]
    images = reference_images(references) if references is not None else None
    started = time.perf_counter()
    rows = []
    with end_to_end_mode():
        judge = CaptionJudge(JUDGE_MODEL)
        own_index = {text: i for i, text in enumerate(judge.captions)}
        for seed, (shape, colour) in enumerate(chosen):
            prompt = caption(shape, colour)
            t0 = time.perf_counter()
            if images is None:
                scene, obj = end_to_end_run(prompt, seed, iterations=iterations)
            else:
                reference = Target(image=images[shape, colour], label=prompt)
                scene, obj = end_to_end_run("", seed, iterations=iterations, images=[reference])
            generate_s = time.perf_counter() - t0
            scores = judge.scores(scene, obj)
            order = scores.argsort()[::-1]
            picked = judge.captions[int(order[0])]
            picked_shape, picked_colour = parse_caption(picked)
            distances = shape_distances(obj)
            closest = min(distances, key=distances.get)
            own = own_index[prompt]
            row = {
                "prompt": prompt,
                "seed": seed,
                "shape": shape,
                "colour": colour,
                "picked_caption": picked,
                "picked_shape": picked_shape,
                "picked_colour": picked_colour,
                # 1 = first; captions scoring strictly higher + 1.
                "prompt_caption_rank": int((scores > scores[own]).sum()) + 1,
                "prompt_caption_score": round(float(scores[own]), 4),
                "picked_caption_score": round(float(scores[order[0]]), 4),
                "top3": [judge.captions[int(i)] for i in order[:3]],
                "closest_shape": closest,
                "chamfer": {k: round(v, 4) for k, v in distances.items()},
                "caption_right": picked == prompt,
                "colour_right": picked_colour == colour,
                "shape_right": closest == shape,
                "generate_s": round(generate_s, 1),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            rows.append(row)
            log.info(
                "%d/%d %r: judge %r, closest %s (%.1f s)",
                seed + 1,
                len(chosen),
                prompt,
                picked,
                closest,
                row["seconds"],
            )
        threads = torch.get_num_threads()
    return {
        "benchmark": "quality",
        "n": len(rows),
        "caption_right": sum(r["caption_right"] for r in rows),
        "shape_right": sum(r["shape_right"] for r in rows),
        "colour_right": sum(r["colour_right"] for r in rows),
        "seconds": round(time.perf_counter() - started, 1),
        "threads": threads,
        "deterministic": True,
        "torch": torch.__version__,
        "judge": {"model": JUDGE_MODEL, "distance_radii": JUDGE_DISTANCE, "azimuths": AZIMUTHS},
        "settings": end_to_end_settings(iterations),
        "references": None if references is None else Path(references).name,
        "prompts": rows,
    }
