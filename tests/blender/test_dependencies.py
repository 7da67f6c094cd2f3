"""The dependencies: the install plan per platform, the probe ("Check"), and the installer.

No network: the installer runs a fake ``python`` (a script written here) that prints pip-like
lines and records how it was called. The probe runs for real, in the ``worker_python`` (which
has torch) and in a venv made here without any packages (which really lacks torch).
"""

import importlib
import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from extension import ROOT

# Not another test module's name, so that no two of them share (or delete) a module.
EXT_NAME = "clipmesh_extension_dependencies_test"


@pytest.fixture(scope="module")
def deps(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.dependencies")


@pytest.fixture(scope="module")
def env_module(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.worker_env")


@pytest.fixture(scope="module")
def check(extension):
    return importlib.import_module(EXT_NAME + ".operators.check_worker")


@pytest.fixture(scope="module")
def installer(extension):
    return importlib.import_module(EXT_NAME + ".operators.install_dependencies")


@pytest.fixture(scope="module")
def bare_python(tmp_path_factory) -> str:
    """A Python with nothing installed: a venv without pip (no network needed)."""
    folder = tmp_path_factory.mktemp("bare") / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(folder)], check=True, timeout=120
    )
    python = folder / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")
    assert python.exists()
    return str(python)


# -- the requirement list ----------------------------------------------------------------------


def _pyproject_dependencies() -> list[str]:
    with (ROOT / "pyproject.toml").open("rb") as f:
        return tomllib.load(f)["project"]["dependencies"]


@pytest.mark.blender
def test_requirements_are_pyprojects_pins(deps):
    assert sorted(deps.REQUIREMENTS) == sorted(_pyproject_dependencies())
    assert len(set(deps.REQUIREMENTS)) == len(deps.REQUIREMENTS)
    assert all(r.count("==") == 1 for r in deps.REQUIREMENTS)
    assert set(deps.TORCH_REQUIREMENTS) == {
        r for r in deps.REQUIREMENTS if r.startswith(("torch==", "torchvision=="))
    }


@pytest.mark.blender
def test_probe_imports_every_requirement_and_the_engine(deps):
    names = {r.split("==")[0] for r in deps.REQUIREMENTS}
    assert names == set(deps.IMPORT_NAMES)
    assert set(deps.PROBE_MODULES) == {*deps.IMPORT_NAMES.values(), "clipmesh"}
    assert {"torch", "open_clip", "xatlas", "scipy"} <= set(deps.PROBE_MODULES)


@pytest.mark.blender
def test_numpy_pin_has_blenders_numpy_major_version(deps, bpy):
    import numpy  # the numpy bpy runs with

    (pin,) = [r for r in deps.REQUIREMENTS if r.startswith("numpy==")]
    assert pin.split("==")[1].split(".")[0] == numpy.__version__.split(".")[0]


# -- the install plan --------------------------------------------------------------------------

CUDA = "https://download.pytorch.org/whl/cu130"
CPU = "https://download.pytorch.org/whl/cpu"


@pytest.mark.blender
@pytest.mark.parametrize(
    ("platform", "machine", "gpu", "extra_index"),
    [
        ("linux", "x86_64", True, CUDA),
        ("linux", "x86_64", False, CPU),
        ("linux", "aarch64", False, CPU),
        ("win32", "AMD64", True, CUDA),
        ("win32", "AMD64", False, CPU),
        ("darwin", "arm64", False, None),
    ],
)
def test_install_command_per_platform(deps, tmp_path, platform, machine, gpu, extra_index):
    target = tmp_path / "site-packages"
    commands = deps.install_command("/py/bin/python3", target, platform, machine, gpu)
    assert commands[0] == ["/py/bin/python3", "-m", "pip", "--version"]
    assert len(commands) == 2
    install = commands[1]
    assert install[:4] == ["/py/bin/python3", "-m", "pip", "install"]
    assert install[install.index("--target") + 1] == str(target)
    assert "--upgrade" in install
    assert install[install.index("--index-url") + 1] == "https://pypi.org/simple"
    if extra_index is None:
        assert "--extra-index-url" not in install
    else:
        assert install[install.index("--extra-index-url") + 1] == extra_index
    # All requirements, once, in one resolution, after the options.
    assert install[-len(deps.REQUIREMENTS) :] == list(deps.REQUIREMENTS)
    assert not any(a.startswith("--") for a in install[-len(deps.REQUIREMENTS) :])


@pytest.mark.blender
def test_install_command_refuses_intel_macs(deps, tmp_path):
    with pytest.raises(deps.UnsupportedPlatform, match="Intel"):
        deps.install_command("python3", tmp_path, "darwin", "x86_64", False)


@pytest.mark.blender
def test_pip_ranks_the_torch_index_build_above_pypis(deps):
    # What the single resolution relies on, by pip's own version rules: the pin admits the
    # index's local build, and that build ranks above PyPI's plain one.
    from pip._vendor.packaging.specifiers import SpecifierSet
    from pip._vendor.packaging.version import Version

    (pin,) = [r for r in deps.TORCH_REQUIREMENTS if r.startswith("torch==")]
    version = pin.split("==")[1]
    for label in ("cpu", deps.TORCH_CUDA_TAG):
        local = Version(f"{version}+{label}")
        assert SpecifierSet(f"=={version}").contains(local)
        assert local > Version(version)


def _fake_tool(folder: Path, name: str, body: str) -> str:
    path = folder / name
    path.write_text(f"#!{sys.executable}\nimport sys\n{body}\n")
    path.chmod(0o755)
    return str(path)


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="a shebang script stands in for nvidia-smi")
def test_gpu_detection_asks_nvidia_smi(deps, tmp_path, monkeypatch):
    none, ok, broken = (tmp_path / d for d in ("none", "ok", "broken"))
    for folder in (none, ok, broken):
        folder.mkdir()
    _fake_tool(ok, "nvidia-smi", "print('GPU 0: NVIDIA Fake 80GB (UUID: GPU-0)')")
    _fake_tool(broken, "nvidia-smi", "print('NVIDIA-SMI has failed'); sys.exit(9)")
    monkeypatch.setenv("PATH", str(ok))
    assert deps.has_nvidia_gpu()
    command = deps.install_command("python3", tmp_path, "linux", "x86_64")[1]
    assert command[command.index("--extra-index-url") + 1] == CUDA
    for folder in (none, broken):
        monkeypatch.setenv("PATH", str(folder))
        assert not deps.has_nvidia_gpu()
        command = deps.install_command("python3", tmp_path, "linux", "x86_64")[1]
        assert command[command.index("--extra-index-url") + 1] == CPU


@pytest.mark.blender
def test_install_env_drops_pythonpath(deps):
    env = deps.install_env({"PATH": "/usr/bin", "PYTHONPATH": "/somewhere"})
    assert env == {"PATH": "/usr/bin", "PYTHONUNBUFFERED": "1", "PYTHONIOENCODING": "utf-8"}


# -- the probe ---------------------------------------------------------------------------------


def _settings(env_module, python, site_packages=""):
    return env_module.WorkerSettings(
        python=python, cache_dir="", offline=True, site_packages=site_packages
    )


@pytest.mark.blender
def test_probe_in_the_worker_python(check, env_module, worker_python):
    result = check.check_worker(_settings(env_module, worker_python))
    assert result.ok, result.message
    report = result.report
    assert report["missing"] == {}
    for module in ("torch", "open_clip", "xatlas", "scipy", "numpy"):
        assert report["versions"][module][0].isdigit(), report["versions"]
    # The engine the worker imports is this repository's (the extension root).
    assert Path(report["paths"]["clipmesh"]) == ROOT / "clipmesh" / "__init__.py"
    ids = [d["id"] for d in report["devices"]]
    assert ids[0] == "cpu"
    assert ("mps" in ids) == report["mps"]
    assert any(i.startswith("cuda:") for i in ids) == report["cuda"]
    assert "devices: cpu" in result.message
    assert f"torch {report['versions']['torch']}" in result.message


@pytest.mark.blender
def test_probe_names_the_missing_modules(check, env_module, bare_python):
    result = check.check_worker(_settings(env_module, bare_python))
    assert not result.ok
    missing = result.report["missing"]
    assert {"torch", "open_clip", "xatlas", "scipy"} <= set(missing)
    assert missing["torch"].startswith("ModuleNotFoundError")
    assert "clipmesh" not in missing  # the engine itself comes from the extension root
    assert "Traceback" not in result.message
    for name in ("torch", "open_clip", "xatlas", "scipy", "open-clip-torch"):
        assert name in result.message
    assert "Install Dependencies" in result.message


@pytest.mark.blender
def test_check_of_a_python_that_is_not_there(check, env_module, tmp_path):
    result = check.check_worker(_settings(env_module, str(tmp_path / "no" / "python")))
    assert not result.ok and result.report is None
    assert "not found" in result.message and str(tmp_path / "no" / "python") in result.message


@pytest.mark.blender
def test_check_of_a_program_that_prints_no_report(check, env_module, tmp_path):
    fake = _fake_tool(tmp_path, "python", "print('Fatal Python error: boom'); sys.exit(3)")
    result = check.check_worker(_settings(env_module, fake))
    assert not result.ok
    assert "exit 3" in result.message and "Fatal Python error: boom" in result.message


@pytest.mark.blender
def test_parse_probe(deps):
    report = {"versions": {"torch": "2"}, "missing": {}, "devices": [{"id": "cpu"}]}
    noisy = f"UserWarning: something\n{deps.PROBE_MARKER}{json.dumps(report)}\ntrailing\n"
    assert deps.parse_probe(noisy) == report
    with pytest.raises(ValueError, match="no probe report"):
        deps.parse_probe("Traceback (most recent call last):\n")
    with pytest.raises(ValueError):
        deps.parse_probe(deps.PROBE_MARKER + "[1, 2]")
    with pytest.raises(ValueError, match="devices"):
        deps.parse_probe(deps.PROBE_MARKER + json.dumps({"versions": {}, "missing": {}}))


@pytest.mark.blender
def test_summary_when_the_engine_itself_is_missing(deps):
    report = {"versions": {}, "missing": {"clipmesh": "ModuleNotFoundError: x"}, "devices": []}
    ok, message = deps.summarize_probe(report)
    assert not ok and "reinstall the extension" in message


@pytest.mark.blender
def test_check_operator_stores_the_outcome(bpy, prefs, bare_python, worker_python):
    prefs.worker_python = bare_python
    with pytest.raises(RuntimeError, match=r"lacks .*torch"):
        bpy.ops.clipmesh.check_worker()
    assert prefs.check_state == "ERROR" and "torch" in prefs.check_summary
    prefs.worker_python = worker_python
    assert bpy.ops.clipmesh.check_worker() == {"FINISHED"}
    assert prefs.check_state == "OK" and "devices: cpu" in prefs.check_summary


# -- the installer -----------------------------------------------------------------------------

FAKE_PIP = """
import json, os, subprocess, time
with open({record!r}, "a") as f:
    f.write(json.dumps(sys.argv[1:]) + "\\n")
args = sys.argv[1:]
MODE = {mode!r}
if args[:3] == ["-m", "pip", "--version"]:
    if MODE == "nopip":
        print(sys.argv[0] + ": No module named pip", flush=True)
        sys.exit(1)
    print("pip 24.0 from /fake/site-packages/pip (python 3.11)", flush=True)
    sys.exit(0)
for req in [a for a in args if "==" in a]:
    print("Collecting " + req, flush=True)
    print("  Downloading " + req.replace("==", "-") + "-py3-none-any.whl (1.0 MB)", flush=True)
    if MODE == "fail":
        print("ERROR: Could not find a version that satisfies the requirement " + req)
        print("ERROR: No matching distribution found for " + req)
        sys.exit(1)
    if MODE == "hang":
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        with open({pids!r}, "w") as f:
            json.dump([os.getpid(), child.pid], f)
        print("Downloading the rest", flush=True)
        time.sleep(120)
print("Installing collected packages: " + ", ".join(args[-3:]), flush=True)
print("Successfully installed " + " ".join(args[-3:]), flush=True)
"""


class Fake:
    def __init__(self, folder: Path, mode: str):
        folder.mkdir(parents=True, exist_ok=True)
        self.record = folder / "calls.jsonl"
        self.pids = folder / "pids.json"
        body = FAKE_PIP.format(record=str(self.record), mode=mode, pids=str(self.pids))
        self.python = _fake_tool(folder, "python", body)

    def calls(self) -> list[list[str]]:
        if not self.record.exists():
            return []
        return [json.loads(line) for line in self.record.read_text().splitlines()]


def _commands(deps, fake: Fake, target: Path):
    return deps.install_command(fake.python, target, "linux", "x86_64", False)


def _poll_until(job, done, timeout: float = 30.0):
    samples = []
    deadline = time.monotonic() + timeout
    while not done(job):
        assert time.monotonic() < deadline, list(job.lines)
        job.poll()
        samples.append(job.progress)
        time.sleep(0.02)
    return samples


def _alive(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    if stat.exists():
        # A killed child that nobody reaped yet is a zombie: dead for our purpose.
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_installer_success(deps, installer, tmp_path):
    fake = Fake(tmp_path / "fake", "ok")
    commands = _commands(deps, fake, tmp_path / "site-packages")
    log_path = tmp_path / "logs" / "install.log"
    job = installer.InstallJob(commands, deps.install_env(), log_path, keep=4)
    assert job.state == "PENDING" and job.progress == 0.0
    job.start()
    samples = _poll_until(job, lambda j: j.state != "RUNNING")
    assert job.state == "FINISHED" and job.returncode == 0
    assert samples == sorted(samples) and samples[-1] == job.progress == 1.0
    # Both commands ran, in order, as planned.
    assert fake.calls() == [c[1:] for c in commands]
    text = log_path.read_text(encoding="utf-8").splitlines()
    assert text[0].startswith("$ ") and "pip --version" in text[0]
    assert "pip 24.0 from /fake/site-packages/pip (python 3.11)" in text
    for req in deps.REQUIREMENTS:
        assert f"Collecting {req}" in text
    assert text[-1].startswith("Successfully installed")
    assert list(job.lines) == text[-4:]
    assert str(tmp_path / "site-packages") in job.summary()


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_installer_failure_keeps_the_log(deps, installer, tmp_path):
    fake = Fake(tmp_path / "fake", "fail")
    log_path = tmp_path / "install.log"
    job = installer.InstallJob(
        _commands(deps, fake, tmp_path / "target"), deps.install_env(), log_path
    )
    job.start()
    _poll_until(job, lambda j: j.state != "RUNNING")
    assert job.state == "FAILED" and job.returncode == 1 and job.step == 1
    assert job.progress < 1.0
    error = "ERROR: No matching distribution found for torch==2.14.1"
    assert error in job.lines and error in log_path.read_text()
    assert error in job.summary() and "exit status 1 from step 2" in job.summary()


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_installer_stops_at_the_first_failing_command(deps, installer, tmp_path):
    fake = Fake(tmp_path / "fake", "nopip")
    commands = _commands(deps, fake, tmp_path / "target")
    job = installer.InstallJob(commands, deps.install_env(), tmp_path / "install.log")
    job.start()
    _poll_until(job, lambda j: j.state != "RUNNING")
    assert job.state == "FAILED" and job.step == 0
    assert fake.calls() == [commands[0][1:]]  # pip install never ran
    assert any("No module named pip" in line for line in job.lines)


@pytest.mark.blender
def test_installer_of_a_python_that_is_not_there(deps, installer, tmp_path):
    missing = str(tmp_path / "nowhere" / "python")
    commands = deps.install_command(missing, tmp_path / "target", "linux", "x86_64", False)
    job = installer.InstallJob(commands, deps.install_env(), tmp_path / "install.log")
    job.start()
    assert job.poll() == "FAILED"
    assert "cannot start" in job.error and missing in job.error


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_installer_cancel_kills_pip_and_what_it_started(deps, installer, tmp_path):
    fake = Fake(tmp_path / "fake", "hang")
    log_path = tmp_path / "install.log"
    job = installer.InstallJob(
        _commands(deps, fake, tmp_path / "target"), deps.install_env(), log_path
    )
    job.start()
    _poll_until(job, lambda j: "Downloading the rest" in j.lines)
    pip_pid, child_pid = json.loads(fake.pids.read_text())
    assert _alive(pip_pid) and _alive(child_pid)
    started = time.monotonic()
    job.cancel()
    assert time.monotonic() - started < 5.0
    assert job.state == "CANCELLED" and job.poll() == "CANCELLED"
    deadline = time.monotonic() + 5.0
    while _alive(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pip_pid)
    assert not _alive(child_pid)
    assert log_path.read_text().splitlines()[-1] == "# cancelled"


# -- the operator ------------------------------------------------------------------------------


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_install_operator_headless(bpy, prefs, deps, env_module, tmp_path, user_dir):
    fake = Fake(tmp_path / "fake-ok", "ok")
    prefs.worker_python = fake.python
    assert bpy.ops.clipmesh.install_dependencies() == {"FINISHED"}
    assert prefs.install_state == "OK"
    (_, install) = fake.calls()
    # Into this interpreter's own folder in the user directory.
    target = install[install.index("--target") + 1]
    assert (
        Path(target)
        == env_module.site_packages_dir(fake.python)
        == user_dir / Path(target).relative_to(user_dir)
    )
    log_path = Path(prefs.install_log_path)
    assert log_path == user_dir / "install.log"
    lines = log_path.read_text().splitlines()
    assert prefs.install_log.splitlines() == lines[-20:]

    failing = Fake(tmp_path / "fake-fail", "fail")
    prefs.worker_python = failing.python
    with pytest.raises(RuntimeError, match="No matching distribution found for torch"):
        bpy.ops.clipmesh.install_dependencies()
    assert prefs.install_state == "ERROR"
    assert "No matching distribution found for torch" in prefs.install_summary
    assert prefs.install_log.splitlines()[-1].startswith("# failed")


class _WindowManager:
    def __init__(self):
        self.calls = []
        self.windows = []

    def progress_begin(self, low, high):
        self.calls.append(("begin", low, high))

    def progress_update(self, value):
        self.calls.append(("update", value))

    def progress_end(self):
        self.calls.append(("end",))

    def event_timer_add(self, step, window=None):
        self.calls.append(("timer_add", step))
        return "timer"

    def event_timer_remove(self, timer):
        self.calls.append(("timer_remove", timer))

    def modal_handler_add(self, operator):
        self.calls.append(("modal_handler_add",))


class _Event:
    def __init__(self, type, value="NOTHING"):
        self.type, self.value = type, value


def _fake_operator(installer):
    cls = installer.CLIPMESH_OT_install_dependencies

    class Operator:
        _begin, _store, _finish = cls._begin, cls._store, cls._finish
        invoke, modal = cls.invoke, cls.modal

        def __init__(self):
            self.reports = []

        def report(self, kind, message):
            self.reports.append((kind, message))

    return Operator()


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_install_operator_modal(bpy, prefs, installer, tmp_path):
    # Blender refuses INVOKE_DEFAULT without a UI, so invoke and modal run on a stand-in
    # operator and context, with the real preferences.
    class Context:
        preferences = bpy.context.preferences
        window_manager = _WindowManager()
        window = None

    fake = Fake(tmp_path / "fake-ok", "ok")
    prefs.worker_python = fake.python
    operator, wm = _fake_operator(installer), Context.window_manager
    assert operator.invoke(Context, _Event("LEFTMOUSE", "PRESS")) == {"RUNNING_MODAL"}
    assert installer.is_installing() and prefs.install_state == "RUNNING"
    assert not bpy.ops.clipmesh.install_dependencies.poll()
    assert not bpy.ops.clipmesh.check_worker.poll()
    assert operator.modal(Context, _Event("MOUSEMOVE")) == {"PASS_THROUGH"}
    deadline = time.monotonic() + 30
    result = {"PASS_THROUGH"}
    while result == {"PASS_THROUGH"}:
        assert time.monotonic() < deadline
        time.sleep(0.02)
        result = operator.modal(Context, _Event("TIMER"))
    assert result == {"FINISHED"} and prefs.install_state == "OK"
    assert not installer.is_installing() and bpy.ops.clipmesh.install_dependencies.poll()
    names = [c[0] for c in wm.calls]
    assert names[:3] == ["begin", "timer_add", "modal_handler_add"]
    assert names[-2:] == ["timer_remove", "end"]
    updates = [c[1] for c in wm.calls if c[0] == "update"]
    assert updates == sorted(updates) and updates[-1] == 100
    assert operator.reports[-1][0] == {"INFO"}

    # Esc kills pip.
    hanging = Fake(tmp_path / "fake-hang", "hang")
    prefs.worker_python = hanging.python
    operator = _fake_operator(installer)
    assert operator.invoke(Context, _Event("LEFTMOUSE", "PRESS")) == {"RUNNING_MODAL"}
    deadline = time.monotonic() + 30
    while not hanging.pids.exists() or "Downloading the rest" not in prefs.install_log:
        assert time.monotonic() < deadline
        time.sleep(0.02)
        assert operator.modal(Context, _Event("TIMER")) == {"PASS_THROUGH"}
    pip_pid, _ = json.loads(hanging.pids.read_text())
    assert operator.modal(Context, _Event("ESC", "PRESS")) == {"CANCELLED"}
    assert not _alive(pip_pid)
    assert prefs.install_state == "CANCELLED" and not installer.is_installing()
    assert operator.reports[-1][0] == {"WARNING"}


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_cancel_install_on_unregister_kills_pip(bpy, prefs, installer, tmp_path):
    class Context:
        preferences = bpy.context.preferences
        window_manager = _WindowManager()
        window = None

    hanging = Fake(tmp_path / "fake-hang", "hang")
    prefs.worker_python = hanging.python
    operator = _fake_operator(installer)
    assert operator.invoke(Context, _Event("NONE")) == {"RUNNING_MODAL"}
    deadline = time.monotonic() + 30
    while not hanging.pids.exists():
        assert time.monotonic() < deadline
        time.sleep(0.02)
        operator.modal(Context, _Event("TIMER"))
    pip_pid, _ = json.loads(hanging.pids.read_text())
    installer.cancel_install()
    assert not installer.is_installing() and not _alive(pip_pid)
