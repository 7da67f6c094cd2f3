"""Fixtures of the Blender-side tests.

Everything under tests/blender/ runs with any bpy module the manifest promises (Blender 5.0 in
the main environment, 4.2 LTS in its own; see the Makefile), so these tests import neither torch
nor open_clip. Where they need the engine they start the worker with ``worker_python``: the
main environment's interpreter, named by ``CLIPMESH_TEST_WORKER_PYTHON`` when the tests run
under another one.
"""

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from extension import ROOT, load_extension, unload_extension

_EXIT_STATUS: list[int] = []


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS.append(int(exitstatus))


def pytest_unconfigure(config):
    # The bpy 4.2 module crashes while the interpreter shuts down once its glTF importer or
    # exporter has run (a segfault after every test has passed and the report is out). End the
    # process here, with pytest's own exit status, as scripts/generate.py does.
    bpy = sys.modules.get("bpy")
    if bpy is not None and bpy.app.version < (4, 3, 0) and _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[-1])


TESTS = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def bpy():
    import bpy  # a test dependency (pyproject.toml): missing it is a failure, not a skip

    return bpy


@pytest.fixture(scope="module")
def extension(bpy, request):
    """The repository loaded as an extension package under the test module's ``EXT_NAME``
    (each module its own, so that none shares or deletes another's modules), registered when
    the module sets ``REGISTER = True``."""
    name = request.module.EXT_NAME
    register = getattr(request.module, "REGISTER", False)
    module = load_extension(ROOT, name)
    if register:
        module.register()
    yield module
    if register:
        module.unregister()
    unload_extension(name)


@pytest.fixture(scope="module")
def session_module(extension):
    """The extension's ``clipmesh_addon.session`` (the run as Blender drives it)."""
    return importlib.import_module(extension.__name__ + ".clipmesh_addon.session")


@pytest.fixture
def worker(extension, worker_python):
    """Worker settings for a real run: the engine's interpreter, offline."""
    env = importlib.import_module(extension.__name__ + ".clipmesh_addon.worker_env")
    return env.WorkerSettings(python=worker_python, cache_dir="", offline=True, site_packages="")


@pytest.fixture
def user_dir(tmp_path, monkeypatch) -> Path:
    """The extension's user folder (dependencies, install log), in a temporary place."""
    folder = tmp_path / "user"
    monkeypatch.setenv("CLIPMESH_USER_DIR", str(folder))
    return folder


@pytest.fixture
def prefs(bpy, extension, user_dir):
    """The extension enabled as Blender leaves it (registered, with an add-on entry): its
    preferences."""
    extension.register()
    addon = bpy.context.preferences.addons.new()
    addon.module = extension.__name__
    try:
        yield addon.preferences
    finally:
        bpy.context.preferences.addons.remove(addon)
        extension.unregister()


@pytest.fixture(scope="session")
def worker_python() -> str:
    """The interpreter that has the engine's dependencies (torch, open_clip)."""
    return os.environ.get("CLIPMESH_TEST_WORKER_PYTHON", sys.executable)


@pytest.fixture(scope="session")
def tiny_model(worker_python, tmp_path_factory) -> str:
    """The open_clip name (``local-dir:...``) of a tiny random CLIP saved to disk, written by the
    worker's interpreter (this one may lack torch)."""
    return _written_by_worker(worker_python, "tiny_clip.py", tmp_path_factory.mktemp("tiny-clip"))


@pytest.fixture(scope="session")
def tiny_diffusion(worker_python, tmp_path_factory) -> str:
    """The folder of a tiny random Stable-Diffusion-architecture model (tests/tiny_diffusion.py),
    written by the worker's interpreter."""
    folder = tmp_path_factory.mktemp("tiny-sd") / "model"
    return _written_by_worker(worker_python, "tiny_diffusion.py", folder)


def _written_by_worker(worker_python: str, script: str, folder) -> str:
    """The last line a tests/ script prints once it has written a model into ``folder``, run
    by the worker's interpreter (this one may lack torch)."""
    result = subprocess.run(
        [worker_python, str(TESTS / script), str(folder)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1]
