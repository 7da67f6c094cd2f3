"""Loading the repository root as a Blender extension package (as Blender does), for tests.

``LOAD_EXTENSION`` is source text, so that subprocess checks (what a fresh interpreter
imports) run the very same loader as the in-process tests.
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Loads the repository root as the package ``name``; in a subprocess, argv[1] is the root and
# argv[2] the name.
LOAD_EXTENSION = """
import importlib.util, sys
from pathlib import Path

def load_extension(root, name):
    spec = importlib.util.spec_from_file_location(
        name, Path(root) / "__init__.py", submodule_search_locations=[str(root)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module
"""


def load_extension(name: str, root: Path = ROOT):
    """Import the extension at ``root`` under the package name ``name``."""
    namespace: dict = {}
    exec(LOAD_EXTENSION, namespace)
    return namespace["load_extension"](root, name)


def unload_extension(name: str) -> None:
    """Forget the package ``name`` and its submodules."""
    for module in [n for n in sys.modules if n == name or n.startswith(name + ".")]:
        del sys.modules[module]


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
