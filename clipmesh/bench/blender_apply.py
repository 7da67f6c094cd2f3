"""Main-thread cost of applying one worker update in Blender (``blender-apply``).

The measurement itself (``clipmesh_addon.apply_benchmark.measure``) needs bpy, which the engine
never imports: it runs in a fresh process of this interpreter, which loads the repository root
as an extension package (the way Blender loads it) and prints its result as one JSON line.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

__all__ = ["BpyMissingError", "run"]

# The repository root: the extension package is the parent of the ``clipmesh`` package.
ROOT = Path(__file__).resolve().parents[2]
# Any name but the engine's "clipmesh" (Blender itself uses "bl_ext.<repo>.clipmesh").
PACKAGE = "clipmesh_apply_benchmark"
MARKER = "CLIPMESH_APPLY_RESULT "

# argv: root, package name, vertices, map_res, repeats. bpy may print to stdout itself, so the
# result line carries a marker.
_CHILD = """
import importlib, importlib.util, json, sys
from pathlib import Path

root, name = sys.argv[1], sys.argv[2]
spec = importlib.util.spec_from_file_location(
    name, Path(root) / "__init__.py", submodule_search_locations=[root]
)
extension = importlib.util.module_from_spec(spec)
sys.modules[name] = extension
spec.loader.exec_module(extension)
extension.register()
try:
    bench = importlib.import_module(name + ".clipmesh_addon.apply_benchmark")
    result = bench.measure(int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
finally:
    extension.unregister()
sys.stdout.write(MARKER + json.dumps(result) + "\\n")
""".replace("MARKER", repr(MARKER))


class BpyMissingError(RuntimeError):
    """This interpreter has no ``bpy`` module."""


def run(
    vertices: int = 40000, map_res: int = 1024, repeats: int = 20, timeout: float = 600
) -> dict:
    """Measure in a subprocess of this interpreter; the dict of ``apply_benchmark.measure``.

    Raises:
        BpyMissingError: if this interpreter cannot import bpy.
        RuntimeError: if the subprocess fails (with its stderr).
    """
    if importlib.util.find_spec("bpy") is None:
        raise BpyMissingError(
            f"the blender-apply benchmark needs the bpy module, which {sys.executable} lacks; "
            "run it with the project's environment (.venv/bin/python, bpy from the test extras) "
            "or install the bpy wheel matching your Blender"
        )
    args = [str(ROOT), PACKAGE, str(vertices), str(map_res), str(repeats)]
    result = subprocess.run(
        [sys.executable, "-c", _CHILD, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    lines = [line for line in result.stdout.splitlines() if line.startswith(MARKER)]
    if result.returncode != 0 or not lines:
        raise RuntimeError(
            f"blender-apply benchmark failed (exit {result.returncode}):\n{result.stderr[-4000:]}"
        )
    return json.loads(lines[-1][len(MARKER) :])
