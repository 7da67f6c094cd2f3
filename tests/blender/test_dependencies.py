"""The dependencies: the install plan per platform, the probe ("Check"), and the installer.

No network: the installer runs a fake ``python`` (a script written here) that prints pip-like
lines and records how it was called. The probe runs for real, in the ``worker_python`` (which
has torch) and in a venv made here without any packages (which really lacks torch).
"""

import importlib
import json
import logging
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from extension import ROOT
from processes import is_alive, wait_dead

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
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.worker_check")


@pytest.fixture(scope="module")
def check_operator(extension):
    return importlib.import_module(EXT_NAME + ".operators.check_worker")


@pytest.fixture(scope="module")
def installer(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.install_job")


@pytest.fixture(scope="module")
def install_operator(extension):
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
    for label in ("cpu", *(b.tag for b in deps.TORCH_CUDA_BUILDS)):
        local = Version(f"{version}+{label}")
        assert SpecifierSet(f"=={version}").contains(local)
        assert local > Version(version)


def _fake_tool(folder: Path, name: str, body: str) -> str:
    path = folder / name
    path.write_text(f"#!{sys.executable}\nimport sys\n{body}\n")
    path.chmod(0o755)
    return str(path)


# -- the NVIDIA driver and the CUDA build -----------------------------------------------------

CU126 = "https://download.pytorch.org/whl/cu126"
SMI_ARGS = ["--query-gpu=driver_version,name", "--format=csv,noheader"]


def _fake_smi(folder: Path, stdout: str, status: int = 0, sleep: float = 0.0) -> Path:
    """A fake ``nvidia-smi`` in ``folder``: prints ``stdout`` for the driver query and exits
    with ``status``; any other arguments fail, as a real one with an unknown option would."""
    folder.mkdir(parents=True, exist_ok=True)
    body = (
        "import time\n"
        f"if sys.argv[1:] != {SMI_ARGS!r}:\n"
        "    print('Invalid combination of input arguments.'); sys.exit(2)\n"
        f"time.sleep({sleep!r})\n"
        f"sys.stdout.write({stdout!r})\n"
        f"sys.exit({status!r})"
    )
    _fake_tool(folder, "nvidia-smi", body)
    return folder


def _extra_index(commands) -> str:
    install = commands[1]
    return install[install.index("--extra-index-url") + 1]


@pytest.mark.blender
def test_cuda_build_table(deps):
    # Moving the torch pin must come with a look at the builds of the new release (RELEASE.md's
    # matrix) and their drivers (NVIDIA's tables): the comment above TORCH_CUDA_BUILDS.
    assert "torch==2.14.1" in deps.TORCH_REQUIREMENTS, "re-check TORCH_CUDA_BUILDS for the pin"
    builds = deps.TORCH_CUDA_BUILDS
    assert [b.tag for b in builds] == ["cu130", "cu126"]
    assert deps.TORCH_CUDA_TAG == builds[0].tag == "cu130"
    for build in builds:
        assert build.tag == "cu" + build.cuda.replace(".", "")
        assert build.index_url == f"https://download.pytorch.org/whl/{build.tag}"
        for platform in ("linux", "win32"):
            assert deps.driver_version_key(build.driver_for(platform)) is not None
    # Newest first, and each newer build needs a newer driver.
    for platform in ("linux", "win32"):
        keys = [deps.driver_version_key(b.driver_for(platform)) for b in builds]
        assert keys == sorted(keys, reverse=True)
    # The minor-version-compatibility minimums, which differ between Linux and Windows for 12.x.
    cu126 = builds[1]
    assert (cu126.driver_for("linux"), cu126.driver_for("win32")) == ("525.60.13", "528.33")
    assert (builds[0].driver_for("linux"), builds[0].driver_for("win32")) == ("580", "580")


@pytest.mark.blender
def test_driver_version_key(deps):
    key = deps.driver_version_key
    assert key("550.54.15") == (550, 54, 15)
    assert key(" 581.57 ") == (581, 57)
    assert key("580") < key("580.65.06") < key("580.65.6.1") < key("595")
    assert key("525.60.13") > key("525.60.12") > key("525.8")
    for bad in ("", "abc", "1..2", "550.54a", "[N/A]", "-1", "5 50"):
        assert key(bad) is None, bad


@pytest.mark.blender
def test_parse_nvidia_smi(deps):
    one = deps.parse_nvidia_smi("595.45.04, NVIDIA GeForce RTX 4090\n")
    assert one == deps.NvidiaSmi("595.45.04", ("NVIDIA GeForce RTX 4090",))
    two = deps.parse_nvidia_smi("550.54.15, NVIDIA A100\n\n550.54.15, NVIDIA L40S\n")
    assert two.driver == "550.54.15" and two.gpus == ("NVIDIA A100", "NVIDIA L40S")
    # Should two lines ever differ, the older driver counts.
    assert deps.parse_nvidia_smi("595.45.04, A\n575.57.08, B\n").driver == "575.57.08"
    # A warning line among the GPUs is skipped; only warnings: no usable GPU.
    noisy = deps.parse_nvidia_smi("WARNING: infoROM is corrupted at gpu 0000:01:00.0\n580.82, X\n")
    assert noisy.driver == "580.82" and noisy.gpus == ("X",)
    garbage = deps.parse_nvidia_smi("No devices were found\n")
    assert garbage.driver is None and "No devices were found" in garbage.reason
    assert deps.parse_nvidia_smi("").reason == "nvidia-smi lists no GPU"


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="a shebang script stands in for nvidia-smi")
@pytest.mark.parametrize(
    ("platform", "line", "extra_index", "message"),
    [
        (
            "linux",
            "595.45.04, NVIDIA GeForce RTX 4090",
            CUDA,
            "NVIDIA driver 595.45.04 (NVIDIA GeForce RTX 4090): installing torch's CUDA 13.0 "
            "build (cu130)",
        ),
        ("linux", "580.65.06, NVIDIA H100", CUDA, "installing torch's CUDA 13.0 build (cu130)"),
        (
            "linux",
            "575.57.08, NVIDIA GeForce RTX 4080",
            CU126,
            "NVIDIA driver 575.57.08 (NVIDIA GeForce RTX 4080): installing torch's CUDA 12.6 "
            "build (cu126); its CUDA 13.0 build needs driver 580 or later",
        ),
        # An LTS distribution's driver, older than the CUDA 12.6 toolkit's own 560.28.03.
        ("linux", "535.183.01, Tesla T4", CU126, "installing torch's CUDA 12.6 build (cu126)"),
        ("linux", "525.60.13, Tesla T4", CU126, "installing torch's CUDA 12.6 build (cu126)"),
        (
            "linux",
            "525.60.12, Tesla T4",
            CPU,
            "NVIDIA driver 525.60.12 is older than the 525.60.13 that torch's CUDA 12.6 build "
            "needs: installing the CPU build; update the driver to use the GPU",
        ),
        (
            "linux",
            "470.82.01, NVIDIA GeForce GTX 1080",
            CPU,
            "NVIDIA driver 470.82.01 is older than the 525.60.13 that torch's CUDA 12.6 build "
            "needs: installing the CPU build; update the driver to use the GPU",
        ),
        # Windows' minimums differ: 527.41 runs CUDA 12.x on Linux, not on Windows.
        ("linux", "527.41, NVIDIA RTX A4000", CU126, "installing torch's CUDA 12.6 build"),
        (
            "win32",
            "527.41, NVIDIA RTX A4000",
            CPU,
            "NVIDIA driver 527.41 is older than the 528.33 that torch's CUDA 12.6 build needs: "
            "installing the CPU build; update the driver to use the GPU",
        ),
        ("win32", "528.33, NVIDIA RTX A4000", CU126, "installing torch's CUDA 12.6 build"),
        ("win32", "581.57, NVIDIA GeForce RTX 5090", CUDA, "installing torch's CUDA 13.0 build"),
        (
            "linux",
            "595.45.04, NVIDIA A100-SXM4-80GB\n595.45.04, NVIDIA A100-SXM4-80GB\n",
            CUDA,
            "NVIDIA driver 595.45.04 (NVIDIA A100-SXM4-80GB, NVIDIA A100-SXM4-80GB): installing "
            "torch's CUDA 13.0 build (cu130)",
        ),
    ],
)
def test_install_picks_the_build_the_driver_runs(
    deps, tmp_path, monkeypatch, caplog, platform, line, extra_index, message
):
    monkeypatch.setenv("PATH", str(_fake_smi(tmp_path / "bin", line + "\n")))
    machine = "AMD64" if platform == "win32" else "x86_64"
    with caplog.at_level(logging.INFO):
        plan = deps.install_plan("python3", tmp_path, platform, machine)
    assert deps.has_nvidia_gpu()
    assert _extra_index(plan.commands) == extra_index
    assert message in plan.torch.message
    assert plan.torch.gpu_unused == (extra_index == CPU)
    assert (plan.torch.build is None) == (extra_index == CPU)
    # The same through the older entry points, and in the log.
    assert deps.install_command("python3", tmp_path, platform, machine) == plan.commands
    assert deps.torch_index_url(platform, machine, deps.read_nvidia_smi()) == extra_index
    logged = [r for r in caplog.records if r.getMessage() == f"torch: {plan.torch.message}"]
    assert logged and logged[0].levelno == (logging.WARNING if extra_index == CPU else logging.INFO)


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="a shebang script stands in for nvidia-smi")
@pytest.mark.parametrize(
    ("stdout", "status", "reason"),
    [
        (None, 0, "nvidia-smi is not on PATH (no NVIDIA driver)"),
        (
            "NVIDIA-SMI has failed because it couldn't communicate with the NVIDIA driver. Make "
            "sure that the latest NVIDIA driver is installed and running.\n",
            9,
            "nvidia-smi failed (exit 9): NVIDIA-SMI has failed because it couldn't communicate",
        ),
        ("Segmentation fault\n", 1, "nvidia-smi failed (exit 1): Segmentation fault"),
        (
            "\x00\x01 binary junk\n",
            0,
            "nvidia-smi printed no driver version: '\\x00\\x01 binary junk'",
        ),
        ("", 0, "nvidia-smi lists no GPU"),
        ("[N/A], NVIDIA Fake\n", 0, "nvidia-smi printed no driver version: '[N/A], NVIDIA Fake'"),
    ],
)
def test_no_usable_gpu_when_nvidia_smi_fails(
    deps, tmp_path, monkeypatch, caplog, stdout, status, reason
):
    folder = tmp_path / "bin"
    folder.mkdir()
    if stdout is not None:
        _fake_smi(folder, stdout, status)
    monkeypatch.setenv("PATH", str(folder))
    with caplog.at_level(logging.INFO):
        smi = deps.read_nvidia_smi()
        plan = deps.install_plan("python3", tmp_path, "linux", "x86_64")
    assert smi.driver is None and smi.reason.startswith(reason), smi.reason
    assert not deps.has_nvidia_gpu()
    assert _extra_index(plan.commands) == CPU
    assert plan.torch.message == f"No usable NVIDIA GPU ({smi.reason}): installing the CPU build"
    assert not plan.torch.gpu_unused  # no driver version: nothing to name
    assert f"no usable NVIDIA GPU: {smi.reason}" in [r.getMessage() for r in caplog.records]


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="a shebang script stands in for nvidia-smi")
def test_nvidia_smi_that_hangs(deps, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(_fake_smi(tmp_path / "bin", "595.45.04, X\n", sleep=30)))
    started = time.monotonic()
    smi = deps.read_nvidia_smi(timeout=0.5)
    assert time.monotonic() - started < 10
    assert smi.driver is None and smi.reason == "nvidia-smi did not answer within 0.5 s"
    choice = deps.choose_torch_build("linux", "x86_64", smi)
    assert choice.index_url == CPU and "did not answer within 0.5 s" in choice.message


@pytest.mark.blender
def test_choose_torch_build_without_nvidia_smi(deps):
    assert deps.choose_torch_build("linux", "x86_64", True).build.tag == "cu130"
    assert deps.choose_torch_build("win32", "AMD64", False).index_url == CPU
    mac = deps.choose_torch_build("darwin", "arm64", deps.NvidiaSmi("595.45.04"))
    assert mac.index_url is None and mac.build is None
    with pytest.raises(deps.UnsupportedPlatform, match="Intel"):
        deps.choose_torch_build("darwin", "x86_64", False)


@pytest.mark.blender
def test_install_plan_on_macos_does_not_ask_nvidia_smi(deps, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("nvidia-smi asked on macOS")

    monkeypatch.setattr(deps, "read_nvidia_smi", refuse)
    plan = deps.install_plan("python3", tmp_path, "darwin", "arm64")
    assert "--extra-index-url" not in plan.commands[1]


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


def _cuda_report(torch_cuda, platform="linux", cuda=False, errors=None):
    return {
        "python": "3.11.9",
        "platform": platform,
        "machine": "AMD64" if platform == "win32" else "x86_64",
        "versions": {"torch": "2.14.1", "open_clip": "4.3.0", "xatlas": "0.0.11"},
        "missing": {},
        "cuda": cuda,
        "torch_cuda": torch_cuda,
        "devices": [{"id": "cpu", "name": "x86_64"}],
        "errors": errors or {},
    }


@pytest.mark.blender
@pytest.mark.parametrize(
    ("torch_cuda", "platform", "driver", "line"),
    [
        (
            "13.0",
            "linux",
            "550.54",
            "CUDA not usable: driver 550.54, this torch needs 580 or later (CUDA 13.0): press "
            "Install Dependencies again for torch's CUDA 12.6 build, or update the NVIDIA driver "
            "to 580 or later",
        ),
        (
            "12.6",
            "win32",
            "527.41",
            "CUDA not usable: driver 527.41, this torch needs 528.33 or later (CUDA 12.6): update "
            "the NVIDIA driver to 528.33 or later",
        ),
        (
            "12.8",
            "linux",
            "470.82.01",
            "CUDA not usable: driver 470.82.01, this torch needs 525.60.13 or later (CUDA 12.8): "
            "update the NVIDIA driver to 525.60.13 or later",
        ),
        (
            None,
            "linux",
            "595.45.04",
            "CUDA not usable: driver 595.45.04 sees a GPU, but this torch is a CPU build: press "
            "Install Dependencies again (it installs torch's CUDA 13.0 build)",
        ),
        (
            None,
            "win32",
            "470.82",
            "CUDA not usable: driver 470.82, this torch is a CPU build, and torch's CUDA builds "
            "need driver 528.33 or later: update the NVIDIA driver, then press Install "
            "Dependencies again",
        ),
        (
            "11.8",
            "linux",
            "595.45.04",
            "CUDA not usable: driver 595.45.04, this torch is built for CUDA 11.8: press Install "
            "Dependencies again",
        ),
    ],
)
def test_summary_when_the_driver_keeps_cuda_from_torch(deps, torch_cuda, platform, driver, line):
    report = _cuda_report(torch_cuda, platform)
    ok, message = deps.summarize_probe(report, deps.NvidiaSmi(driver, ("NVIDIA Fake",)))
    # The worker runs (on the CPU); the reason is a line of its own, after the versions.
    assert ok
    first, second = message.split("\n")
    assert first.startswith("Python 3.11.9; torch 2.14.1") and "devices: cpu" in first
    assert second == line == deps.cuda_problem(report, deps.NvidiaSmi(driver))


@pytest.mark.blender
def test_summary_when_the_driver_is_new_enough_but_cuda_fails(deps):
    said = "CUDA initialization: Unexpected error from cudaGetDeviceCount()"
    report = _cuda_report("13.0", errors={"cuda": said})
    ok, message = deps.summarize_probe(report, deps.NvidiaSmi("595.45.04"))
    assert ok and message.endswith(
        "CUDA not usable: driver 595.45.04 is new enough for this torch (CUDA 13.0 needs 580), "
        f"but torch finds no usable GPU: {said}"
    )


@pytest.mark.blender
def test_summary_says_nothing_of_cuda_where_there_is_nothing_to_say(deps):
    no_gpu = deps.NvidiaSmi(None, reason="nvidia-smi is not on PATH (no NVIDIA driver)")
    quiet = [
        (_cuda_report("13.0", cuda=True), deps.NvidiaSmi("550.54")),  # CUDA works
        (_cuda_report("13.0"), None),  # nvidia-smi not asked
        (_cuda_report("13.0"), no_gpu),
        (_cuda_report(None, platform="darwin"), deps.NvidiaSmi("550.54")),
    ]
    for report, nvidia in quiet:
        ok, message = deps.summarize_probe(report, nvidia)
        assert ok and "\n" not in message and "CUDA not usable" not in message, message
        assert deps.cuda_problem(report, nvidia) == ""
    # Without torch the summary is about what is missing.
    report = _cuda_report(None)
    del report["versions"]["torch"]
    report["missing"] = {"torch": "ModuleNotFoundError: No module named 'torch'"}
    ok, message = deps.summarize_probe(report, deps.NvidiaSmi("550.54"))
    assert not ok and "CUDA not usable" not in message


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="a shebang script stands in for nvidia-smi")
def test_check_asks_nvidia_smi_when_torch_has_no_cuda(
    check, env_module, worker_python, tmp_path, monkeypatch
):
    smi = _fake_smi(tmp_path / "bin", "550.54.15, NVIDIA Fake GPU\n")
    monkeypatch.setenv("PATH", f"{smi}{os.pathsep}{os.environ.get('PATH', '')}")
    result = check.check_worker(_settings(env_module, worker_python))
    assert result.ok, result.message
    if result.report["cuda"]:
        pytest.skip("the worker's torch has a CUDA device here")
    torch_cuda = result.report.get("torch_cuda")
    if torch_cuda is None:
        expected = "CUDA not usable: driver 550.54.15 sees a GPU, but this torch is a CPU build"
    elif torch_cuda.startswith("13."):
        expected = (
            f"CUDA not usable: driver 550.54.15, this torch needs 580 or later (CUDA {torch_cuda})"
        )
    else:
        expected = "CUDA not usable: driver 550.54.15 is new enough for this torch"
    assert result.cuda_problem.startswith(expected), result.cuda_problem
    assert result.message.endswith("\n" + result.cuda_problem)


# Blender refuses INVOKE_DEFAULT without a UI, so invoke and modal run on stand-ins for the
# operator, the window manager and the events, with the real preferences.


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


def _fake_check_operator(check_operator):
    cls = check_operator.CLIPMESH_OT_check_worker

    class Operator:
        _conclude, _end_feedback = cls._conclude, cls._end_feedback
        execute, invoke, modal = cls.execute, cls.invoke, cls.modal
        _timer = _job = None

        def __init__(self):
            self.reports = []

        def report(self, kind, message):
            self.reports.append((kind, message))

    return Operator()


SLOW_PROBE = """
import json, time
time.sleep({sleep!r})
report = {{"python": "3.11.9", "platform": "darwin", "versions": {{"torch": "2.14.1"}},
          "missing": {{}}, "devices": [{{"id": "cpu"}}]}}
print({marker!r} + json.dumps(report), flush=True)
"""


@pytest.mark.blender
def test_check_operator_warns_when_cuda_is_not_usable(
    bpy, prefs, check, check_operator, monkeypatch
):
    problem = "CUDA not usable: driver 550.54, this torch needs 580 or later (CUDA 13.0): ..."
    results = {
        "cuda": check.CheckResult(True, f"Python 3.11; devices: cpu\n{problem}", {}, problem),
        "fine": check.CheckResult(True, "Python 3.11; devices: cpu", {}),
    }

    class Context:
        preferences = bpy.context.preferences
        window = None

    for name, kind in (("cuda", {"WARNING"}), ("fine", {"INFO"})):
        monkeypatch.setattr(check, "check_worker", lambda settings, r=results[name]: r)
        operator = _fake_check_operator(check_operator)
        assert operator.execute(Context) == {"FINISHED"}
        assert operator.reports == [(kind, results[name].message)]
        assert prefs.check_state == "OK" and prefs.check_summary == results[name].message


@pytest.mark.blender
def test_check_operator_stores_the_outcome(bpy, prefs, bare_python, worker_python):
    prefs.worker_python = bare_python
    with pytest.raises(RuntimeError, match=r"lacks .*torch"):
        bpy.ops.clipmesh.check_worker()
    assert prefs.check_state == "ERROR" and "torch" in prefs.check_summary
    prefs.worker_python = worker_python
    assert bpy.ops.clipmesh.check_worker() == {"FINISHED"}
    assert prefs.check_state == "OK" and "devices: cpu" in prefs.check_summary


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_check_operator_runs_the_probe_off_the_ui_thread(
    bpy, prefs, deps, check, check_operator, tmp_path
):
    class Context:
        preferences = bpy.context.preferences
        window_manager = _WindowManager()
        window = None

    sleep = 3.0
    prefs.worker_python = _fake_tool(
        tmp_path, "python", SLOW_PROBE.format(sleep=sleep, marker=deps.PROBE_MARKER)
    )
    operator, wm = _fake_check_operator(check_operator), Context.window_manager
    started = time.monotonic()
    assert operator.invoke(Context, _Event("LEFTMOUSE", "PRESS")) == {"RUNNING_MODAL"}
    # invoke returned long before the probe could answer: it runs in a thread.
    assert time.monotonic() - started < sleep / 2
    assert check.running_check() is operator._job
    assert not bpy.ops.clipmesh.check_worker.poll()
    assert not bpy.ops.clipmesh.install_dependencies.poll()
    assert operator.modal(Context, _Event("MOUSEMOVE")) == {"PASS_THROUGH"}
    result = {"PASS_THROUGH"}
    while result == {"PASS_THROUGH"}:
        assert time.monotonic() - started < 30
        time.sleep(0.05)
        result = operator.modal(Context, _Event("TIMER"))
    assert result == {"FINISHED"} and time.monotonic() - started >= sleep
    assert prefs.check_state == "OK" and "torch 2.14.1" in prefs.check_summary
    assert operator.reports == [({"INFO"}, prefs.check_summary)]
    assert check.running_check() is None and bpy.ops.clipmesh.check_worker.poll()
    names = [c[0] for c in wm.calls]
    assert names[:3] == ["begin", "timer_add", "modal_handler_add"]
    assert names[-2:] == ["timer_remove", "end"]
    updates = [c[1] for c in wm.calls if c[0] == "update"]
    assert updates and updates == sorted(updates) and updates[-1] < 100


@pytest.mark.blender
def test_a_check_that_fails_inside_still_ends(check, env_module, monkeypatch):
    def broken(settings, timeout):
        raise KeyError("report")

    monkeypatch.setattr(check, "check_worker", broken)
    job = check.start_check(_settings(env_module, sys.executable))
    result = job.wait(10)
    assert job.done and check.running_check() is None
    assert not result.ok and "The check failed" in result.message and "report" in result.message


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
        # Written whole, then renamed: a test that sees the file reads both pids.
        with open({pids!r} + ".partial", "w") as f:
            json.dump([os.getpid(), child.pid], f)
        os.replace({pids!r} + ".partial", {pids!r})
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
    assert is_alive(pip_pid) and is_alive(child_pid)
    started = time.monotonic()
    job.cancel()
    assert time.monotonic() - started < 5.0
    assert job.state == "CANCELLED" and job.poll() == "CANCELLED"
    assert not is_alive(pip_pid)
    assert wait_dead(child_pid)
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


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fakes are shebang scripts")
def test_install_operator_names_the_driver_it_needs(bpy, prefs, tmp_path, monkeypatch, user_dir):
    # An old driver: the CPU build, and the log and the summary say which driver the GPU needs.
    smi = _fake_smi(tmp_path / "bin", "470.82.01, NVIDIA GeForce GTX 1080\n")
    monkeypatch.setenv("PATH", f"{smi}{os.pathsep}{os.environ.get('PATH', '')}")
    fake = Fake(tmp_path / "fake-ok", "ok")
    prefs.worker_python = fake.python
    assert bpy.ops.clipmesh.install_dependencies() == {"FINISHED"}
    assert prefs.install_state == "OK"
    (_, install) = fake.calls()
    assert install[install.index("--extra-index-url") + 1] == CPU
    needed = (
        "NVIDIA driver 470.82.01 is older than the 525.60.13 that torch's CUDA 12.6 build needs: "
        "installing the CPU build; update the driver to use the GPU"
    )
    lines = Path(prefs.install_log_path).read_text().splitlines()
    assert lines[0] == f"# {needed}" and lines[1].startswith("$ ")
    assert prefs.install_summary.splitlines()[-1] == needed

    # A new one: the CUDA build, named at the head of the log; nothing to warn about.
    _fake_smi(tmp_path / "bin", "595.45.04, NVIDIA GeForce RTX 4090\n")
    assert bpy.ops.clipmesh.install_dependencies() == {"FINISHED"}
    (*_, install) = fake.calls()
    assert install[install.index("--extra-index-url") + 1] == CUDA
    lines = Path(prefs.install_log_path).read_text().splitlines()
    assert lines[0] == (
        "# NVIDIA driver 595.45.04 (NVIDIA GeForce RTX 4090): installing torch's CUDA 13.0 build "
        "(cu130)"
    )
    assert "driver" not in prefs.install_summary


def _fake_operator(install_operator):
    cls = install_operator.CLIPMESH_OT_install_dependencies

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
def test_install_operator_modal(bpy, prefs, installer, install_operator, tmp_path):
    class Context:
        preferences = bpy.context.preferences
        window_manager = _WindowManager()
        window = None

    fake = Fake(tmp_path / "fake-ok", "ok")
    prefs.worker_python = fake.python
    operator, wm = _fake_operator(install_operator), Context.window_manager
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
    operator = _fake_operator(install_operator)
    assert operator.invoke(Context, _Event("LEFTMOUSE", "PRESS")) == {"RUNNING_MODAL"}
    deadline = time.monotonic() + 30
    while not hanging.pids.exists() or "Downloading the rest" not in prefs.install_log:
        assert time.monotonic() < deadline
        time.sleep(0.02)
        assert operator.modal(Context, _Event("TIMER")) == {"PASS_THROUGH"}
    pip_pid, _ = json.loads(hanging.pids.read_text())
    assert operator.modal(Context, _Event("ESC", "PRESS")) == {"CANCELLED"}
    assert not is_alive(pip_pid)
    assert prefs.install_state == "CANCELLED" and not installer.is_installing()
    assert operator.reports[-1][0] == {"WARNING"}


@pytest.mark.blender
@pytest.mark.skipif(sys.platform == "win32", reason="the fake python is a shebang script")
def test_cancel_install_on_unregister_kills_pip(bpy, prefs, installer, install_operator, tmp_path):
    class Context:
        preferences = bpy.context.preferences
        window_manager = _WindowManager()
        window = None

    hanging = Fake(tmp_path / "fake-hang", "hang")
    prefs.worker_python = hanging.python
    operator = _fake_operator(install_operator)
    assert operator.invoke(Context, _Event("NONE")) == {"RUNNING_MODAL"}
    deadline = time.monotonic() + 30
    while not hanging.pids.exists():
        assert time.monotonic() < deadline
        time.sleep(0.02)
        operator.modal(Context, _Event("TIMER"))
    pip_pid, _ = json.loads(hanging.pids.read_text())
    installer.cancel_install()
    assert not installer.is_installing() and not is_alive(pip_pid)
