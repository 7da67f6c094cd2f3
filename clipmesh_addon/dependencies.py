"""The engine's dependencies: what to install, how (per platform), and the probe that checks them.

Pure functions and data, no bpy: :data:`REQUIREMENTS` (the one list of pins on the Blender side),
:func:`install_command` (the pip commands "Install Dependencies" runs), :data:`PROBE_SCRIPT`
(what "Check" runs in the worker's Python) with :func:`probe_argv`, :func:`parse_probe` and
:func:`summarize_probe`.

Where they go: ``pip install --target <extension user dir>/site-packages``, which only the
worker puts on its ``PYTHONPATH`` (see ``worker_env``). Blender's own process never imports
from there, so the numpy installed for the worker cannot clash with the numpy Blender bundles.
"""

from __future__ import annotations

import json
import os
import platform as _platform
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from .worker_env import WorkerSettings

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
}
ENGINE_MODULE = "clipmesh"
PROBE_MODULES = (*(IMPORT_NAMES[r.split("==")[0]] for r in REQUIREMENTS), ENGINE_MODULE)

PYPI_INDEX = "https://pypi.org/simple"
TORCH_INDEX = "https://download.pytorch.org/whl"
# The CUDA build of the pinned torch on torch's own index (TORCH_INDEX/<tag>); the development
# venv has 2.14.1+cu130. Change it together with the torch pin: each release is built for a few
# CUDA versions only. CUDA 13 wants an NVIDIA driver of the 580 series or later.
TORCH_CUDA_TAG = "cu130"


class UnsupportedPlatform(ValueError):
    """No torch wheels exist for this platform: the user must name a worker Python."""


def has_nvidia_gpu(timeout: float = 10.0) -> bool:
    """Whether ``nvidia-smi`` is on ``PATH`` and lists at least one GPU (the NVIDIA driver is
    installed and sees a card)."""
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return False
    try:
        result = subprocess.run(
            [smi, "-L"], capture_output=True, text=True, timeout=timeout, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return result.returncode == 0 and "GPU" in result.stdout


def torch_index_url(platform: str, machine: str, gpu: bool) -> str | None:
    """The extra index torch and torchvision come from; None: PyPI's own build.

    - macOS on Apple silicon: PyPI's wheels (they carry the MPS backend).
    - Linux or Windows with an NVIDIA GPU: the CUDA build from torch's index (PyPI's Windows
      wheel is CPU-only).
    - Linux or Windows without one: the CPU build from torch's index (PyPI's Linux wheel pulls
      in about 3 GB of CUDA libraries that would never be used).
    """
    if platform == "darwin":
        if machine.lower() not in ("arm64", "aarch64"):
            raise UnsupportedPlatform(
                "torch publishes no wheels for Intel Macs; set the worker Python in the "
                "add-on preferences to an interpreter that has torch"
            )
        return None
    return f"{TORCH_INDEX}/{TORCH_CUDA_TAG if gpu else 'cpu'}"


def install_command(
    python: str,
    target: str | os.PathLike,
    platform: str = sys.platform,
    machine: str = _platform.machine(),
    gpu: bool | None = None,
) -> list[list[str]]:
    """The commands that install :data:`REQUIREMENTS` into ``target``, run one after another.

    1. ``python -m pip --version``: fails fast, with a clear log, where the Python has no pip.
    2. One ``pip install --upgrade --target <target>`` of all requirements, PyPI as the index
       and torch's index (:func:`torch_index_url`) as an extra one. One resolution, not a torch
       step and then the rest: ``--target`` makes pip ignore what is installed, so a second
       step would resolve torch again from PyPI (the CUDA build on Linux) and fetch it. The
       torch index's builds carry a local version (``2.14.1+cpu``), which pip ranks above
       PyPI's ``2.14.1``, so torch and torchvision come from there and the rest from PyPI.
       ``--upgrade`` lets a second install replace the first (pip skips existing folders of
       a target otherwise).

    Args:
        python: the worker's interpreter, whose pip runs (wheels are picked for it).
        target: the folder to install into.
        platform, machine: ``sys.platform`` and ``platform.machine()`` of that interpreter.
        gpu: whether an NVIDIA GPU is there; None: ask ``nvidia-smi``.

    Raises:
        UnsupportedPlatform: torch has no wheels for the platform (Intel macOS).
    """
    if gpu is None:
        gpu = platform != "darwin" and has_nvidia_gpu()
    extra_index = torch_index_url(platform, machine, gpu)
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
    if extra_index is not None:
        install += ["--extra-index-url", extra_index]
    install += REQUIREMENTS
    return [[*pip, "--version"], install]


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
import importlib, json, platform, sys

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
        report["cuda"] = bool(torch.cuda.is_available())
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


def summarize_probe(report: Mapping[str, Any]) -> tuple[bool, str]:
    """Whether the worker can run, and one line for the user: the versions and devices, or what
    is missing and how to get it."""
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
    return True, f"{python}; torch {torch}, {listed}; devices: {devices}"
