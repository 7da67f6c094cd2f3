"""The installable extension: Blender's own ``extension build`` packs the zip from the manifest's
[build] section (the command ``make extension`` runs), Blender's ``install-files`` installs it into
a fresh user directory, and the installed copy works on its own: it registers in Blender, and the
worker's interpreter imports the whole engine from it.

Blender's command-line tool (``blender_ext.py``) comes from the bpy module running the tests
(``bpy/4.2/scripts/...`` or ``bpy/5.0/scripts/...``), so every Blender the manifest promises
checks its own build and install. The manifest itself is validated in test_addon.py.

The zip ships no development code (benchmarks, tests, the GPU check, evaluation, training), and
leaving a folder out can never break what ships: every import of every module in the zip,
read with ``ast`` (tests/module_graph.py), resolves inside the zip or outside the project.
"""

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path, PurePosixPath

import pytest
from extension import ROOT, blender_scripts, loader_source
from module_graph import SourceTree, python_files

MANIFEST = tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
# The folders Blender and the worker need: the Blender side, its operators, the engine (the
# worker runs it from the installed folder) and the headless scripts.
PACKAGES = ("clipmesh_addon", "operators", "clipmesh", "scripts")
# Everything the zip may hold at its top level.
SHIPPED_TOP_LEVEL = {"blender_manifest.toml", "__init__.py", "LICENSE", "README.md", *PACKAGES}
# Development files and folders of the checkout that must stay out.
DEVELOPMENT = {
    "tests",
    "docs",
    "tools",
    ".venv",
    ".venv-blender42",
    ".ci",
    ".git",
    ".gitignore",
    ".pytest_cache",
    ".ruff_cache",
    "Makefile",
    "pyproject.toml",
    "build",
    "dist",
    "clipmesh.egg-info",
}
# Folders of the shipped packages that hold development code, left out by the manifest.
DEVELOPMENT_FOLDERS = (
    "clipmesh/bench",
    "clipmesh/device_check",
    "clipmesh/eval",
    "clipmesh/training",
)
# Blender names an installed extension's package bl_ext.<repository>.<id>; "user_default" is the
# repository a user's own installs go to.
REPOSITORY = "user_default"


def _blender_ext(*args: str | Path) -> subprocess.CompletedProcess:
    """Run Blender's extension command-line tool with this interpreter."""
    tool = blender_scripts() / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    assert tool.is_file(), tool
    return subprocess.run(
        [sys.executable, str(tool), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def _is_development(name: str) -> bool:
    """Whether the zip name ``name`` lies in one of the DEVELOPMENT_FOLDERS."""
    return any(name.startswith(folder + "/") for folder in DEVELOPMENT_FOLDERS)


def _source_files(folder: str) -> set[str]:
    """The files under ROOT/folder as zip names, less Python caches, hidden files and the
    development folders (the manifest excludes all three)."""
    names = set()
    for path in (ROOT / folder).rglob("*"):
        parts = path.relative_to(ROOT).parts
        if path.is_file() and "__pycache__" not in parts and path.suffix != ".pyc":
            if not any(part.startswith(".") for part in parts):
                names.add("/".join(parts))
    return {name for name in names if not _is_development(name)}


@pytest.fixture(scope="module")
def built_zip(bpy, tmp_path_factory) -> Path:
    """The extension zip, built as ``make extension`` builds it (into a temporary folder)."""
    output = tmp_path_factory.mktemp("dist")
    # Blender's own `blender --command extension build` checks the tags against this list.
    tags = blender_scripts() / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    result = _blender_ext(
        "build", "--source-dir", ROOT, "--output-dir", output, "--valid-tags", tags
    )
    assert result.returncode == 0, result.stdout + result.stderr
    path = output / f"{MANIFEST['id']}-{MANIFEST['version']}.zip"
    assert path.is_file(), (sorted(p.name for p in output.iterdir()), result.stdout)
    return path


@pytest.fixture(scope="module")
def zip_names(built_zip) -> set[str]:
    with zipfile.ZipFile(built_zip) as archive:
        assert archive.testzip() is None, "a member of the zip is corrupt"
        return {name for name in archive.namelist() if not name.endswith("/")}


@pytest.fixture(scope="module")
def installed(built_zip, tmp_path_factory) -> Path:
    """The extension's folder after Blender's ``install-files`` into a fresh user directory."""
    user = tmp_path_factory.mktemp("blender-user")
    repository = user / "extensions" / REPOSITORY
    repository.mkdir(parents=True)
    result = _blender_ext("install-files", "--local-dir", repository, built_zip)
    assert result.returncode == 0, result.stdout + result.stderr
    return repository / MANIFEST["id"]


@pytest.mark.blender
def test_zip_holds_the_extension_and_no_development_files(zip_names):
    top_level = {name.split("/")[0] for name in zip_names}
    assert not top_level & DEVELOPMENT, sorted(top_level & DEVELOPMENT)
    assert top_level == SHIPPED_TOP_LEVEL, {
        "unexpected": sorted(top_level - SHIPPED_TOP_LEVEL),
        "missing": sorted(SHIPPED_TOP_LEVEL - top_level),
    }
    caches = sorted(
        name
        for name in zip_names
        if name.endswith(".pyc") or any(p in ("__pycache__", "tests") for p in name.split("/"))
    )
    assert not caches, caches


@pytest.mark.blender
@pytest.mark.parametrize("folder", PACKAGES)
def test_zip_ships_every_file_of_each_package(zip_names, folder):
    # Every file, not only modules: data the engine reads at run time travels too.
    shipped = {name for name in zip_names if name.startswith(folder + "/")}
    expected = _source_files(folder)
    assert expected, folder
    assert shipped == expected, {
        "missing": sorted(expected - shipped),
        "unexpected": sorted(shipped - expected),
    }


@pytest.mark.blender
def test_zip_holds_no_benchmark_test_or_device_check_code(zip_names):
    development = sorted(name for name in zip_names if _is_development(name))
    assert not development, development
    tests = sorted(
        name
        for name in zip_names
        if PurePosixPath(name).match("test_*.py") or PurePosixPath(name).name == "conftest.py"
    )
    assert not tests, tests
    benchmarks = sorted(
        name for name in zip_names if name.endswith(".py") and "bench" in name.lower()
    )
    assert not benchmarks, benchmarks


@pytest.mark.blender
def test_every_import_in_the_zip_resolves_inside_it(built_zip):
    # An import of any of the checkout's own modules (clipmesh..., tests, tools, the scripts'
    # neighbours) must find it, or the name it takes, in the zip; anything else is the standard
    # library or third-party (bpy, numpy, torch).
    checkout = python_files(ROOT, [p.name for p in ROOT.iterdir() if not p.name.startswith(".")])
    with zipfile.ZipFile(built_zip) as archive:
        files = {
            name: archive.read(name).decode("utf-8")
            for name in archive.namelist()
            if name.endswith(".py")
        }
    tree = SourceTree(files, own_paths=checkout)
    assert "clipmesh_addon.session" in tree.modules and "clipmesh.worker.run" in tree.modules
    unresolved = [str(found) for found in tree.unresolved()]
    assert not unresolved, unresolved


@pytest.mark.blender
def test_blender_validates_the_manifest():
    # Without --valid-tags the command-line tool skips the tag check; Blender's own
    # `blender --command extension validate` uses this list.
    tags = blender_scripts() / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    assert tags.is_file(), tags
    result = _blender_ext("validate", "--valid-tags", tags, ROOT)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.blender
def test_blender_validates_the_built_zip(built_zip):
    # The manifest as packed.
    result = _blender_ext("validate", built_zip)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.blender
def test_install_files_unpacks_the_zip_into_the_user_repository(installed, zip_names):
    assert sorted(p.name for p in installed.parent.iterdir()) == [MANIFEST["id"]]
    files = {p.relative_to(installed).as_posix() for p in installed.rglob("*") if p.is_file()}
    assert files == zip_names
    assert tomllib.loads((installed / "blender_manifest.toml").read_text())["id"] == "clipmesh"
    for folder in PACKAGES:
        assert (installed / folder).is_dir(), folder
    assert not (installed / "tests").exists()


@pytest.mark.blender
def test_installed_extension_registers_from_its_own_folder(installed, tmp_path):
    # A fresh, isolated interpreter (-I: neither the working directory nor PYTHONPATH on
    # sys.path) loads the package under the name Blender gives it, with the installed copy's own
    # loader; every module of it, and every engine module it imports, must come from the
    # installed folder and none from the checkout.
    name = f"bl_ext.{REPOSITORY}.{MANIFEST['id']}"
    code = loader_source(installed / "scripts") + (
        "import json, bpy\n"
        "ext = load_extension(sys.argv[1], sys.argv[2])\n"
        "ext.register()\n"
        "registered = hasattr(bpy.types.Scene, 'clipmesh')\n"
        "ext.unregister()\n"
        "files = {n: getattr(m, '__file__', None) for n, m in sys.modules.items()\n"
        "         if n.split('.')[0] in ('clipmesh', 'clipmesh_addon', 'operators',\n"
        "                                'extension_loader')\n"
        "         or n.startswith(sys.argv[2])}\n"
        "print(json.dumps({'registered': registered, 'files': files}))\n"
    )
    result = subprocess.run(
        [sys.executable, "-I", "-c", code, str(installed), name],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["registered"]
    files = report["files"]
    assert f"{name}.clipmesh_addon" in files and f"{name}.operators" in files
    assert "extension_loader" in files
    outside = {n: f for n, f in files.items() if f is None or not Path(f).is_relative_to(installed)}
    assert not outside, outside


@pytest.mark.blender
@pytest.mark.slow
def test_worker_python_imports_the_whole_engine_from_the_installed_folder(
    installed, worker_python, tmp_path
):
    # The worker runs the engine from the installed extension (PYTHONPATH), with the worker's
    # interpreter: every engine module must import from there (missing modules or data would
    # fail here, not at the user's first Generate).
    code = (
        "import importlib, json, pkgutil, sys\n"
        "import clipmesh\n"
        "names = [m.name for m in pkgutil.walk_packages(clipmesh.__path__, 'clipmesh.')\n"
        "         if not m.name.endswith('__main__')]\n"
        "for n in names:\n"
        "    importlib.import_module(n)\n"
        "files = {n: getattr(m, '__file__', None) for n, m in sys.modules.items()\n"
        "         if n.split('.')[0] == 'clipmesh'}\n"
        "print(json.dumps(files))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(installed)}
    result = subprocess.run(
        [worker_python, "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    files = json.loads(result.stdout.strip().splitlines()[-1])
    assert "clipmesh.worker.messages" in files and "clipmesh.protocol" in files
    outside = {n: f for n, f in files.items() if f is None or not Path(f).is_relative_to(installed)}
    assert not outside, outside
