"""The engine's dependencies: what to install, how (per platform), and the probe that checks them.

Pure functions and data, no bpy: :data:`REQUIREMENTS` (the one list of pins on the Blender side),
:func:`install_plan` (the pip commands that ``install_job`` runs), :data:`PROBE_SCRIPT` (what
``worker_check`` runs in the worker's Python) with :func:`probe_argv`, :func:`parse_probe` and
:func:`summarize_probe`.

Where they go: ``pip install --target <extension user dir>/site-packages``, which only the
worker puts on its ``PYTHONPATH`` (see ``worker_env``). Blender's own process never imports
from there, so the numpy installed for the worker cannot clash with the numpy Blender bundles.
"""

from __future__ import annotations

import json
import logging
import os
import platform as _platform
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .worker_env import WorkerSettings

log = logging.getLogger(__name__)

# The engine's run-time requirements, pinned as in pyproject.toml's [project] dependencies
# (tests/blender/test_dependencies.py compares the two). pyproject.toml does not ship in the
# extension, so the add-on keeps this copy. numpy stays on Blender's bundled major version
# (1.26 in Blender 4.2 to 5.0): the worker runs with Blender's own Python by default.
TORCH_REQUIREMENTS = ("torch==2.14.1", "torchvision==0.29.1")
OTHER_REQUIREMENTS = (
    "open-clip-torch==4.3.0",
    "xatlas==0.0.11",
    "numpy==1.26.4",
    "scipy==1.17.1",
    "pillow==13.0.0",
    "tqdm==4.70.1",
    "diffusers==0.42.1",
    "transformers==5.23.0",
)
REQUIREMENTS = TORCH_REQUIREMENTS + OTHER_REQUIREMENTS

# The module each distribution is imported as; the probe imports these, plus the engine.
IMPORT_NAMES = {
    "torch": "torch",
    "torchvision": "torchvision",
    "open-clip-torch": "open_clip",
    "xatlas": "xatlas",
    "numpy": "numpy",
    "scipy": "scipy",
    "pillow": "PIL",
    "tqdm": "tqdm",
    "diffusers": "diffusers",
    "transformers": "transformers",
}
ENGINE_MODULE = "clipmesh"
PROBE_MODULES = (*(IMPORT_NAMES[r.split("==")[0]] for r in REQUIREMENTS), ENGINE_MODULE)

PYPI_INDEX = "https://pypi.org/simple"
TORCH_INDEX = "https://download.pytorch.org/whl"


@dataclass(frozen=True)
class TorchCudaBuild:
    """One CUDA build of the pinned torch on torch's index (``TORCH_INDEX/<tag>``), with the
    oldest NVIDIA driver (as ``nvidia-smi`` prints its version) that runs it, per system."""

    tag: str
    cuda: str
    linux_driver: str
    windows_driver: str

    def driver_for(self, platform: str) -> str:
        """The oldest driver that runs this build on ``platform`` (a ``sys.platform``)."""
        return self.windows_driver if platform == "win32" else self.linux_driver

    @property
    def index_url(self) -> str:
        """The index pip takes torch and torchvision from for this build."""
        return f"{TORCH_INDEX}/{self.tag}"


# The CUDA builds of the pinned torch (TORCH_REQUIREMENTS, torch==2.14.1) that Install
# Dependencies chooses from, newest first, each with the oldest NVIDIA driver it runs on. The
# one place these facts live: re-check both sources below whenever the torch pin moves.
#
# The builds: PyTorch's RELEASE.md, "Release Compatibility Matrix"
# (https://github.com/pytorch/pytorch/blob/main/RELEASE.md), row 2.14: stable CUDA 12.6, 13.0
# and 13.2 (read from a copy of that file that lists 2.14; the 2.13 row has 12.6 and 13.0
# stable, 13.2 experimental). torch's index has them as torch-2.14.1+cu126, +cu130 and +cu132;
# the development venv runs 2.14.1+cu130. cu132 is left out on purpose: it needs the same
# driver as cu130 (the 580 series, below) and RELEASE.md's "PyTorch CUDA Support Matrix" gives
# it the same GPU architectures, so it would reach no one whom cu130 does not reach, and only
# swap the build the project runs for one it has not run.
#
# The drivers: NVIDIA's CUDA Toolkit Release Notes
# (https://docs.nvidia.com/cuda/cuda-toolkit-release-notes/index.html, "CUDA Driver"), tables
# "CUDA Toolkit and Corresponding Driver Versions" and "CUDA Toolkit and Minimum Required Driver
# Version for CUDA Minor Version Compatibility", and NVIDIA's "CUDA Compatibility: Minor Version
# Compatibility" (https://docs.nvidia.com/deploy/cuda-compatibility/minor-version-compatibility.html):
#   CUDA 12.x: >= 525.60.13 on Linux, >= 528.33 on Windows (minor version compatibility);
#   CUDA 13.x: >= 580, the R580 branch, on both (NVIDIA's "Corresponding Driver Versions"
#     table says N/A for Windows from CUDA 13.0 GA on, and the minor-version page gives one
#     ">= 580" for all systems; Windows drivers of that branch are numbered 580.xx and up too).
# These are the minor-version-compatibility minimums, not the toolkits' own GA ones (12.6 GA:
# 560.28.03 Linux, 560.76 Windows; 13.0 GA: 580.65.06 Linux): torch's CUDA wheels bring their
# own CUDA runtime and libraries (the nvidia-* wheels), so the system provides only the driver,
# and since CUDA 11 a runtime of one major version runs on any driver from that major version's
# minimum on. What that gives up, compiling PTX newer than the driver, torch does not need on
# the GPUs it ships kernels for. The GA minimums would send the 535 and 550 drivers of LTS
# distributions to the CPU build although torch's CUDA 12.6 build runs on them.
# Not covered: cu126 has no kernels for Blackwell GPUs (RTX 50xx, B200); on a 570 or 575 driver
# such a GPU gets cu126 and torch says the GPU is not supported: it needs the 580 driver.
TORCH_CUDA_BUILDS: tuple[TorchCudaBuild, ...] = (
    TorchCudaBuild("cu130", "13.0", linux_driver="580", windows_driver="580"),
    TorchCudaBuild("cu126", "12.6", linux_driver="525.60.13", windows_driver="528.33"),
)
# The newest build: what a GPU gets whose driver runs it (the development venv's build).
TORCH_CUDA_TAG = TORCH_CUDA_BUILDS[0].tag
CPU_INDEX = f"{TORCH_INDEX}/cpu"

# What "Install Dependencies" asks nvidia-smi: one line per GPU, "595.45.04, NVIDIA ...".
NVIDIA_SMI_QUERY = ("--query-gpu=driver_version,name", "--format=csv,noheader")
_DRIVER_VERSION = re.compile(r"\d+(?:\.\d+)*")


class UnsupportedPlatform(ValueError):
    """No torch wheels exist for this platform: the user must name a worker Python."""


@dataclass(frozen=True)
class NvidiaSmi:
    """What ``nvidia-smi`` says: the NVIDIA driver's version and the GPUs it sees; or, with
    ``driver`` None, why there is no usable GPU (``reason``)."""

    driver: str | None
    gpus: tuple[str, ...] = ()
    reason: str = ""


def driver_version_key(version: str) -> tuple[int, ...] | None:
    """A driver version as numbers to compare (``"550.54.15"``: ``(550, 54, 15)``; ``"580"``
    sorts before every 580.x); None where ``version`` is not one."""
    text = version.strip()
    if not _DRIVER_VERSION.fullmatch(text):
        return None
    return tuple(int(part) for part in text.split("."))


def parse_nvidia_smi(stdout: str) -> NvidiaSmi:
    """The driver and GPUs from the output of ``nvidia-smi`` with :data:`NVIDIA_SMI_QUERY`.

    Lines that are not ``<version>, <name>`` (a warning nvidia-smi mixes in) are skipped; if no
    line is, there is no usable GPU. All GPUs share one driver; should two lines differ, the
    older version counts.
    """
    found: list[tuple[tuple[int, ...], str]] = []
    gpus: list[str] = []
    other = ""
    for line in stdout.splitlines():
        if not line.strip():
            continue
        version, _, name = line.partition(",")
        key = driver_version_key(version)
        if key is None:
            other = other or line.strip()
            continue
        found.append((key, version.strip()))
        gpus.append(name.strip() or "NVIDIA GPU")
    if found:
        return NvidiaSmi(min(found)[1], tuple(gpus))
    if other:
        return NvidiaSmi(None, reason=f"nvidia-smi printed no driver version: {other[:100]!r}")
    return NvidiaSmi(None, reason="nvidia-smi lists no GPU")


def run_captured(
    argv: Sequence[str], timeout: float, **options: Any
) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` to its end, its output captured as text (UTF-8 whatever the console's code
    page, undecodable bytes replaced); raises what ``subprocess.run`` raises."""
    return subprocess.run(
        list(argv),
        capture_output=True,
        text=True,
        encoding="utf-8",
        errors="replace",
        timeout=timeout,
        check=False,
        **options,
    )


def read_nvidia_smi(timeout: float = 10.0) -> NvidiaSmi:
    """Ask ``nvidia-smi`` (on ``PATH``) for the driver version and the GPUs. Never raises: a
    missing program, a failure, a timeout or output without a driver version give
    ``driver=None`` with the reason, which is also logged."""
    smi = shutil.which("nvidia-smi")
    if smi is None:
        result = NvidiaSmi(None, reason="nvidia-smi is not on PATH (no NVIDIA driver)")
    else:
        try:
            done = run_captured([smi, *NVIDIA_SMI_QUERY], timeout)
        except subprocess.TimeoutExpired:
            result = NvidiaSmi(None, reason=f"nvidia-smi did not answer within {timeout:g} s")
        except (OSError, subprocess.SubprocessError) as error:
            result = NvidiaSmi(None, reason=f"cannot run nvidia-smi: {error}")
        else:
            if done.returncode != 0:
                lines = f"{done.stdout}\n{done.stderr}".strip().splitlines()
                tail = f": {lines[-1].strip()[:100]}" if lines else ""
                result = NvidiaSmi(None, reason=f"nvidia-smi failed (exit {done.returncode}){tail}")
            else:
                result = parse_nvidia_smi(done.stdout)
    if result.driver is None:
        log.info("no usable NVIDIA GPU: %s", result.reason)
    else:
        log.info("NVIDIA driver %s; GPUs: %s", result.driver, ", ".join(result.gpus))
    return result


def has_nvidia_gpu(timeout: float = 10.0) -> bool:
    """Whether ``nvidia-smi`` is on ``PATH`` and reports a driver version for at least one GPU
    (the NVIDIA driver is installed and sees a card)."""
    return read_nvidia_smi(timeout).driver is not None


@dataclass(frozen=True)
class TorchChoice:
    """The torch build Install Dependencies installs, and why, in one line for the log.

    ``index_url``: the extra index (None: PyPI's own build); ``build``: the CUDA build (None:
    the CPU build, or PyPI's on macOS); ``gpu_unused``: an NVIDIA GPU is there, but its driver
    is too old for every CUDA build, so the CPU build is installed (``message`` says which
    driver is needed).
    """

    index_url: str | None
    build: TorchCudaBuild | None
    message: str
    gpu_unused: bool = False


def choose_torch_build(platform: str, machine: str, gpu: bool | NvidiaSmi) -> TorchChoice:
    """Which torch build to install.

    - macOS on Apple silicon: PyPI's wheels (they carry the MPS backend).
    - Linux or Windows with an NVIDIA GPU: the newest build of :data:`TORCH_CUDA_BUILDS` that
      the driver runs, from torch's index (PyPI's Windows wheel is CPU-only); with a driver
      older than all of them, the CPU build, and the message names the driver needed.
    - Linux or Windows without one: the CPU build from torch's index (PyPI's Linux wheel pulls
      in about 3 GB of CUDA libraries that would never be used).

    Args:
        platform, machine: ``sys.platform`` and ``platform.machine()`` of the worker's Python.
        gpu: what :func:`read_nvidia_smi` said; or True (a GPU with a driver new enough for
            the newest build) or False (no GPU).

    Raises:
        UnsupportedPlatform: torch has no wheels for the platform (Intel macOS).
    """
    if platform == "darwin":
        if machine.lower() not in ("arm64", "aarch64"):
            raise UnsupportedPlatform(
                "torch publishes no wheels for Intel Macs; set the worker Python in the "
                "add-on preferences to an interpreter that has torch"
            )
        return TorchChoice(None, None, "macOS on Apple silicon: PyPI's torch, with Apple Metal")
    newest = TORCH_CUDA_BUILDS[0]
    if gpu is True:
        return TorchChoice(
            newest.index_url,
            newest,
            f"An NVIDIA GPU: installing torch's CUDA {newest.cuda} build ({newest.tag})",
        )
    if gpu is False:
        return TorchChoice(CPU_INDEX, None, "No NVIDIA GPU: installing the CPU build")
    have = None if gpu.driver is None else driver_version_key(gpu.driver)
    if have is None:
        reason = gpu.reason or f"driver version {gpu.driver!r} not understood"
        return TorchChoice(
            CPU_INDEX, None, f"No usable NVIDIA GPU ({reason}): installing the CPU build"
        )
    for build in TORCH_CUDA_BUILDS:
        if have >= driver_version_key(build.driver_for(platform)):
            break
    else:
        oldest = TORCH_CUDA_BUILDS[-1]
        return TorchChoice(
            CPU_INDEX,
            None,
            f"NVIDIA driver {gpu.driver} is older than the {oldest.driver_for(platform)} that "
            f"torch's CUDA {oldest.cuda} build needs: installing the CPU build; update the "
            "driver to use the GPU",
            gpu_unused=True,
        )
    gpus = f" ({', '.join(gpu.gpus)})" if gpu.gpus else ""
    message = f"NVIDIA driver {gpu.driver}{gpus}: installing torch's CUDA {build.cuda} build"
    message += f" ({build.tag})"
    if build is not newest:
        message += (
            f"; its CUDA {newest.cuda} build needs driver {newest.driver_for(platform)} or later"
        )
    return TorchChoice(build.index_url, build, message)


def torch_index_url(platform: str, machine: str, gpu: bool | NvidiaSmi) -> str | None:
    """The extra index torch and torchvision come from (:func:`choose_torch_build`); None:
    PyPI's own build."""
    return choose_torch_build(platform, machine, gpu).index_url


@dataclass(frozen=True)
class InstallPlan:
    """The commands Install Dependencies runs, and the torch build they install (why, too)."""

    commands: list[list[str]]
    torch: TorchChoice


def install_plan(
    python: str,
    target: str | os.PathLike,
    platform: str = sys.platform,
    machine: str = _platform.machine(),
    gpu: bool | NvidiaSmi | None = None,
) -> InstallPlan:
    """The commands that install :data:`REQUIREMENTS` into ``target``, run one after another,
    and the torch build they pick (logged).

    1. ``python -m pip --version``: fails fast, with a clear log, where the Python has no pip.
    2. One ``pip install --upgrade --target <target>`` of all requirements, PyPI as the index
       and torch's index (:func:`choose_torch_build`) as an extra one. One resolution, not a
       torch step and then the rest: ``--target`` makes pip ignore what is installed, so a
       second step would resolve torch again from PyPI (the CUDA build on Linux) and fetch it.
       The torch index's builds carry a local version (``2.14.1+cpu``), which pip ranks above
       PyPI's ``2.14.1``, so torch and torchvision come from there and the rest from PyPI.
       ``--upgrade`` lets a second install replace the first (pip skips existing folders of
       a target otherwise).

    Args:
        python: the worker's interpreter, whose pip runs (wheels are picked for it).
        target: the folder to install into.
        platform, machine: ``sys.platform`` and ``platform.machine()`` of that interpreter.
        gpu: the NVIDIA GPU and driver (:func:`read_nvidia_smi`), True or False (a GPU with a
            new enough driver, or none); None: ask ``nvidia-smi`` (not on macOS).

    Raises:
        UnsupportedPlatform: torch has no wheels for the platform (Intel macOS).
    """
    if gpu is None:
        gpu = False if platform == "darwin" else read_nvidia_smi()
    choice = choose_torch_build(platform, machine, gpu)
    (log.warning if choice.gpu_unused else log.info)("torch: %s", choice.message)
    pip = [python, "-m", "pip"]
    install = [
        *pip,
        "install",
        "--upgrade",
        "--target",
        str(target),
        "--disable-pip-version-check",
        "--no-input",
        "--progress-bar",
        "off",
        # Blender's Python has no headers to compile with; an sdist is the last resort.
        "--prefer-binary",
        "--index-url",
        PYPI_INDEX,
    ]
    if choice.index_url is not None:
        install += ["--extra-index-url", choice.index_url]
    install += REQUIREMENTS
    return InstallPlan([[*pip, "--version"], install], choice)


def install_command(
    python: str,
    target: str | os.PathLike,
    platform: str = sys.platform,
    machine: str = _platform.machine(),
    gpu: bool | NvidiaSmi | None = None,
) -> list[list[str]]:
    """The commands of :func:`install_plan` (same arguments), without the why."""
    return install_plan(python, target, platform, machine, gpu).commands


def install_env(base: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The environment pip runs in: ``base`` without ``PYTHONPATH`` (a half-installed target or
    the extension root on it must not shadow what pip and its build backends import), with
    unbuffered UTF-8 output so the log streams line by line."""
    env = {k: v for k, v in base.items() if k != "PYTHONPATH"}
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    return env


# ---------------------------------------------------------------------------------------------
# The probe ("Check"): runs in the worker's Python with the worker's environment.

PROBE_MARKER = "CLIPMESH_PROBE "

# Plain Python 3.8+, no f-string tricks: it must run in whatever interpreter the user names.
# argv[1]: the JSON list of modules to import. Prints one line, PROBE_MARKER + JSON; anything
# else on stdout (an import's warnings) is ignored by parse_probe.
PROBE_SCRIPT = r"""
import importlib, json, platform, sys, warnings

report = {
    "python": platform.python_version(),
    "executable": sys.executable,
    "platform": sys.platform,
    "machine": platform.machine(),
    "versions": {},
    "paths": {},
    "missing": {},
    "cuda": False,
    "mps": False,
    "devices": [{"id": "cpu", "name": platform.processor() or platform.machine() or "CPU"}],
    "errors": {},
}
for name in json.loads(sys.argv[1]):
    try:
        module = importlib.import_module(name)
    except Exception as error:  # an ImportError, or a broken binary (OSError, RuntimeError)
        report["missing"][name] = (type(error).__name__ + ": " + str(error)).strip()
        continue
    version = getattr(module, "__version__", None)
    report["versions"][name] = str(version) if version is not None else "unknown"
    report["paths"][name] = str(getattr(module, "__file__", "") or "")
torch = sys.modules.get("torch")
if torch is not None:
    try:
        report["torch_cuda"] = torch.version.cuda
        # torch says why CUDA is not there (a driver too old, none found) in a warning.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            report["cuda"] = bool(torch.cuda.is_available())
        said = " ".join(str(w.message).strip() for w in caught if "CUDA" in str(w.message))
        if not report["cuda"] and said:
            report["errors"]["cuda"] = said[:500]
        if report["cuda"]:
            for i in range(torch.cuda.device_count()):
                props = torch.cuda.get_device_properties(i)
                report["devices"].append({
                    "id": "cuda:%d" % i,
                    "name": torch.cuda.get_device_name(i),
                    "memory_gib": round(props.total_memory / 2**30, 1),
                })
    except Exception as error:
        report["errors"]["cuda"] = type(error).__name__ + ": " + str(error)
    try:
        mps = getattr(torch.backends, "mps", None)
        report["mps"] = bool(mps is not None and mps.is_available())
        if report["mps"]:
            report["devices"].append({"id": "mps", "name": "Apple Metal"})
    except Exception as error:
        report["errors"]["mps"] = type(error).__name__ + ": " + str(error)
sys.stdout.write("\n" + "CLIPMESH_PROBE " + json.dumps(report) + "\n")
sys.stdout.flush()
"""


def probe_argv(settings: WorkerSettings, modules: Sequence[str] = PROBE_MODULES) -> list[str]:
    """The command that runs the probe in the worker's Python (with ``worker_env(settings)``)."""
    return [settings.python, "-c", PROBE_SCRIPT, json.dumps(list(modules))]


def parse_probe(stdout: str) -> dict[str, Any]:
    """The probe's report from its stdout (the last marked line; other lines are ignored).

    Raises:
        ValueError: no report in ``stdout``, or not a valid one.
    """
    for line in reversed(stdout.splitlines()):
        if line.startswith(PROBE_MARKER):
            report = json.loads(line[len(PROBE_MARKER) :])
            if not isinstance(report, dict):
                raise ValueError("the probe's report is not a JSON object")
            missing = {"versions", "missing", "devices"} - set(report)
            if missing:
                raise ValueError(f"the probe's report lacks {sorted(missing)}")
            return report
    raise ValueError("the worker's Python printed no probe report")


def _pip_name(module: str) -> str:
    for dist, name in IMPORT_NAMES.items():
        if name == module:
            return dist
    return module


def _build_for_cuda(cuda: str) -> TorchCudaBuild | None:
    """The build in :data:`TORCH_CUDA_BUILDS` of the same CUDA major version (whose driver
    minimum, by minor version compatibility, is the whole major version's)."""
    major = cuda.split(".")[0]
    for build in TORCH_CUDA_BUILDS:
        if build.cuda.split(".")[0] == major:
            return build
    return None


def cuda_problem(report: Mapping[str, Any], nvidia: NvidiaSmi | None) -> str:
    """Why the worker's torch does not use the NVIDIA GPU that ``nvidia-smi`` sees, in one line
    for the user; empty where there is nothing to say (CUDA works, no GPU or no driver version,
    no torch, macOS).

    Args:
        report: the probe's report (:func:`parse_probe`); ``torch_cuda`` is the CUDA version
            torch was built for (None: a CPU build).
        nvidia: what :func:`read_nvidia_smi` said (None: not asked).
    """
    if report.get("cuda") or nvidia is None or nvidia.driver is None:
        return ""
    if "torch" not in report.get("versions", {}):
        return ""
    platform = str(report.get("platform") or sys.platform)
    have = driver_version_key(nvidia.driver)
    if platform == "darwin" or have is None:
        return ""
    driver = nvidia.driver
    # What Install Dependencies would install for this driver.
    fits = choose_torch_build(platform, str(report.get("machine") or ""), nvidia).build
    oldest = TORCH_CUDA_BUILDS[-1]
    torch_cuda = report.get("torch_cuda")
    if not torch_cuda:
        if fits is None:
            return (
                f"CUDA not usable: driver {driver}, this torch is a CPU build, and torch's CUDA "
                f"builds need driver {oldest.driver_for(platform)} or later: update the NVIDIA "
                "driver, then press Install Dependencies again"
            )
        return (
            f"CUDA not usable: driver {driver} sees a GPU, but this torch is a CPU build: press "
            f"Install Dependencies again (it installs torch's CUDA {fits.cuda} build)"
        )
    built_for = _build_for_cuda(str(torch_cuda))
    if built_for is None:
        fix = "update the NVIDIA driver" if fits is None else "press Install Dependencies again"
        return f"CUDA not usable: driver {driver}, this torch is built for CUDA {torch_cuda}: {fix}"
    needed = built_for.driver_for(platform)
    if have < driver_version_key(needed):
        if fits is None:
            fix = f"update the NVIDIA driver to {needed} or later"
        else:
            fix = (
                f"press Install Dependencies again for torch's CUDA {fits.cuda} build, or "
                f"update the NVIDIA driver to {needed} or later"
            )
        return (
            f"CUDA not usable: driver {driver}, this torch needs {needed} or later "
            f"(CUDA {torch_cuda}): {fix}"
        )
    said = report.get("errors", {}).get("cuda", "")
    return (
        f"CUDA not usable: driver {driver} is new enough for this torch (CUDA {torch_cuda} "
        f"needs {needed}), but torch finds no usable GPU" + (f": {said}" if said else "")
    )


def summarize_probe(report: Mapping[str, Any], nvidia: NvidiaSmi | None = None) -> tuple[bool, str]:
    """Whether the worker can run, and what to tell the user: the versions and devices, or
    what is missing and how to get it; with, on a line of its own, why torch does not use the
    NVIDIA GPU ``nvidia`` reports (:func:`cuda_problem`; the worker still runs, on the CPU)."""
    missing = dict(report["missing"])
    python = f"Python {report.get('python', '?')}"
    if ENGINE_MODULE in missing:
        return False, (
            f"The worker cannot import the engine ({ENGINE_MODULE}: {missing[ENGINE_MODULE]}); "
            "the extension's files look incomplete: reinstall the extension"
        )
    if missing:
        names = ", ".join(sorted(missing))
        pips = ", ".join(sorted(_pip_name(m) for m in missing))
        return False, (
            f"The worker's {python} lacks {names} (pip: {pips}). Press Install Dependencies, or "
            "set the worker Python in the add-on preferences to an interpreter that has them"
        )
    versions = report["versions"]
    torch = versions.get("torch", "?")
    if report.get("torch_cuda"):
        torch += f" (CUDA {report['torch_cuda']})"
    listed = ", ".join(
        f"{m} {versions[m]}" for m in ("open_clip", "xatlas", "scipy", "numpy") if m in versions
    )
    devices = ", ".join(
        d["id"] if d["id"] == "cpu" else f"{d['id']} {d.get('name', '')}".strip()
        for d in report["devices"]
    )
    message = f"{python}; torch {torch}, {listed}; devices: {devices}"
    problem = cuda_problem(report, nvidia)
    if problem:
        message += "\n" + problem
    return True, message
