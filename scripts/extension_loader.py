"""Import an extension folder as a Python package, the way Blender imports an installed one.

Blender imports the extension's root (``__init__.py`` and ``blender_manifest.toml``) as the
package ``bl_ext.<repository>.clipmesh``. Headless runs, the tests and the tools import a folder
the same way under a name of their own, so that the folder's relative imports work without the
extension being installed. The headless scripts, the tests and the benchmarks all load it
through this module (standard library only, no bpy), and it ships with the scripts.

Import it with this folder on ``sys.path``: plain Python puts a script's folder there, Blender's
``--python`` does not, so a script run by Blender adds it first.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

__all__ = ["ROOT", "load_extension", "unload_extension"]

# The extension folder this file sits in (scripts/ is one of its folders, in the repository and
# in an installed copy alike).
ROOT = Path(__file__).resolve().parents[1]


def load_extension(root: str | Path, name: str) -> ModuleType:
    """Import the extension folder ``root`` as the package ``name`` (not registered).

    Raises:
        ImportError: if ``root`` holds no ``__init__.py``.
        Exception: whatever the package's ``__init__`` raises; ``name`` is then not left in
            ``sys.modules``.
    """
    init = Path(root) / "__init__.py"
    if not init.is_file():
        raise ImportError(f"{root} is no extension folder: it has no __init__.py")
    spec = importlib.util.spec_from_file_location(
        name, init, submodule_search_locations=[str(root)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def unload_extension(name: str) -> None:
    """Forget the package ``name`` and its submodules, so that the next load imports afresh."""
    for module in [n for n in sys.modules if n == name or n.startswith(name + ".")]:
        del sys.modules[module]
