"""The installable extension: Blender's own ``extension build`` packs the zip from the manifest's
[build] section (the command ``make extension`` runs), Blender's ``install-files`` installs it into
a fresh user directory, and the installed copy works on its own: it registers in Blender, and the
worker's interpreter imports the whole engine from it.

Blender's command-line tool (``blender_ext.py``) comes from the bpy module running the tests
(``bpy/4.2/scripts/...`` or ``bpy/5.0/scripts/...``), so every Blender the manifest promises
checks its own build and install. The manifest itself is validated in test_addon.py.
"""

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from extension import LOAD_EXTENSION, ROOT, blender_scripts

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


def _source_files(folder: str) -> set[str]:
    """The files under ROOT/folder as zip names, less Python caches and hidden files (the
    manifest excludes both)."""
    names = set()
    for path in (ROOT / folder).rglob("*"):
        parts = path.relative_to(ROOT).parts
        if path.is_file() and "__pycache__" not in parts and path.suffix != ".pyc":
            if not any(part.startswith(".") for part in parts):
                names.add("/".join(parts))
    return names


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
    # sys.path) loads the package under the name Blender gives it; every module of it, and every
    # engine module it imports, must come from the installed folder and none from the checkout.
    name = f"bl_ext.{REPOSITORY}.{MANIFEST['id']}"
    code = LOAD_EXTENSION + (
        "import json, bpy\n"
        "ext = load_extension(sys.argv[1], sys.argv[2])\n"
        "ext.register()\n"
        "registered = hasattr(bpy.types.Scene, 'clipmesh')\n"
        "ext.unregister()\n"
        "files = {n: getattr(m, '__file__', None) for n, m in sys.modules.items()\n"
        "         if n.split('.')[0] in ('clipmesh', 'clipmesh_addon', 'operators')\n"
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
