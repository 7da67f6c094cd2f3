"""The repository root as a Blender extension package, for the tests.

The loading itself is the extension's own loader (``scripts/extension_loader.py``), the one the
headless script and the benchmarks use. ``LOAD_EXTENSION`` is the source text that imports it
in a fresh interpreter, so that subprocess checks (what a fresh interpreter imports) load the
extension the same way as the in-process tests.
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"

if str(SCRIPTS) not in sys.path:
    sys.path.insert(0, str(SCRIPTS))

from extension_loader import load_extension, unload_extension  # noqa: E402

__all__ = [
    "LOAD_EXTENSION",
    "ROOT",
    "blender_scripts",
    "load_extension",
    "loader_source",
    "run_python",
    "unload_extension",
]


def loader_source(scripts: Path = SCRIPTS) -> str:
    """Source text that imports ``sys`` and ``load_extension(root, name)`` from the loader in
    ``scripts`` (an installed copy's own, or the repository's)."""
    return (
        "import sys\n"
        f"sys.path.insert(0, {str(scripts)!r})\n"
        "from extension_loader import load_extension\n"
    )


# For ``python -c``: in a subprocess, argv[1] is the root and argv[2] the package name.
LOAD_EXTENSION = loader_source()


def run_python(code: str, *args: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter from the repository root."""
    return subprocess.run(
        [sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def blender_scripts() -> Path:
    """The scripts folder of this interpreter's bpy module (bpy/4.2/scripts, bpy/5.0/scripts,
    ...), found without importing bpy."""
    spec = importlib.util.find_spec("bpy")
    assert spec is not None and spec.submodule_search_locations, "the bpy module is not installed"
    scripts = sorted(Path(spec.submodule_search_locations[0]).glob("*/scripts"))
    assert scripts, "the bpy module has no scripts folder"
    return scripts[-1]
