"""``generate``: the paper's optimization loop, the one API every front calls.

One iteration: sample B views of the scene (cameras, lights, backgrounds, image offsets, half
of them untextured early on), render them, score them under CLIP against the prompt, the
reference images and the negatives (``guidance.objective``; and each object's own targets on
views framed on it) and, with ``config.guidance`` "sds" or "clip+sds", by score distillation
from a diffusion model (``guidance.sds``), add the Laplacian of the control meshes with its
decaying weight (and the prior loss when a prior is configured), step Adam with the decaying
learning rate, clamp the maps. A non-finite loss or parameter restores the last good state and
halves the learning rate; three in a row stop the run with :class:`NumericalError`, which
carries what was optimized until then.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .. import liveness
from ..render.antialias import edge_neighbours
from ..render.augment import random_backgrounds
from ..render.camera import (
    Cameras,
    light_directions,
    reposition_shifts,
    sample_cameras,
    shift_cameras,
    view_angles,
)
from ..render.renderer import render
from ..render.tangents import tangent_groups
from ..scene import Scene
from .checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from .config import Config
from .losses import laplacian_weight, lr_factor
from .memory import OutOfMemory, is_out_of_memory, out_of_memory_message
from .state import ObjectState, scene_mesh

if TYPE_CHECKING:
    from ..guidance import Objective

__all__ = [
    "NumericalError",
    "ObjectResult",
    "Progress",
    "Result",
    "check_guidance",
    "generate",
    "load_diffusion",
    "load_guidance",
    "load_prior",
    "pick_device",
    "training_cameras",
]

log = logging.getLogger(__name__)

#: Bad iterations in a row that end a run.
MAX_BAD_STEPS = 3


@dataclass
class ObjectResult:
    """One optimized (or frozen) object, in object coordinates.

    Attributes:
        name: the scene object's name.
        vertices: [N,3] vertices of the rendered mesh (the limit surface at its level).
        normals: [N,3] their unit normals.
        faces, uvs, uv_faces: its topology and UVs.
        control_vertices: [n,3] the optimized control mesh.
        albedo: [H,W,4] RGBA and normal_map: [H,W,3], in [0,1]: optimized maps as
            ``ObjectState.result_maps`` gives them: blurred by the paper's kernel as the
            guidance saw them, then the texels whose blur read unseen texels and those
            outside the UV islands filled (a bake margin across seams, docs/RENDERING.md
            "Map fill"); the user's frozen maps as given.
    """

    name: str
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    uv_faces: np.ndarray
    control_vertices: np.ndarray
    albedo: np.ndarray
    normal_map: np.ndarray


@dataclass
class Result:
    """What a run produced: every object, the loss per iteration, how far it got."""

    objects: list[ObjectResult]
    losses: list[float]
    iterations: int
    stopped: bool = False


@dataclass
class Progress:
    """What the progress callback receives every ``config.progress_every`` iterations."""

    iteration: int  # iterations done
    iterations: int  # of the run
    loss: float
    parts: dict[str, float]
    elapsed_s: float
    eta_s: float
    snapshot: Callable[[], list[ObjectResult]]  # the current state, computed when called


class NumericalError(RuntimeError):
    """The loss or the parameters kept turning non-finite; ``result`` holds the last good
    state."""

    def __init__(self, message: str, result: Result):
        super().__init__(message)
        self.result = result


def pick_device(name: str) -> torch.device:
    """'auto' picks CUDA, then Apple MPS, then the CPU; other names are taken as given."""
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def load_guidance(config: Config):
    """The ``ClipGuidance`` of ``config.clip_models`` on the configured device.

    Raises ``OfflineError`` when weights are missing offline, ``ValueError`` /
    ``FileNotFoundError`` for a model name or weights file that does not exist.
    """
    from ..guidance import ClipGuidance, ModelSpec

    specs = [ModelSpec(name, tag) for name, tag in config.clip_models]
    return ClipGuidance(specs, device=pick_device(config.device))


def load_diffusion(config: Config, device: torch.device | None = None):
    """The ``ScoreDistillation`` of ``config.diffusion_model`` with the config's schedule, on
    ``device`` (None: the config's). Raises ``OfflineError`` when a hub model is neither
    cached nor fetchable, ``FileNotFoundError`` for a folder that is not there, ``ImportError``
    (with what to install) without diffusers."""
    from ..guidance.diffusion import diffusers_missing, load_diffusion_model
    from ..guidance.sds import ScoreDistillation
    from ..weights.diffusion_models import resolve_diffusion_model

    missing = diffusers_missing()
    if missing is not None:
        raise ImportError(f"diffusion guidance needs diffusers: {missing}")
    folder = resolve_diffusion_model(config.diffusion_model)
    model = load_diffusion_model(folder, device or pick_device(config.device))
    return ScoreDistillation(
        model,
        guidance_scale=config.guidance_scale,
        t_min=config.sds_t_min,
        t_max=(config.sds_t_max, config.sds_t_max_end),
        weighting=config.sds_weighting,
        view_prompts=config.view_prompts,
    )


@dataclass
class _Run:
    """Everything that changes during a run (and goes into checkpoints)."""

    iteration: int = 0
    laplacian: float = 0.0
    lr_scale: float = 1.0  # halved by every recovery from a non-finite step
    losses: list[float] = field(default_factory=list)
    bad_in_a_row: int = 0


def generate(
    scene: Scene,
    config: Config,
    *,
    on_progress: Callable[[Progress], bool | None] | None = None,
    guidance=None,
    prior: Callable[[str], Sequence[torch.Tensor]] | None = None,
    diffusion=None,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
) -> Result:
    """Optimize the scene's trainable parts toward its prompt(s).

    Args:
        scene: the objects and the prompt.
        config: every setting (see :class:`Config` and its presets).
        on_progress: called every ``config.progress_every`` iterations and at the end; return
            True to stop: the run then returns what it has (``Result.stopped``).
        guidance: a ``ClipGuidance``; by default one is loaded for ``config.clip_models``.
        prior: prompt -> per-model target image embeddings, sampled once (the diffusion
            prior, e.g. ``guidance.PriorTargets``); without it, ``config.prior_checkpoint``
            loads one. The prior loss is active when either is given,
            ``config.prior_weight`` > 0 and CLIP guides the run (the prior's targets are CLIP
            embeddings).
        diffusion: a ``ScoreDistillation`` for ``config.guidance`` "sds" or "clip+sds"; by
            default one is loaded for ``config.diffusion_model``.
        checkpoint_dir: where ``checkpoint.pt`` is written every ``config.checkpoint_every``
            iterations (atomically); with ``resume``, the run continues from it.

    Returns:
        The result. Raises :class:`NumericalError` (with the partial result) when the run
        becomes numerically unstable.
    """
    device = pick_device(config.device)
    prior_active = check_guidance(scene, config, prior_given=prior is not None)
    with _deterministic(config.deterministic, device):
        return _generate(
            scene, config, device, prior_active, on_progress, guidance, prior, diffusion,
            checkpoint_dir, resume,
        )  # fmt: skip


def check_guidance(scene: Scene, config: Config, prior_given: bool = False) -> bool:
    """Whether the prior's term is on (``prior_given``: a prior is passed to ``generate``);
    ValueError, before anything loads, when no term guides the run or score distillation has
    no text to follow. The prior's targets are CLIP embeddings: without CLIP it is off."""
    wanted = config.prior_weight > 0 and (prior_given or bool(config.prior_checkpoint))
    prior_active = wanted and config.uses_clip
    if wanted and not prior_active:
        log.info("guidance %r: the diffusion prior (a CLIP-space term) is off", config.guidance)
    clip_terms = config.uses_clip and (config.clip_weight > 0 or prior_active)
    if config.uses_sds and config.sds_weight <= 0:
        raise ValueError(f"guidance {config.guidance!r} with sds_weight 0: set its weight")
    if not (clip_terms or config.uses_sds):
        raise ValueError("clip_weight is 0 and there is no prior loss: nothing guides the run")
    if config.uses_sds:
        texts = [p for _, (p, _) in _sds_prompts(scene).items()]
        if not all(texts):
            raise ValueError(
                "score distillation follows text: every view set needs a prompt (the scene's, "
                "or an object's own); reference images guide CLIP only"
            )
    return prior_active


@contextlib.contextmanager
def _deterministic(enabled: bool, device: torch.device) -> Iterator[None]:
    """torch's deterministic algorithms for the run, restored after. On the CPU that makes a
    seeded run bit-reproducible (with more than one thread, some reductions otherwise add in
    another order each run, and the optimization amplifies the rounding). On CUDA the backward
    passes of ``grid_sample`` (texture lookups) and of antialiased bicubic ``interpolate``
    (downsampling) have no deterministic kernels and raise in that mode, and MPS has no such
    mode: there it is left off (README: Reproducibility).

    The mode's other half, filling every new tensor with NaN
    (``torch.utils.deterministic.fill_uninitialized_memory``), is off for the run: it only
    makes a read of uninitialized memory reproducible, no kernel of a run makes one (a seeded
    run gives the same bits with or without it), and it costs about 2,000 fills an iteration
    (docs/BENCHMARKS.md)."""
    if not enabled or device.type != "cpu":
        if enabled:
            log.info("runs on %s are not bit-reproducible (README: Reproducibility)", device)
        yield
        return
    before = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only)
        torch.utils.deterministic.fill_uninitialized_memory = fill


def _generate(
    scene: Scene,
    config: Config,
    device: torch.device,
    prior_active: bool,
    on_progress: Callable[[Progress], bool | None] | None,
    guidance,
    prior: Callable[[str], Sequence[torch.Tensor]] | None,
    diffusion,
    checkpoint_dir: str | Path | None,
    resume: bool,
) -> Result:
    """``generate`` once the device is picked and determinism is set."""
    loop = _Loop.start(
        scene, config, device, prior_active, guidance, prior, checkpoint_dir, resume, diffusion
    )
    out_of_memory = False
    try:
        while loop.run.iteration < config.iterations:
            liveness.mark(liveness.OPTIMIZING, loop.run.iteration)
            parts = loop.step()
            if parts is not None and loop.report(parts, on_progress):
                log.info("stopped at iteration %d on request", loop.run.iteration)
                liveness.mark(liveness.FINISHING)
                return loop.result(stopped=True)
    except Exception as error:
        if not is_out_of_memory(error):
            raise
        out_of_memory = True  # handled below, once the traceback and its tensors are released
    if out_of_memory:
        parts = None
        raise loop.out_of_memory()
    liveness.mark(liveness.FINISHING)
    return loop.result()


@dataclass
class _Loop:
    """One run as it goes: the fixed context, the parameters and their optimizer, the run's
    counters, and the last good state that a non-finite step falls back to."""

    ctx: _Context
    params: list[torch.Tensor]
    optimizer: torch.optim.Optimizer
    run: _Run
    checkpoint: Path | None
    good: dict
    good_at: int
    start_iteration: int
    start_s: float
    # The render mesh's neighbours and tangent keys: topology only, computed once a run.
    topology: tuple[torch.Tensor, torch.Tensor] | None = None

    @classmethod
    def start(
        cls,
        scene: Scene,
        config: Config,
        device: torch.device,
        prior_active: bool,
        guidance,
        prior: Callable[[str], Sequence[torch.Tensor]] | None,
        checkpoint_dir: str | Path | None,
        resume: bool,
        diffusion=None,
    ) -> _Loop:
        """The parameters, the optimizer and the context of a run (resumed from
        ``checkpoint_dir`` with ``resume``); ``diffusion`` as for ``generate``."""
        if guidance is None and config.uses_clip:
            guidance = load_guidance(config)
        if diffusion is None and config.uses_sds:
            diffusion = load_diffusion(config, device)
        liveness.mark(liveness.PREPARING)
        rng = np.random.default_rng(config.seed)
        generator = torch.Generator().manual_seed(config.seed)
        states = [ObjectState.build(obj, config, device, rng) for obj in scene.objects]
        params = [p for s in states for p in s.parameters()]
        optimizer = torch.optim.Adam(params, lr=config.lr)
        run = _Run(laplacian=config.laplacian_start)
        checkpoint = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir else None
        if resume and checkpoint is not None and checkpoint.exists():
            _restore(load_checkpoint(checkpoint), params, optimizer, generator, run, states)
            log.info("resumed from %s at iteration %d", checkpoint, run.iteration)
        liveness.mark(liveness.PREPARING)
        centre, radius = scene.bounding_sphere()
        # Without the high-resolution step (an ablation), views render at the guidance's input
        # size.
        sizes = [*guidance.input_sizes] if config.uses_clip else []
        sizes += [diffusion.model.resolution] if config.uses_sds else []
        res = config.render_res if config.high_res else max(sizes)
        ctx = _Context(
            scene, states, config, guidance, generator, device, res, centre, radius,
            _prior_targets(scene, config, guidance, device, prior) if prior_active else {},
            _objectives(scene, config, guidance) if config.uses_clip and config.clip_weight else {},
            diffusion if config.uses_sds else None,
            _sds_prompts(scene) if config.uses_sds else {},
            noise_generator=None if device.type == "cpu" else torch.Generator(device=device),
        )  # fmt: skip
        good = _snapshot(params, optimizer)
        return cls(
            ctx, params, optimizer, run, checkpoint, good, run.iteration, run.iteration,
            time.perf_counter(),
        )  # fmt: skip

    def results(self) -> list[ObjectResult]:
        return [_object_result(s, self.ctx.config) for s in self.ctx.states]

    def result(self, stopped: bool = False) -> Result:
        return Result(self.results(), self.run.losses, self.run.iteration, stopped=stopped)

    def step(self) -> dict[str, torch.Tensor] | None:
        """One iteration: its loss terms, or None when the step went non-finite and was
        undone (:class:`NumericalError` after ``MAX_BAD_STEPS`` in a row)."""
        ctx, run, config = self.ctx, self.run, self.ctx.config
        it = run.iteration
        for group in self.optimizer.param_groups:
            group["lr"] = config.lr * run.lr_scale * lr_factor(it, config.lr_decay)
        # The schedule's weight for this iteration; kept only once the step is: a step undone
        # and taken again decays the weight once, not twice.
        laplacian = laplacian_weight(
            run.laplacian, it, config.laplacian_min, config.laplacian_decay
        )
        mesh = scene_mesh(ctx.states, config)
        if self.topology is None:
            self.topology = (
                edge_neighbours(mesh.tris),
                tangent_groups(mesh.tris, mesh.uvs, mesh.uv_faces),
            )
        mesh.neighbours, mesh.tangent_groups = self.topology
        parts = _losses(ctx, mesh, it, laplacian)
        loss = sum(parts.values())
        self.optimizer.zero_grad(set_to_none=True)
        # Stepped before the loss is looked at, even when it is not finite (the step is then
        # undone below): on a GPU, reading the loss first would wait for the forward pass
        # before the backward could be queued. One host sync an iteration, here.
        loss.backward()
        for s in ctx.states:
            s.note_seen()
        self.optimizer.step()
        for s in ctx.states:
            s.clamp_maps()
        loss_value, params_finite = _read_step(loss, self.params)
        if not (math.isfinite(loss_value) and params_finite):
            self._undo(it, "loss" if not math.isfinite(loss_value) else "parameters")
            return None
        run.bad_in_a_row = 0
        run.laplacian = laplacian
        run.losses.append(loss_value)
        run.iteration += 1
        # The checkpoint before the report: a run stopped from the callback can resume here.
        every = config.checkpoint_every
        if self.checkpoint is not None and every and run.iteration % every == 0:
            state = _checkpoint_state(self.params, self.optimizer, ctx.generator, run, ctx.states)
            save_checkpoint(self.checkpoint, state)
        return parts

    def _undo(self, it: int, what: str) -> None:
        """Back to the last good state at a halved learning rate, or the end of the run."""
        run = self.run
        run.bad_in_a_row += 1
        run.lr_scale *= 0.5
        _load_snapshot(self.good, self.params, self.optimizer)
        log.warning(
            "iteration %d: non-finite %s; restored the last good state, learning rate "
            "halved (x%.3g)",
            it,
            what,
            run.lr_scale,
        )
        if run.bad_in_a_row >= MAX_BAD_STEPS:
            raise NumericalError(
                f"the optimization became numerically unstable: {MAX_BAD_STEPS} non-finite "
                f"steps in a row at iteration {it}; the result holds the last good state (try "
                "a lower learning rate)",
                self.result(stopped=True),
            )

    def report(
        self, parts: dict[str, torch.Tensor], on_progress: Callable[[Progress], bool | None] | None
    ) -> bool:
        """Every ``progress_every`` iterations and at the end: keep the state as the last
        good one and call ``on_progress``; True when it asks to stop."""
        config, done = self.ctx.config, self.run.iteration
        if done % config.progress_every != 0 and done != config.iterations:
            return False
        self.good, self.good_at = _snapshot(self.params, self.optimizer), done
        if on_progress is None:
            return False
        elapsed = time.perf_counter() - self.start_s
        rate = elapsed / max(1, done - self.start_iteration)
        progress = Progress(
            done,
            config.iterations,
            self.run.losses[-1],
            _values(parts),
            elapsed,
            rate * (config.iterations - done),
            self.results,
        )
        return bool(on_progress(progress))

    def out_of_memory(self) -> OutOfMemory:
        """The error that ends a run out of device memory, with the last good state."""
        device, config = self.ctx.device, self.ctx.config
        if device.type == "cuda":
            torch.cuda.empty_cache()
        _load_snapshot(self.good, self.params, self.optimizer)
        message = out_of_memory_message(device, config.batch, self.ctx.res)
        log.error("iteration %d: %s", self.run.iteration, message)
        good_at = self.good_at
        return OutOfMemory(
            message, Result(self.results(), self.run.losses[:good_at], good_at, stopped=True)
        )


def _prior_targets(
    scene: Scene,
    config: Config,
    guidance,
    device: torch.device,
    prior: Callable[[str], Sequence[torch.Tensor]] | None,
) -> dict[str, list[torch.Tensor]]:
    """Prompt -> the prior's target embeddings, for the scene's prompt and the objects' own;
    the prior of ``config.prior_checkpoint`` when none is given."""
    if prior is None:
        prior = load_prior(config, guidance, device)
    prompts = {scene.prompt} | {o.prompt for o in scene.objects if o.prompt}
    return {p: list(prior(p)) for p in prompts if p.strip()}


def _objectives(scene: Scene, config: Config, guidance) -> dict[str | None, Objective]:
    """What each set of views is scored against, embedded once: None -> the scene's views
    (its prompt, images, negatives); an object's name -> the views framed on it, for each
    object with targets of its own. Those views pull toward the object's prompt and images,
    or the scene's where it has none (an object with negatives alone), and are pushed from
    the object's negatives only: each object's targets reach its own views and no others."""
    from ..guidance import embed_objective

    margin = config.negative_margin
    objectives = {None: embed_objective(
        guidance, scene.prompt, scene.images, scene.negatives, margin=margin
    )}  # fmt: skip
    for obj in scene.objects:
        if not obj.has_own_targets:
            continue
        own = bool(obj.prompt or obj.images)
        prompt, images = (obj.prompt, obj.images) if own else (scene.prompt, scene.images)
        objectives[obj.name] = embed_objective(
            guidance, prompt, images, obj.negatives, margin=margin
        )
    for name, objective in objectives.items():
        where = "the scene's views" if name is None else f"the views of {name!r}"
        log.info("%s: %s", where, objective.describe())
    return objectives


def _sds_prompts(scene: Scene) -> dict[str | None, tuple[str, str]]:
    """(prompt, negative prompt) of each view set score distillation scores, keyed as
    ``_objectives``: an object with targets of its own has its prompt (else the scene's) and
    its own text negatives; the negatives' texts, joined, are the unconditional branch's
    prompt ("" for none). Image targets guide CLIP only."""

    def negative(targets) -> str:
        return ", ".join(t.text for t in targets if t.text)

    prompts = {None: (scene.prompt, negative(scene.negatives))}
    for obj in scene.objects:
        if obj.has_own_targets:
            prompts[obj.name] = (obj.prompt or scene.prompt, negative(obj.negatives))
    return prompts


@dataclass
class _Context:
    """What stays fixed during a run and every iteration needs."""

    scene: Scene
    states: list[ObjectState]
    config: Config
    guidance: object
    generator: torch.Generator
    device: torch.device
    res: int  # render resolution
    centre: np.ndarray  # the scene's bounding sphere
    radius: float
    prior_targets: dict[str, list[torch.Tensor]]
    # None -> the scene's views; an object's name -> its framed views (``_objectives``).
    objectives: dict[str | None, Objective]
    # Score distillation (a ``ScoreDistillation``), and (prompt, negative prompt) of each
    # view set, keyed as ``objectives`` (``_sds_prompts``); None and {} without it.
    diffusion: object
    sds_prompts: dict[str | None, tuple[str, str]]
    # Off the CPU, the backgrounds' white noise is drawn on the device (a [k,3,H,W] draw on the
    # host, and its copy, would cost more than the render), reseeded from ``generator`` for
    # every batch, so runs still resume exactly from the CPU generator's state.
    noise_generator: torch.Generator | None = None


def _losses(ctx: _Context, mesh, it: int, laplacian: float) -> dict[str, torch.Tensor]:
    """The loss terms of one iteration."""
    scene, states, config, guidance = ctx.scene, ctx.states, ctx.config, ctx.guidance
    prior_targets = ctx.prior_targets
    # Grey views give only the shape a gradient: the reference renders them only while some
    # mesh trains its vertices.
    shapes_move = any(s.control.requires_grad for s in states)
    early = shapes_move and it < config.untextured_until * config.iterations

    def views(centre, radius, n):
        return _render_views(ctx, mesh, centre, radius, n, early)

    parts = {}

    def score(views: tuple[torch.Tensor, Cameras], name: str | None, prompt: str | None) -> None:
        """The CLIP term (``ctx.objectives[name]``) and the prior's (``prompt``'s targets) of
        one batch of views (images [n,res,res,3], their CPU cameras), both scored on one
        encoding of it: half the encoder's compute and activation memory of one encoding a term, and
        the two terms' gradients meet in its one graph; and the score distillation term."""
        images, cameras = views
        suffix = "" if name is None else f":{name}"
        if ctx.diffusion is not None:
            text, negative = ctx.sds_prompts[name]
            parts["sds" + suffix] = config.sds_weight * ctx.diffusion.loss(
                images, text, negative, view_angles(cameras), it / max(config.iterations, 1),
                ctx.generator,
            )  # fmt: skip
        clip, prior = name in ctx.objectives, prompt in prior_targets
        if not (clip or prior):
            return
        embeddings = guidance.encode_images(images)
        if clip:
            parts["clip" + suffix] = config.clip_weight * guidance.loss(
                images, objective=ctx.objectives[name], image_embeddings=embeddings
            )
        if prior:
            parts["prior" + suffix] = config.prior_weight * guidance.loss(
                images, targets=prior_targets[prompt], image_embeddings=embeddings
            )

    score(views(ctx.centre, ctx.radius, config.batch), None, scene.prompt)
    for state in states:
        if not state.obj.has_own_targets:
            continue
        prompt = state.obj.prompt
        with torch.no_grad():
            points = state.rendered_points()[0][state.face_vertices]
            low, high = points.min(0).values, points.max(0).values
            own_centre = ((low + high) / 2).cpu().numpy()
            own_radius = float((points - (low + high) / 2).norm(dim=1).max())
        own = views(own_centre, own_radius, config.object_views or config.batch)
        score(own, state.obj.name, prompt)
    # Each moving mesh's term (in its unit-size frame), summed as the reference sums them.
    lap = [s.laplacian(s.control) for s in states if s.control.requires_grad]
    if lap:
        parts["laplacian"] = laplacian * torch.stack(lap).sum()
    return parts


def training_cameras(
    config: Config,
    n: int,
    generator: torch.Generator,
    centre: np.ndarray,
    radius: float,
) -> tuple[Cameras, torch.Tensor]:
    """n random training views framed on (centre [3], radius) and their light positions
    [n,3] (CPU): the paper's cameras through ``config.lens``, moved by the repositioning when
    it is on, lit from around the direction from the object to each camera (as the
    reference's light)."""
    cameras = sample_cameras(
        n,
        generator=generator,
        centre=tuple(float(c) for c in centre),
        radius=radius,
        elevation_max_deg=config.elevation_max_deg,
        elevation_beta=config.elevation_beta,
        fov=config.fov_deg,
        distance=config.distance,
        lens=config.lens,
    )
    if config.reposition:
        # The object moves, not the camera's aim: seen from the moved cameras.
        limit = config.reposition_limit * config.distance[0] * radius
        cameras = shift_cameras(cameras, reposition_shifts(n, generator, limit))
    centre_t = torch.as_tensor(np.asarray(centre, dtype=np.float64))
    return cameras, light_directions(cameras, generator, centre_t)


def _render_views(
    ctx: _Context, mesh, centre, radius, n: int, early: bool
) -> tuple[torch.Tensor, Cameras]:
    """Render n augmented views framed on (centre, radius): [n,res,res,3], and their cameras
    as drawn, on the CPU (reading them there costs the device no sync). All randomness comes
    from the run's generator (on the CPU), so runs are reproducible and resumable."""
    config, generator, device, res = ctx.config, ctx.generator, ctx.device, ctx.res
    drawn, lights = training_cameras(config, n, generator, centre, radius)
    cameras, lights = drawn.to(device), lights.to(device)
    if config.backgrounds:
        noise = ctx.noise_generator
        if noise is not None:
            noise.manual_seed(int(torch.randint(2**62, (), generator=generator)))
        background = random_backgrounds(
            n,
            res,
            res,
            generator,
            style=config.background_style,
            noise_generator=noise,
            device=device,
        )
    else:
        background = torch.ones(1, res, res, 3, device=device)
    textured = None
    if early:
        textured = torch.arange(n, device=device) < n // 2  # the reference's first half textured
    image = render(
        mesh,
        cameras,
        res,
        background,
        light_pos=lights,
        layers=config.layers,
        textured=textured,
        filter=config.texture_filter,
        ambient=config.ambient,
    ).image
    return image, drawn


def load_prior(config: Config, guidance, device: torch.device | None = None):
    """The diffusion prior of ``config.prior_checkpoint`` (a published prior's name, such as
    the paper preset's ``paper``, or a file) as prompt -> targets (a ``PriorTargets``), on
    ``device`` (None: the config's).

    Checked cheapest first, before anything is sampled or written: ``ValueError`` when the
    guidance lacks ``config.prior_model``; ``OfflineError`` when a named prior is neither
    cached nor fetchable; ``FileNotFoundError`` for a path with no file.
    """
    from ..guidance import DiffusionPrior, PriorTargets
    from ..guidance.prior_targets import prior_member
    from ..weights.prior import resolve_prior

    device = pick_device(config.device) if device is None else device
    prior_member(config.prior_model, guidance)
    liveness.mark(liveness.LOADING_MODEL)
    path = resolve_prior(config.prior_checkpoint)
    prior = DiffusionPrior.from_checkpoint(path, map_location=device).to(device).eval()
    return PriorTargets(
        prior,
        config.prior_model,
        guidance,
        steps=config.prior_steps,
        cond_scale=config.prior_cond_scale,
        seed=config.seed,
        prior_id=f"{path.resolve()}:{path.stat().st_size}",
    )


def _object_result(state: ObjectState, config: Config) -> ObjectResult:
    """The state in object coordinates. What did not train comes back as the user gave it:
    an object whose vertices stay is its own mesh, bit for bit; a map that stays is the
    user's own array."""
    obj = state.obj
    with torch.no_grad():
        _, normals = state.rendered_points(world=False)
        albedo, normal_map = state.result_maps(config)

    def array(kept: np.ndarray | None, rendered: torch.Tensor, trains: bool) -> np.ndarray:
        if kept is not None and not trains:
            return np.array(kept, dtype=np.float64)
        return rendered.detach().cpu().numpy().astype(np.float64)

    return ObjectResult(
        name=obj.name,
        vertices=state.object_points(),
        normals=normals.cpu().numpy().astype(np.float64),
        faces=state.faces.cpu().numpy(),
        uvs=state.uvs.cpu().numpy().astype(np.float64),
        uv_faces=state.uv_faces.cpu().numpy(),
        control_vertices=state.object_vertices(),
        albedo=array(obj.albedo, albedo, "texture" in obj.trainable),
        normal_map=array(obj.normal_map, normal_map, "normal_map" in obj.trainable),
    )


def _read_step(loss: torch.Tensor, params: list[torch.Tensor]) -> tuple[float, bool]:
    """The loss and whether every parameter is finite, read back in one transfer."""
    with torch.no_grad():
        finite = torch.stack([torch.isfinite(p).all() for p in params]).all()
        loss_value, all_finite = torch.stack([loss.detach().float(), finite.float()]).tolist()
    return loss_value, all_finite == 1.0


def _values(parts: dict[str, torch.Tensor]) -> dict[str, float]:
    """The loss terms as floats, read back in one transfer."""
    with torch.no_grad():
        values = torch.stack([v.detach().float() for v in parts.values()]).tolist()
    return dict(zip(parts, values, strict=True))


def _snapshot(params, optimizer) -> dict:
    return {
        "params": [p.detach().clone() for p in params],
        "optimizer": copy.deepcopy(optimizer.state_dict()),
    }


def _load_snapshot(snapshot, params, optimizer) -> None:
    with torch.no_grad():
        for p, saved in zip(params, snapshot["params"], strict=True):
            p.copy_(saved)
    optimizer.load_state_dict(copy.deepcopy(snapshot["optimizer"]))


def _checkpoint_state(params, optimizer, generator, run: _Run, states: list[ObjectState]) -> dict:
    return {
        "params": [p.detach().cpu() for p in params],
        # Which texels of the trainable maps some gradient reached, object by object.
        "seen": [[m.cpu() for m in s.seen_masks()] for s in states],
        "optimizer": optimizer.state_dict(),
        "generator": generator.get_state(),
        "iteration": run.iteration,
        "laplacian": run.laplacian,
        "lr_scale": run.lr_scale,
        "losses": list(run.losses),
        "bad_in_a_row": run.bad_in_a_row,
    }


def _restore(
    state: dict, params, optimizer, generator, run: _Run, states: list[ObjectState]
) -> None:
    if len(state["params"]) != len(params):
        raise ValueError("the checkpoint does not match this scene (different parameters)")
    seen = state.get("seen")
    if seen is not None and len(seen) != len(states):
        raise ValueError("the checkpoint does not match this scene (different objects)")
    if seen is None:
        log.info("the checkpoint keeps no seen masks: every texel counts as seen")
    for index, s in enumerate(states):
        s.restore_seen(None if seen is None else seen[index])
    with torch.no_grad():
        for p, saved in zip(params, state["params"], strict=True):
            if p.shape != saved.shape:
                raise ValueError("the checkpoint does not match this scene (different shapes)")
            p.copy_(saved.to(p.device))
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["generator"])
    run.iteration = int(state["iteration"])
    run.laplacian = float(state["laplacian"])
    run.lr_scale = float(state["lr_scale"])
    run.losses = [float(x) for x in state["losses"]]
    run.bad_in_a_row = int(state["bad_in_a_row"])
