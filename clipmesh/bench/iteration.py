"""One optimizer iteration against CLIP's own forward and backward on the same batch.

Everything beyond the CLIP image encoder's forward and backward (rendering, augmentation
sampling, the Laplacian, Adam, clamping) is overhead; ``overhead_ratio`` is iteration time over
CLIP time, measured in the same run: CLIP's step is timed between the optimizer's
iterations, so that each ratio compares two times of the same few seconds. The CLIP model has
random weights: only time matters. So has the diffusion prior with ``prior="random"``: one of
the published prior's shape (or ``prior_network``'s) for the CLIP model's embeddings, so that
a run with the prior term is timed with no weights to fetch.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import tempfile
import time

import torch

from ..guidance import ClipGuidance, DiffusionPrior, ModelSpec, PriorConfig, PriorTargets
from ..optim.config import preset
from ..optim.loop import generate, pick_device
from ..scene import Scene, template_sphere
from .timing import peak_memory_mb, reset_peak_memory, synchronize, timed_seconds


def run(
    preset_name: str = "draft",
    iterations: int = 6,
    model: str = "ViT-B-32",
    device: str = "auto",
    repeats: int = 1,
    deterministic: bool = True,
    overrides: dict | None = None,
    prior: str | None = None,
    prior_network: PriorConfig | None = None,
) -> dict:
    """Time ``iterations`` iterations of the preset (the first is warm-up) and, after each,
    ``repeats`` of CLIP's steps; returns JSON. ``overhead_ratio`` is the median of each
    iteration's time over the CLIP steps timed right after it.

    ``overrides``: Config fields set over the preset's (the device check's dry run shrinks the
    batch and the resolutions with them). ``prior``: None times the run without the prior
    term whatever the preset says (nothing to fetch); ``"random"`` with a random prior of
    ``prior_network``'s shape (default the published prior's), its target sampled before the
    timed iterations; a published prior's name or a checkpoint file as
    ``Config.prior_checkpoint``.
    """
    if iterations < 2:  # the first is the warm-up
        raise ValueError(f"the benchmark needs at least 2 iterations, got {iterations}")
    dev = pick_device(device)
    guidance = ClipGuidance([ModelSpec(model, None)], device=dev)
    checkpoint = None if prior in (None, "random") else prior
    config = preset(
        preset_name,
        iterations=iterations,
        progress_every=1,
        checkpoint_every=0,
        device=str(dev),
        deterministic=deterministic,
        **{**(overrides or {}), "prior_checkpoint": checkpoint},
    )
    size = guidance.input_sizes[0]
    images = torch.rand(config.batch, size, size, 3, device=dev, requires_grad=True)

    def clip_step() -> None:
        guidance.loss(images, ["a red chair"]).backward()

    # CLIP's step is timed between iterations, in the progress callback, so that each pair
    # of times comes from the same few seconds of the machine: a VM whose speed wanders by
    # 20 % between the start and the end of a benchmark leaves their ratio as it is.
    marks: list[tuple[float, float]] = []  # (an iteration's end, its callback's end)
    clip_times: list[float] = []

    def between_iterations(progress) -> None:
        synchronize(dev)
        end = time.perf_counter()
        if marks:  # the first iteration is the warm-up, its callback CLIP's
            clip_times.extend(timed_seconds(clip_step, repeats, device=dev))
        else:
            clip_step()
        synchronize(dev)
        marks.append((end, time.perf_counter()))

    reset_peak_memory(dev)
    with tempfile.TemporaryDirectory(prefix="clipmesh-bench-prior-") as cache:
        targets = None
        if prior == "random":
            targets = _random_prior(guidance, config, prior_network, cache)
        generate(
            Scene([template_sphere()], "a red chair"),
            config,
            guidance=guidance,
            prior=targets,
            on_progress=between_iterations,
        )
    peak = peak_memory_mb(dev)
    # Each steady iteration runs from the end of one callback to the start of the next.
    iteration_times = [end - start for (_, start), (end, _) in itertools.pairwise(marks)]
    per_iteration = statistics.median(iteration_times)
    clip_s = statistics.median(clip_times)
    # Each iteration over the CLIP steps timed right after it.
    ratios = [
        t / statistics.median(clip_times[i * repeats : (i + 1) * repeats])
        for i, t in enumerate(iteration_times)
    ]
    result = {
        "benchmark": "iteration",
        "preset": preset_name,
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "deterministic": deterministic,
        "batch": config.batch,
        "render_res": config.render_res,
        "texture_res": config.texture_res,
        "clip": model,
        "prior": prior,
        "iteration_ms": round(1e3 * per_iteration, 1),
        "clip_ms": round(1e3 * clip_s, 1),
        "overhead_ratio": round(statistics.median(ratios), 3),
        "overhead_ratios": [round(r, 3) for r in ratios],
        "clip_share": round(clip_s / per_iteration, 3),
    }
    if peak is not None:
        result["peak_mem_mb"] = peak
    return result


def _random_prior(
    guidance: ClipGuidance, config, network: PriorConfig | None, cache_dir: str
) -> PriorTargets:
    """Prompt -> targets from a prior of random weights for the guidance's first model: the
    shape of ``network`` (default the published prior's) at that model's embedding width,
    sampled as ``config`` says (its steps, seed), cached in ``cache_dir``."""
    width = guidance.encode_text("a red chair")[0].shape[-1]
    shape = dataclasses.asdict(network or PriorConfig())
    shape.pop("rotary_dim", None)  # derived from the width when left out
    shape.pop("image_embed_scale", None)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        prior = DiffusionPrior(PriorConfig(**{**shape, "dim": width}))
    return PriorTargets(
        prior.to(guidance.device).eval(),
        guidance.names[0],
        guidance,
        steps=config.prior_steps,
        cond_scale=config.prior_cond_scale,
        seed=config.seed,
        cache_dir=cache_dir,
        prior_id="random",
    )
