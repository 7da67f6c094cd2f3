"""The steps of the device check, each a function of a :class:`Plan` returning JSON-ready data.

A GPU machine is lent now and then, for minutes, bare: every figure the project needs from it
comes out of one call. So each step is independent (one that fails is recorded, with its error,
and the next runs), and the report is written after every step (a call cut off at its time
limit still returns what it had). :data:`DRY_RUN` and :data:`DEVICE_RUN` are the two plans: the
same steps, tiny on the CPU here (a test in the suite, so the script cannot rot between loans),
full size on CUDA there.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]  # the source tree the check runs from

#: The report's file name under the output folder.
REPORT_NAME = "device_check.json"


@dataclass(frozen=True)
class Plan:
    """What to run, and at which sizes.

    Attributes:
        device: the device under test ("cuda"; "cpu" in the dry run).
        dry_run: tiny sizes; steps that need CUDA say they were skipped.
        raster: ``bench raster`` cases, name -> keyword arguments of ``bench.raster.run``.
        iteration: ``bench iteration`` cases, name -> (preset, Config overrides).
        iterations: optimizer iterations timed per iteration case (the first is warm-up).
        clip: the open_clip model the iteration and raster benchmarks time (random weights).
        subdivision: keyword arguments of ``bench.subdivision.run``.
        clip_precision: keyword arguments of ``bench.precision.run`` (views, res).
        prior: keyword arguments of ``bench.prior.run``.
        prior_network: ``PriorConfig`` fields of the prior timed (None: the published
            ViT-B/32 prior's size; the dry run's is small).
        versus: keyword arguments of ``versus_nvdiffrast.run``.
        equivalence_small: the equivalence module's small sizes.
        pytest_timeout_s: the CUDA-marked tests' time limit.
    """

    device: str
    dry_run: bool
    raster: dict[str, dict] = field(default_factory=dict)
    iteration: dict[str, tuple[str, dict]] = field(default_factory=dict)
    iterations: int = 8
    clip: str = "ViT-B-32"
    subdivision: dict = field(default_factory=dict)
    clip_precision: dict = field(default_factory=dict)
    prior: dict = field(default_factory=dict)
    prior_network: dict | None = None
    versus: dict = field(default_factory=dict)
    equivalence_small: bool = False
    pytest_timeout_s: float = 150.0


DEVICE_RUN = Plan(
    device="cuda",
    dry_run=False,
    # The draft and paper presets' render sizes (optim/config.py): views, resolution, maps.
    raster={
        "draft": {"views": 4, "res": 224, "map_res": 256, "vs_clip": "ViT-B-32"},
        "paper": {"views": 25, "res": 512, "map_res": 512, "vs_clip": "ViT-B-32"},
    },
    iteration={"paper": ("paper", {}), "draft": ("draft", {})},
    iterations=8,
    subdivision={"repeats": 30, "large_segments": 250},
    clip_precision={"views": 4, "res": 224},
    prior={"ddim_steps": 50},
    versus={"views": 25, "res": 512, "map_res": 512, "level": 2, "repeats": 5},
)

_TINY = {"batch": 2, "render_res": 64, "texture_res": 64}
DRY_RUN = Plan(
    device="cpu",
    dry_run=True,
    raster={"draft": {"views": 2, "res": 64, "map_res": 64, "level": 0, "repeats": 1}},
    iteration={"paper": ("paper", {**_TINY, "prior_steps": 2}), "draft": ("draft", _TINY)},
    iterations=3,
    clip="offline-shapes",
    subdivision={"repeats": 2, "large_segments": 30},
    clip_precision={"views": 2, "res": 64},
    prior={"ddim_steps": 2},
    prior_network={"dim": 64, "depth": 2, "heads": 2, "timesteps": 50},
    versus={"views": 2, "res": 32, "map_res": 32, "level": 0, "repeats": 1},
    equivalence_small=True,
    pytest_timeout_s=120.0,
)


class Skipped(Exception):
    """A step that cannot run here (no CUDA, no nvdiffrast): recorded, not a failure."""


# --- the steps ----------------------------------------------------------------------------------


def environment(plan: Plan) -> dict:
    """Versions, the card and its driver: what every other figure was measured on."""
    import numpy
    import torch

    info: dict = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "numpy": numpy.__version__,
        "cuda_available": torch.cuda.is_available(),
        "device": plan.device,
    }
    for name in ("open_clip", "xatlas", "scipy", "igl", "nvdiffrast"):
        try:
            module = importlib.import_module(name)
        except Exception as error:  # a missing wheel is a figure too
            info[name] = f"missing ({type(error).__name__}: {error})"
        else:
            info[name] = str(getattr(module, "__version__", "present"))
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(
            gpu=torch.cuda.get_device_name(0),
            capability=f"{props.major}.{props.minor}",
            gpu_memory_gib=round(props.total_memory / 2**30, 1),
            multiprocessors=props.multi_processor_count,
        )
    smi = shutil.which("nvidia-smi")
    if smi:
        query = [smi, "--query-gpu=name,driver_version", "--format=csv,noheader"]
        done = subprocess.run(query, capture_output=True, text=True, timeout=30, check=False)
        info["nvidia_smi"] = done.stdout.strip() or done.stderr.strip()
    if plan.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"torch {torch.__version__} sees no CUDA device: {info}")
    return info


def equivalence(plan: Plan) -> dict:
    """The CPU float64 reference against the device, each check within its named tolerance."""
    import torch

    from . import equivalence as module

    return module.run(
        device=plan.device,
        reference_device="cpu",
        reference_dtype=torch.float64,
        small=plan.equivalence_small,
    )


_SUMMARY = re.compile(r"(\d+) (passed|failed|skipped|deselected|errors?|xfailed|xpassed)")


def cuda_tests(plan: Plan) -> dict:
    """``pytest -m cuda``: the suite's tests that run on CUDA (device-parametrized cases)."""
    if plan.dry_run:
        # Nothing is CUDA-marked here; collecting proves the selection and the markers hold.
        args = ["-m", "cuda", "--collect-only", "-q"]
    else:
        args = ["-m", "cuda", "-q", "-rfE"]
    command = [
        sys.executable, "-m", "pytest", *args, "-p", "no:cacheprovider",
        "--continue-on-collection-errors", "--ignore", str(ROOT / "tests" / "blender"),
        str(ROOT / "tests"),
    ]  # fmt: skip
    start = time.perf_counter()
    done = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=plan.pytest_timeout_s,
        cwd=ROOT,
        check=False,
    )
    lines = (done.stdout + done.stderr).strip().splitlines()
    counts = {kind.rstrip("s"): int(n) for n, kind in _SUMMARY.findall("\n".join(lines[-3:]))}
    failures = [line for line in lines if line.startswith(("FAILED", "ERROR"))]
    result = {
        "exit_code": done.returncode,
        "counts": counts,
        "failures": failures[:40],
        "seconds": round(time.perf_counter() - start, 1),
        "tail": lines[-15:],
    }
    # 5: nothing selected, which is right where no CUDA device exists.
    acceptable = (0, 5) if plan.dry_run else (0,)
    if done.returncode not in acceptable:
        raise StepFailed(f"pytest exited {done.returncode}", result)
    return result


def iteration(plan: Plan) -> dict:
    """``bench iteration`` per preset: ms per iteration, CLIP's share, peak GPU memory."""
    from ..bench import iteration as bench
    from ..guidance.prior import PriorConfig
    from ..optim.config import preset as preset_config

    network = PriorConfig(**plan.prior_network) if plan.prior_network else None
    results = {}
    for name, (preset, overrides) in plan.iteration.items():
        # A preset with the prior term (the paper's) is timed with it, on random weights.
        with_prior = preset_config(preset).prior_checkpoint is not None
        results[name] = bench.run(
            preset,
            plan.iterations,
            plan.clip,
            plan.device,
            overrides=overrides,
            prior="random" if with_prior else None,
            prior_network=network,
        )
    return results


def clip_precision(plan: Plan) -> dict:
    """``bench precision``: CLIP's bfloat16 (the CUDA default) and float16 (the reference's
    OpenAI weights) against float32 on the same renders, embeddings and gradients."""
    from ..bench import precision as bench

    return bench.run(plan.clip, device=plan.device, **plan.clip_precision)


def raster(plan: Plan) -> dict:
    """``bench raster`` per preset size: render forward/backward against the CLIP encoder."""
    from ..bench import raster as bench

    return {name: bench.run(device=plan.device, **kwargs) for name, kwargs in plan.raster.items()}


def subdivision(plan: Plan) -> dict:
    """``bench subdivision`` on the device: the limit operator's build and apply times."""
    from ..bench import subdivision as bench

    return bench.run(device=plan.device, **plan.subdivision)


def prior(plan: Plan) -> dict:
    """``bench prior`` on the device: full ancestral sampling against DDIM."""
    from ..bench import prior as bench
    from ..guidance.prior import PriorConfig

    network = PriorConfig(**plan.prior_network) if plan.prior_network else None
    return bench.run(device=plan.device, config=network, **plan.prior)


def versus_nvdiffrast(plan: Plan) -> dict:
    """Our four primitives against nvdiffrast's on the same scene, forward + backward."""
    from . import versus_nvdiffrast as module

    if plan.device != "cuda":
        from . import stand_in_nvdiffrast as dr

        result = module.run(dr, device=plan.device, **plan.versus)
        result["note"] = "dry run: a CPU stand-in built on our own primitives plays nvdiffrast"
        return result
    try:
        import nvdiffrast.torch as dr
    except ImportError as error:
        raise Skipped(f"nvdiffrast is not importable ({error}): carry the wheels") from error
    return module.run(dr, device=plan.device, **plan.versus)


def host_syncs(plan: Plan) -> dict:
    """Host synchronisations per optimizer iteration: the operations that would make a GPU
    wait, counted at torch's dispatcher (any device, per line of the engine), and on CUDA the
    synchronisations its sync debug mode reports."""
    import torch

    result = {"sync_points": _count_iteration_syncs(plan)}
    if plan.device == "cuda":
        torch.cuda.set_sync_debug_mode("warn")
        try:
            result["cuda_debug_mode"] = warnings_per_report(
                lambda report: _draft_run(plan, 4, report), "synchroniz"
            )
        finally:
            torch.cuda.set_sync_debug_mode(0)
    return result


def warnings_per_report(run: Callable[[Callable], object], keyword: str) -> dict:
    """The warnings containing ``keyword`` (lower case) that ``run(report)`` raises between
    its first and its last call of ``report(progress)``, per interval between two calls."""
    marks: list[int] = []
    with _warnings() as caught:
        run(lambda progress: marks.append(len(caught)))
    counted = caught[marks[0] : marks[-1]] if marks else []
    messages = [str(w.message) for w in counted if keyword in str(w.message).lower()]
    iterations = max(1, len(marks) - 1)
    return {
        "iterations": iterations,
        "per_iteration": round(len(messages) / iterations, 1),
        "kinds": _tally(messages),
    }


def nondeterministic_ops(plan: Plan) -> dict:
    """The operations without a deterministic kernel on the device, met in an iteration."""
    import torch

    before = torch.are_deterministic_algorithms_enabled()
    with _warnings() as caught:
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            _draft_run(plan, 3)
        finally:
            torch.use_deterministic_algorithms(before)
    found = [str(w.message).split("\n")[0] for w in caught if "determinis" in str(w.message)]
    return {"ops": _tally(found)}


# --- running them -------------------------------------------------------------------------------


class StepFailed(RuntimeError):
    """A step that ran but did not pass; ``result`` is what it measured."""

    def __init__(self, message: str, result: dict) -> None:
        super().__init__(message)
        self.result = result


# nvdiffrast last: its first use compiles its CUDA plugin (minutes), so a call that runs out of
# time there has every other figure already written.
STEPS: dict[str, Callable[[Plan], dict]] = {
    "environment": environment,
    "equivalence": equivalence,
    "cuda_tests": cuda_tests,
    "iteration": iteration,
    "clip_precision": clip_precision,
    "raster": raster,
    "subdivision": subdivision,
    "prior": prior,
    "host_syncs": host_syncs,
    "nondeterministic_ops": nondeterministic_ops,
    "versus_nvdiffrast": versus_nvdiffrast,
}


def run_all(plan: Plan, out_dir: Path, only: list[str] | None = None) -> dict:
    """Run every step (or ``only`` those), writing the report to ``out_dir`` after each."""
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict = {"plan": asdict(plan), "steps": {}, "started": time.strftime("%FT%T%z")}
    for name, step in STEPS.items():
        if only and name not in only:
            continue
        log.info("device check: %s ...", name)
        start = time.perf_counter()
        entry: dict
        try:
            entry = {"status": "ok", "result": step(plan)}
        except Skipped as reason:
            entry = {"status": "skipped", "reason": str(reason)}
        except StepFailed as failed:
            entry = {"status": "failed", "error": str(failed), "result": failed.result}
        except Exception as error:  # one step's failure must not lose the others' figures
            entry = {
                "status": "failed",
                "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exc().splitlines()[-12:],
            }
        if isinstance(entry.get("result"), dict) and entry["result"].get("passed") is False:
            entry["status"] = "failed"
        entry["seconds"] = round(time.perf_counter() - start, 1)
        log.info("device check: %s %s in %.1f s", name, entry["status"], entry["seconds"])
        report["steps"][name] = entry
        write_report(out_dir / REPORT_NAME, report)
    report["passed"] = all(e["status"] != "failed" for e in report["steps"].values())
    write_report(out_dir / REPORT_NAME, report)
    return report


def write_report(path: Path, report: dict) -> None:
    """The report as JSON at ``path``, replaced whole (a reader never sees half of it)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1, default=str) + "\n", encoding="utf-8")
    tmp.replace(path)


@contextlib.contextmanager
def _warnings() -> Iterator[list[warnings.WarningMessage]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught


def _tally(messages: list[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for message in messages:
        key = message[:160]
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def _draft_run(plan: Plan, iterations: int, on_progress: Callable | None = None) -> None:
    """``iterations`` iterations of the draft preset (the dry run's sizes in a dry run) on the
    device, guided by a random-weight CLIP, reporting after every one."""
    from ..guidance import ClipGuidance, ModelSpec
    from ..optim.config import preset
    from ..optim.loop import generate
    from ..scene import Scene, template_sphere

    name, overrides = plan.iteration.get("draft", ("draft", {}))
    config = preset(
        name, iterations=iterations, progress_every=1, checkpoint_every=0, device=plan.device,
        **overrides,
    )  # fmt: skip
    guidance = ClipGuidance([ModelSpec(plan.clip, None)], device=plan.device)
    scene = Scene([template_sphere()], "a red chair")
    generate(scene, config, guidance=guidance, on_progress=on_progress)


def _count_iteration_syncs(plan: Plan, iterations: int = 4) -> dict:
    """Sync points per optimizer iteration, counted at the dispatcher (the model's loading and
    the first iteration left out)."""
    from .sync_points import count

    device_type = None if plan.device == "cpu" else "cuda"
    points = count(lambda mark: _draft_run(plan, iterations, lambda p: mark()), device_type)
    return points.as_dict()
