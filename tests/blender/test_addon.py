"""The Blender side as an extension: registration, the manifest, and the bpy / torch split.

These tests load the repository root as a package (the way Blender loads an extension) with the
bpy module. The checks on what gets imported run in subprocesses, so that nothing this test
session imported earlier can hide an import; the import graph read from the sources (no
cycles, engine below add-on below operators) is tests/test_module_graph.py's.
"""

import atexit
import importlib

import pytest
from extension import LOAD_EXTENSION, ROOT, run_python

# The name the extension package is loaded under. Blender uses "bl_ext.<repo>.clipmesh"; any
# name other than the engine's "clipmesh" does here.
EXT_NAME = "clipmesh_extension_under_test"


# The types whose properties an add-on typically extends (bpy.types.Scene.clipmesh = ...).
EXTENDED_TYPES = ("Scene", "Object", "Mesh", "Material", "WindowManager")


def _blender_state(bpy) -> dict:
    """What registering may change: the names in bpy.types, the length of each handler list, and
    the properties of the usual ID types (registered property groups do not show in bpy.types,
    but a pointer property left behind on Scene does)."""
    handlers = {}
    for name in dir(bpy.app.handlers):
        value = getattr(bpy.app.handlers, name)
        if isinstance(value, list):
            handlers[name] = len(value)
    properties = {
        name: frozenset(getattr(bpy.types, name).bl_rna.properties.keys())
        for name in EXTENDED_TYPES
    }
    # Menus and headers extended with append() keep their draw functions here (Blender's own
    # draw joins the list on the first append, so count only the extension's).
    ui_draw = {
        name: sum(
            f.__module__.startswith(EXT_NAME)
            for f in getattr(getattr(bpy.types, name).draw, "_draw_funcs", ())
        )
        for name in ("STATUSBAR_HT_header", "VIEW3D_MT_add", "VIEW3D_MT_mesh_add")
    }
    return {
        "types": frozenset(dir(bpy.types)),
        "handlers": handlers,
        "properties": properties,
        "ui_draw": ui_draw,
    }


@pytest.mark.blender
def test_entry_point_is_register_and_unregister_only(extension):
    assert callable(extension.register)
    assert callable(extension.unregister)
    assert not hasattr(extension, "bl_info"), "extensions use blender_manifest.toml, not bl_info"
    # What register() delegates to, imported by it (the root imports nothing of Blender's:
    # tests/test_device_check.py runs engine tests where bpy is missing).
    for name in ("clipmesh_addon", "operators"):
        package = importlib.import_module(f"{EXT_NAME}.{name}")
        assert isinstance(package.classes, tuple)
        assert package.__doc__


@pytest.mark.blender
def test_register_unregister_twice_leaves_blender_as_it_was(bpy, extension):
    before = _blender_state(bpy)
    extension.register()
    extension.unregister()
    extension.register()
    extension.unregister()
    after = _blender_state(bpy)
    assert after["types"] == before["types"], {
        "added to bpy.types": sorted(after["types"] - before["types"]),
        "removed from bpy.types": sorted(before["types"] - after["types"]),
    }
    assert after["handlers"] == before["handlers"]
    assert after["properties"] == before["properties"]
    assert after["ui_draw"] == before["ui_draw"]


@pytest.mark.blender
def test_atexit_hook_is_taken_back_on_unregister(extension, monkeypatch):
    # Quitting Blender must end a running worker, so registering adds an atexit hook; it must go
    # again on unregister. CPython cannot list its atexit callbacks, so watch the calls.
    hooks = []
    monkeypatch.setattr(atexit, "register", lambda f, *a, **k: hooks.append(f))
    monkeypatch.setattr(atexit, "unregister", lambda f: hooks.remove(f))
    extension.register()
    assert hooks, "no atexit hook: quitting Blender would leave a running worker behind"
    extension.unregister()
    extension.register()
    extension.unregister()
    assert hooks == []


@pytest.mark.blender
def test_registers_its_classes_and_removes_them_again(bpy, extension):
    classes = [*extension.clipmesh_addon.classes, *extension.operators.classes]
    assert classes
    before = _blender_state(bpy)
    extension.register()
    try:
        # Property groups do not show in bpy.types; is_registered covers every kind.
        assert all(cls.is_registered for cls in classes)
        assert hasattr(bpy.types.Scene, "clipmesh") and hasattr(bpy.types.Object, "clipmesh")
        assert _blender_state(bpy)["ui_draw"]["STATUSBAR_HT_header"] == 1
    finally:
        extension.unregister()
    assert not any(cls.is_registered for cls in classes)
    assert _blender_state(bpy) == before


@pytest.mark.blender
def test_unregister_runs_in_reverse_order(extension, monkeypatch):
    calls = []
    for package in ("clipmesh_addon", "operators"):
        module = getattr(extension, package)
        monkeypatch.setattr(module, "register", lambda p=package: calls.append(("register", p)))
        monkeypatch.setattr(module, "unregister", lambda p=package: calls.append(("unreg", p)))
    extension.register()
    extension.unregister()
    assert calls == [
        ("register", "clipmesh_addon"),
        ("register", "operators"),
        ("unreg", "operators"),
        ("unreg", "clipmesh_addon"),
    ]


@pytest.mark.blender
def test_blender_side_does_not_import_torch(bpy):
    code = LOAD_EXTENSION + (
        "import bpy\n"
        "ext = load_extension(sys.argv[1], sys.argv[2])\n"
        "ext.register()\n"
        "print('torch' in sys.modules)\n"
        "ext.unregister()\n"
    )
    result = run_python(code, str(ROOT), EXT_NAME)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False", (
        "registering the extension imported torch\n" + result.stdout + result.stderr
    )


def test_engine_geometry_imports_neither_torch_nor_bpy():
    # Blender's own Python has numpy but neither scipy nor torch: the template sphere, mesh
    # validation, the worker messages and the worker's client end must work there.
    code = (
        "import sys\n"
        "import clipmesh, clipmesh.geometry, clipmesh.worker.messages\n"
        "import clipmesh.worker.child, clipmesh.worker.process\n"
        "clipmesh.geometry.icosphere(); clipmesh.geometry.uv_sphere()\n"
        "clipmesh.geometry.validate_mesh\n"
        "print(sorted(m for m in ('torch', 'bpy', 'scipy') if m in sys.modules))\n"
    )
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout + result.stderr
