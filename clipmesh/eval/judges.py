"""The end-to-end check of issue 7: its generation settings and its two judges.

Does a prompt of the offline vocabulary (``clipmesh.guidance.shipped``: six
shapes in nine colours, "a red cube") really become that object? From the paper's template
sphere, ``generate`` runs with the shipped ``offline-shapes`` model guiding
(``end_to_end_run``, settings ``END_TO_END_SETTINGS``); two independent judges then look at
the result:

- ``CaptionJudge``: the other shipped model, ``offline-shapes-eval`` (trained from another
  seed, as the paper evaluates with models other than the generator), ranks all 54
  shape x colour captions on renders from the held-out pose of the evaluation
  (``clipmesh.eval.score.held_out_views``: 45 degrees elevation, AZIMUTHS azimuths), brought
  to JUDGE_DISTANCE radii so that the object fills its 64-pixel input as it does a real
  CLIP's 224 pixels at the paper's 10;
- ``shape_distances``: the chamfer distance from the generated surface to each primitive of
  the vocabulary, after normalising position and scale, at the best turn about the vertical
  axis (a cube may come out rotated).

tests/test_end_to_end.py asserts that both pick the prompt's own answer for most of its
prompts; ``python -m clipmesh.bench quality`` counts how often they do on its own prompts.

The runs use the "offline" preset, sized for the shipped models: 64-pixel renders (their
input size), views framed closer than the paper's 5-12 radii (which would leave the object a
few pixels wide at 64), a learning rate that starts higher and falls tenfold, so that a few
hundred iterations reach what thousands do at the paper's rate, with a stronger Laplacian to
keep those larger steps smooth, and grey views all along for the shape.
The sphere's vertices and texture are optimized, not its normal map: at this rate on a
64-texel map the normal map turns into shading noise within a few hundred iterations
(tangent-plane normals), which the guide accepts and the judge reads as holes. Run under
``end_to_end_mode`` (one torch thread; the optimizer's deterministic algorithms are on by
default) a run is the same from one time to the next; about 80 seconds a prompt on the 2-core
CPU. A second thread gains nothing at these sizes (135 ms an iteration on one thread, 148 on
two, at twice the CPU time): ``end_to_end_runs`` runs several prompts at once in processes of
their own instead, one a core.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..guidance.shipped import SHAPES, captions
from .score import held_out_views

if TYPE_CHECKING:
    from ..optim.loop import ObjectResult
    from ..scene import Scene

__all__ = [
    "AZIMUTHS",
    "END_TO_END_ITERATIONS",
    "END_TO_END_SETTINGS",
    "JUDGE_DISTANCE",
    "JUDGE_MODEL",
    "SURFACE_POINTS",
    "TURNS_DEG",
    "CaptionJudge",
    "chamfer",
    "chamfer_to_primitives",
    "end_to_end_mode",
    "end_to_end_run",
    "end_to_end_runs",
    "end_to_end_settings",
    "held_out_renders",
    "normalised",
    "primitive_image",
    "primitive_result",
    "sample_surface",
    "shape_distances",
    "turned",
]

END_TO_END_ITERATIONS = 600
#: The end-to-end runs: the "offline" preset (``clipmesh.optim.config.PRESETS``, sized for the
#: shipped models, the module doc) on the CPU; ``seed`` is per run.
END_TO_END_SETTINGS = dict(
    iterations=END_TO_END_ITERATIONS,
    device="cpu",
    progress_every=100,
    checkpoint_every=0,
)
#: The evaluating model (shipped; another seed than the guiding ``offline-shapes``).
JUDGE_MODEL = "offline-shapes-eval"
JUDGE_DISTANCE = 3.0  # held-out camera distance, in radii of the object's bounding sphere
AZIMUTHS = 8  # as `python -m clipmesh.eval score` does
SURFACE_POINTS = 2000
TURNS_DEG = np.arange(0.0, 90.0, 10.0)  # about the vertical axis; the shapes repeat every 90


# --------------------------------------------------------------------------------------------
# The runs.


@contextlib.contextmanager
def end_to_end_mode(threads: int = 1) -> Iterator[None]:
    """``threads`` torch threads inside, restored as they were after: with the optimizer's default
    deterministic algorithms (``Config.deterministic``), a run is then the same from one time
    to the next on every machine of one kind. Results differ between thread counts (float
    sums split differently), so the count is part of what the figures were measured with."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def end_to_end_settings(iterations: int | None = None, **overrides) -> dict:
    """END_TO_END_SETTINGS, with ``iterations`` changed (and the same tenfold learning-rate
    fall over them: a smoke test's few iterations) and ``overrides`` applied."""
    settings = dict(END_TO_END_SETTINGS)
    if iterations is not None:
        settings.update(iterations=iterations, lr_decay=1.0 / max(iterations, 1))
    settings.update(overrides)
    return settings


def end_to_end_run(
    prompt: str,
    seed: int,
    *,
    iterations: int | None = None,
    images: Sequence = (),
    negatives: Sequence = (),
    **overrides,
):
    """(scene, the generated object's ObjectResult): the template sphere, its vertices and
    texture trainable, optimized toward ``prompt`` (and reference ``images``, away from
    ``negatives``: ``clipmesh.targets.Target`` lists) from ``seed`` with
    ``end_to_end_settings(iterations, **overrides)`` (by default END_TO_END_SETTINGS)."""
    from ..optim import generate, preset
    from ..scene import Scene, template_sphere

    settings = end_to_end_settings(iterations, **overrides)
    sphere = template_sphere()
    sphere.trainable = frozenset({"vertices", "texture"})
    scene = Scene([sphere], prompt, list(images), list(negatives))
    return scene, generate(scene, preset("offline", **settings, seed=seed)).objects[0]


def _run_in_mode(prompt: str, seed: int, threads: int):
    with end_to_end_mode(threads):
        return end_to_end_run(prompt, seed)


def end_to_end_runs(prompts: Sequence[str], processes: int = 2, threads: int = 1) -> list:
    """``end_to_end_run(prompts[i], seed=i)`` under ``end_to_end_mode(threads)`` for every
    prompt, in order: [(scene, ObjectResult)], the same results as one at a time in this
    process. ``processes`` fresh (spawned) processes share the runs. Several
    multi-threaded processes (``threads`` above one) share cores well only where OpenMP's idle
    threads sleep instead of spinning, so the processes start with ``OMP_WAIT_POLICY=PASSIVE``
    (two runs of two threads at once took 173 ms an iteration each with it, 1444 ms without,
    on 2 cores); the policy changes no result."""
    context = multiprocessing.get_context("spawn")
    # The processes start inside the block and take the environment as it is then.
    policy = os.environ.get("OMP_WAIT_POLICY")
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    try:
        with ProcessPoolExecutor(min(processes, len(prompts)), mp_context=context) as pool:
            runs = [
                pool.submit(_run_in_mode, prompt, seed, threads)
                for seed, prompt in enumerate(prompts)
            ]
            return [run.result() for run in runs]
    finally:
        if policy is None:
            os.environ.pop("OMP_WAIT_POLICY")
        else:
            os.environ["OMP_WAIT_POLICY"] = policy


def primitive_result(shape: str, colour: str) -> tuple[Scene, ObjectResult]:
    """(Scene, ObjectResult) of a primitive of the vocabulary in one of its colours, as if a
    run had made exactly it: its own mesh, a plain albedo, a flat normal map."""
    from ..guidance.shipped import COLOURS
    from ..optim.loop import ObjectResult
    from ..render.tangents import vertex_normals
    from ..scene import Scene, SceneObject, plain_color

    mesh = SHAPES[shape]()
    rgba = np.array([*COLOURS[colour], 1.0])
    albedo, uvs, uv_faces = plain_color(rgba, len(mesh.faces), None, None)
    obj = SceneObject(shape, mesh.vertices, mesh.faces, uvs, uv_faces, albedo=albedo)
    normals = vertex_normals(torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces))
    result = ObjectResult(
        shape, mesh.vertices, normals.numpy(), mesh.faces, uvs, uv_faces, mesh.vertices, albedo,
        np.tile([0.5, 0.5, 1.0], (4, 4, 1)),
    )  # fmt: skip
    return Scene([obj], shape), result


def primitive_image(
    shape: str, colour: str, res: int = 128, azimuth: int = 1, background: float = 1.0
) -> np.ndarray:
    """[res,res,3] float32 image of a primitive of the vocabulary in one of its colours, from
    the judge's held-out pose (azimuth ``azimuth`` of AZIMUTHS), rendered by our renderer on
    ``background``: a reference image the shipped models know, for image-guided runs."""
    from ..optim.preview import render_result

    scene, result = primitive_result(shape, colour)
    low, high = result.vertices.min(0), result.vertices.max(0)
    centre = (low + high) / 2
    radius = float(np.linalg.norm(result.vertices - centre, axis=1).max())
    cameras = held_out_views(centre, radius, AZIMUTHS, distance=JUDGE_DISTANCE)
    view = render_result(scene, [result], cameras, res=res, background=background)
    return view[azimuth].numpy().astype(np.float32)


# --------------------------------------------------------------------------------------------
# The caption judge.


def held_out_renders(
    scene, obj, res: int, azimuths: int = AZIMUTHS, distance: float = JUDGE_DISTANCE
) -> torch.Tensor:
    """[azimuths,res,res,3] renders of the result from the held-out pose, on white."""
    from ..optim.preview import render_result

    low, high = obj.vertices.min(0), obj.vertices.max(0)
    centre = (low + high) / 2
    radius = float(np.linalg.norm(obj.vertices - centre, axis=1).max())
    cameras = held_out_views(centre, radius, azimuths, distance=distance)
    return render_result(scene, [obj], cameras, res=res)


class CaptionJudge:
    """Ranks candidate captions (default: all 54 of the offline vocabulary) for a result by
    the mean cosine similarity of its held-out renders (``held_out_renders``, at the model's
    own input size) to each."""

    def __init__(
        self,
        model: str = JUDGE_MODEL,
        candidates: Sequence[str] | None = None,
        device: str = "cpu",
    ) -> None:
        from ..guidance import ClipGuidance, ModelSpec

        self.captions = list(captions() if candidates is None else candidates)
        self.guidance = ClipGuidance([ModelSpec(model, None)], device=device)
        with torch.no_grad():
            self._text = self.guidance.encode_text(self.captions)[0]  # [C,D], unit length

    def scores(self, scene, obj) -> np.ndarray:
        """[C] mean similarity of the held-out renders to each caption."""
        with torch.no_grad():
            renders = held_out_renders(scene, obj, self.guidance.input_sizes[0])
            images = self.guidance.encode_images(renders)[0]  # [A,D]
            return (images @ self._text.T).mean(0).numpy()

    def pick(self, scene, obj) -> str:
        """The caption that scores highest (the first of a tie)."""
        return self.captions[int(np.argmax(self.scores(scene, obj)))]


# --------------------------------------------------------------------------------------------
# The geometric judge.


def sample_surface(positions, faces, n: int = 4000, seed: int = 0) -> torch.Tensor:
    """[n,3] float64 points uniformly distributed (by area) on a triangle mesh's surface."""
    positions = torch.as_tensor(positions, dtype=torch.float64)
    faces = torch.as_tensor(faces, dtype=torch.int64)
    g = torch.Generator().manual_seed(seed)
    tri = positions[faces]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
    pick = torch.multinomial(area, n, replacement=True, generator=g)
    r1, r2 = torch.rand(n, 1, generator=g).double().sqrt(), torch.rand(n, 1, generator=g).double()
    t = tri[pick]
    return (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]


def chamfer(a, b) -> float:
    """Symmetric chamfer distance between point sets [N,3] and [M,3] (not squared): the mean
    nearest-neighbour distance from a to b plus that from b to a."""
    d = torch.cdist(torch.as_tensor(a), torch.as_tensor(b))
    return float(d.min(1).values.mean() + d.min(0).values.mean())


def normalised(points: torch.Tensor) -> torch.Tensor:
    """Centred on the bounding box, scaled to unit bounding-sphere radius."""
    low, high = points.min(0).values, points.max(0).values
    points = points - (low + high) / 2
    return points / points.norm(dim=1).max()


def turned(points: torch.Tensor, degrees: float) -> torch.Tensor:
    """[N,3] points turned by ``degrees`` about the vertical (z) axis."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=points.dtype)
    return points @ rotation.T


@functools.cache
def _references() -> dict[str, torch.Tensor]:
    """shape -> [SURFACE_POINTS,3] normalised points on its primitive."""
    out = {}
    for shape, make in SHAPES.items():
        mesh = make()
        out[shape] = normalised(sample_surface(mesh.vertices, mesh.faces, SURFACE_POINTS))
    return out


def chamfer_to_primitives(points: torch.Tensor) -> dict[str, float]:
    """Chamfer distance from [N,3] surface points to each primitive, normalised, at the best
    turn (TURNS_DEG) about the vertical axis."""
    turns = [normalised(turned(points, t)) for t in TURNS_DEG]
    return {shape: min(chamfer(t, ref) for t in turns) for shape, ref in _references().items()}


def shape_distances(obj) -> dict[str, float]:
    """``chamfer_to_primitives`` of SURFACE_POINTS points on a result's surface (an
    ObjectResult, or anything with ``vertices`` and ``faces``); the smallest is its shape."""
    return chamfer_to_primitives(sample_surface(obj.vertices, obj.faces, SURFACE_POINTS))
