"""The add-on preferences and the worker's environment (clipmesh_addon.preferences, .worker_env).

The child-process test starts a real interpreter with ``worker_argv``/``worker_env`` and decoy
``clipmesh`` packages on the inherited ``PYTHONPATH`` and in the working directory, so it fails
if the extension root is not what the child imports first.
"""

import importlib
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
from extension import ROOT

# Not another test module's name, so that no two of them share (or delete) a module.
EXT_NAME = "clipmesh_extension_preferences_test"


@pytest.fixture(scope="module")
def prefs_module(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.preferences")


@pytest.fixture(scope="module")
def env_module(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.worker_env")


@pytest.mark.blender
def test_preferences_are_registered_under_the_root_package(prefs_module, env_module):
    assert prefs_module.CLIPMESH_AddonPreferences.bl_idname == EXT_NAME
    assert env_module.ADDON_PACKAGE == EXT_NAME
    assert prefs_module.CLIPMESH_AddonPreferences in prefs_module.classes


@pytest.mark.blender
def test_register_unregister_and_defaults(bpy, extension, prefs_module):
    cls = prefs_module.CLIPMESH_AddonPreferences
    assert prefs_module.get_preferences(bpy.context) is None  # not registered
    extension.register()
    try:
        assert cls.is_registered
        # Registered but not enabled through Blender (no add-on entry): still none.
        assert prefs_module.get_preferences() is None
        addon = bpy.context.preferences.addons.new()
        addon.module = EXT_NAME
        try:
            prefs = prefs_module.get_preferences(bpy.context)
            assert isinstance(prefs, cls)
            assert (prefs.worker_python, prefs.cache_dir, prefs.offline) == ("", "", False)
            assert (prefs.check_state, prefs.install_state) == ("NONE", "NONE")
            assert prefs.check_summary == prefs.install_log == prefs.install_log_path == ""
            assert cls.bl_rna.properties["worker_python"].subtype == "FILE_PATH"
            assert cls.bl_rna.properties["cache_dir"].subtype == "DIR_PATH"
        finally:
            extension.unregister()
            assert not cls.is_registered
            # The entry outlives the class (as after disabling): no preferences behind it.
            assert prefs_module.get_preferences(bpy.context) is None
            bpy.context.preferences.addons.remove(addon)
    finally:
        if cls.is_registered:
            extension.unregister()
    assert bpy.context.preferences.addons.get(EXT_NAME) is None


class _Layout:
    """Records what draw() puts in the layout."""

    def __init__(self, calls):
        self.calls = calls
        self.scale_y = 1.0

    def _child(self, *args, **kwargs):
        return _Layout(self.calls)

    column = row = box = _child

    def prop(self, data, name, **kwargs):
        self.calls.append(("prop", name))

    def operator(self, idname, **kwargs):
        self.calls.append(("operator", idname))

    def label(self, text="", icon="NONE"):
        self.calls.append(("label", text, icon))


def _draw(bpy, prefs, prefs_module) -> list:
    """The layout calls of the preferences' draw(), on a stand-in holding prefs' values."""
    calls = []

    class Fake:
        layout = _Layout(calls)

    for name in prefs.bl_rna.properties.keys():
        setattr(Fake, name, getattr(prefs, name))
    prefs_module.CLIPMESH_AddonPreferences.draw(Fake, bpy.context)
    return calls


@pytest.mark.blender
def test_draw_shows_settings_buttons_and_the_last_results(bpy, prefs, prefs_module, user_dir):
    prefs.check_state, prefs.check_summary = "ERROR", "The worker's Python lacks torch"
    prefs.install_state = "RUNNING"  # saved by a Blender that quit mid-install
    prefs.install_summary = "Step 2 of 2"
    prefs.install_log = "Collecting torch==2.14.1\nDownloading torch (900 MB)"
    calls = _draw(bpy, prefs, prefs_module)
    props = [c[1] for c in calls if c[0] == "prop"]
    assert props == ["worker_python", "cache_dir", "offline", "hang_timeout"]
    operators = [c[1] for c in calls if c[0] == "operator"]
    assert operators == ["clipmesh.check_worker", "clipmesh.install_dependencies"]
    for idname in operators:  # the buttons name registered operators
        group, name = idname.split(".")
        assert hasattr(bpy.types, f"{group.upper()}_OT_{name}"), idname
    labels = {c[1]: c[2] for c in calls if c[0] == "label"}
    assert labels["The worker's Python lacks torch"] == "ERROR"
    assert "Collecting torch==2.14.1" in labels and "Downloading torch (900 MB)" in labels
    # No install is running in this process, so a saved RUNNING is not shown as running.
    assert labels["Step 2 of 2"] == "ERROR"
    assert any(t.startswith("Dependencies go to: " + str(user_dir)) for t in labels)


@pytest.mark.blender
def test_draw_shows_a_check_that_is_running(bpy, prefs, prefs_module, monkeypatch):
    prefs.check_state, prefs.check_summary = "OK", "Python 3.11; torch 2.14.1; devices: cpu"
    running = types.SimpleNamespace(settings=types.SimpleNamespace(python="/py/bin/python3"))
    running.elapsed = 12.3
    monkeypatch.setattr(prefs_module, "running_check", lambda: running)
    calls = _draw(bpy, prefs, prefs_module)
    labels = {c[1]: c[2] for c in calls if c[0] == "label"}
    # The running check, not the last one's outcome, which it is about to replace.
    assert labels["Checking /py/bin/python3 (12 s)..."] == "SORTTIME"
    assert prefs.check_summary not in labels


@pytest.mark.blender
def test_worker_settings_defaults_without_preferences(
    bpy, extension, prefs_module, env_module, user_dir
):
    assert prefs_module.get_preferences(bpy.context) is None
    settings = env_module.worker_settings(None)
    assert settings == env_module.WorkerSettings(
        python=sys.executable,
        cache_dir="",
        offline=False,
        site_packages=str(user_dir / "site-packages"),
    )


@pytest.mark.blender
def test_worker_settings_from_preferences(bpy, prefs, env_module, user_dir, tmp_path):
    other_python = tmp_path / "env" / "bin" / "python3"
    prefs.worker_python = str(other_python)
    prefs.cache_dir = str(tmp_path / "hf")
    prefs.offline = True
    settings = env_module.worker_settings(prefs)
    assert settings.python == str(other_python)
    assert settings.cache_dir == str(tmp_path / "hf")
    assert settings.offline is True
    # Another interpreter gets a folder of its own (its wheels are not Blender's Python's).
    site = Path(settings.site_packages)
    assert site.parent == user_dir and site.name.startswith("site-packages-")
    assert site == env_module.site_packages_dir(str(other_python))
    assert env_module.site_packages_dir(sys.executable) == user_dir / "site-packages"
    assert env_module.site_packages_dir(str(tmp_path / "python")) != site
    # Empty again: Blender's own Python and its folder.
    prefs.worker_python = "  "
    assert env_module.worker_settings(prefs).python == sys.executable


@pytest.mark.blender
def test_worker_settings_of_any_object_with_the_fields(env_module, user_dir):
    # A function of its argument: no add-on state, so a script or a test may pass its own.
    given = types.SimpleNamespace(
        worker_python=" ~/py/bin/python3 ", cache_dir="~/hf", offline=1, hang_timeout=90
    )
    settings = env_module.worker_settings(given)
    assert settings.python == os.path.expanduser("~/py/bin/python3")
    assert settings.cache_dir == os.path.expanduser("~/hf") and settings.offline is True
    assert settings.hang_timeout_s == 90.0
    assert Path(settings.site_packages) == env_module.site_packages_dir(settings.python)


@pytest.mark.blender
def test_user_dir_is_blenders_extension_user_dir(bpy, env_module, monkeypatch):
    monkeypatch.delenv("CLIPMESH_USER_DIR", raising=False)
    monkeypatch.setattr(env_module, "ADDON_PACKAGE", "bl_ext.user_default.clipmesh")
    expected = bpy.utils.extension_path_user("bl_ext.user_default.clipmesh")
    assert env_module.user_dir() == Path(expected)
    assert Path(expected).parts[-3:] == (".user", "user_default", "clipmesh")
    # Loaded under a name that is no extension's (a legacy add-on install): Blender's config.
    monkeypatch.setattr(env_module, "ADDON_PACKAGE", "clipmesh_legacy")
    assert env_module.user_dir() == Path(bpy.utils.user_resource("CONFIG", path="clipmesh"))


def _settings(env_module, python=sys.executable, **kwargs):
    fields = {"python": python, "cache_dir": "", "offline": False, "site_packages": ""}
    fields.update(kwargs)
    return env_module.WorkerSettings(**fields)


@pytest.mark.blender
def test_extension_root_holds_the_engine(env_module):
    assert env_module.extension_root() == ROOT
    assert (env_module.extension_root() / "clipmesh" / "protocol.py").is_file()


@pytest.mark.blender
def test_worker_argv(env_module):
    settings = _settings(env_module, python="/opt/py/bin/python3")
    assert env_module.worker_argv(settings) == ["/opt/py/bin/python3", "-m", "clipmesh.worker"]
    assert env_module.worker_argv(settings, "clipmesh.bench", "a", "--b") == [
        "/opt/py/bin/python3",
        "-m",
        "clipmesh.bench",
        "a",
        "--b",
    ]


@pytest.mark.blender
def test_worker_env_pythonpath_order(env_module, tmp_path):
    base = {"PATH": "/usr/bin", "PYTHONPATH": os.pathsep.join(["/base/a", "/base/b"])}
    site = tmp_path / "site-packages"
    settings = _settings(env_module, site_packages=str(site))
    # The folder does not exist yet (nothing installed): not on the path, user site untouched.
    env = env_module.worker_env(settings, base)
    assert env["PYTHONPATH"].split(os.pathsep) == [str(ROOT), "/base/a", "/base/b"]
    assert "PYTHONNOUSERSITE" not in env
    site.mkdir()
    env = env_module.worker_env(settings, base)
    assert env["PYTHONPATH"].split(os.pathsep) == [str(ROOT), str(site), "/base/a", "/base/b"]
    assert env["PYTHONNOUSERSITE"] == "1"
    assert env["PYTHONUNBUFFERED"] == "1" and env["PYTHONSAFEPATH"] == "1"
    assert env["PATH"] == "/usr/bin"
    assert base == {"PATH": "/usr/bin", "PYTHONPATH": os.pathsep.join(["/base/a", "/base/b"])}
    assert env_module.worker_env(settings, {})["PYTHONPATH"].split(os.pathsep) == [
        str(ROOT),
        str(site),
    ]


@pytest.mark.blender
def test_worker_env_cache_and_offline(env_module, tmp_path):
    base = {"PATH": "/usr/bin"}
    env = env_module.worker_env(_settings(env_module), base)
    assert "HF_HUB_CACHE" not in env and "HF_HUB_OFFLINE" not in env
    cache = str(tmp_path / "hf")
    env = env_module.worker_env(_settings(env_module, cache_dir=cache, offline=True), base)
    assert env["HF_HUB_CACHE"] == cache
    assert env["HF_HUB_OFFLINE"] == "1"
    # Offline off does not undo a user's own offline setting.
    env = env_module.worker_env(_settings(env_module), {"HF_HUB_OFFLINE": "1"})
    assert env["HF_HUB_OFFLINE"] == "1"


REPORT_MODULE = """
import json, sys
import clipmesh.protocol, sitemarker
print(json.dumps({"protocol": clipmesh.protocol.__file__, "site": sitemarker.__file__,
                  "path": sys.path}))
"""


@pytest.mark.blender
def test_child_imports_the_engine_from_the_extension_root(env_module, worker_python, tmp_path):
    # Decoys where a careless setup would find them first: on the inherited PYTHONPATH, and in
    # the working directory (which "-m" puts first on sys.path unless PYTHONSAFEPATH is set).
    decoy_path, cwd, site = tmp_path / "inherited", tmp_path / "cwd", tmp_path / "site"
    for folder in (decoy_path, cwd):
        (folder / "clipmesh").mkdir(parents=True)
        (folder / "clipmesh" / "__init__.py").write_text(f"raise ImportError('decoy {folder}')\n")
    (decoy_path / "report_paths.py").write_text(REPORT_MODULE)
    site.mkdir()
    (site / "sitemarker.py").write_text("")
    settings = _settings(env_module, python=worker_python, site_packages=str(site))
    base = {**os.environ, "PYTHONPATH": str(decoy_path)}
    result = subprocess.run(
        env_module.worker_argv(settings, "report_paths"),
        env=env_module.worker_env(settings, base),
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert Path(report["protocol"]) == ROOT / "clipmesh" / "protocol.py"
    assert Path(report["site"]) == site / "sitemarker.py"
    path = [Path(p) for p in report["path"]]
    assert path.index(ROOT) < path.index(site) < path.index(decoy_path)
    assert cwd not in path
