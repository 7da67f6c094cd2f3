"""The import graph of the shipped tree, read with ``ast`` (tests/module_graph.py, no bpy):
no module imports a module that is not there, no cycle runs through the project's modules, and
the engine (``clipmesh/``) never imports the Blender side, the extension's root or Blender,
the add-on (``clipmesh_addon/``) never imports the operators, nothing the Blender side imports
imports torch or the engine's other heavy dependencies, and the weights (``clipmesh/weights/``)
sit below the guidance.

How the graph counts a package's ``__init__`` (an ``__init__`` importing its own submodules is
no cycle; a submodule taking a name its package's ``__init__`` defines is an edge to it) is
in tests/module_graph.py's docstring; the tests on small packages below pin it down.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from module_graph import SourceTree

ROOT = Path(__file__).resolve().parents[1]
# What Blender and the worker run: the extension's entry, the engine, the Blender side.
SHIPPED = ("__init__.py", "clipmesh", "clipmesh_addon", "operators")
# Blender's own Python modules: bpy and those only Blender's Python has.
BLENDER_MODULES = {
    "bpy", "bpy_extras", "bmesh", "mathutils", "gpu", "gpu_extras", "blf", "aud", "bl_math",
    "idprop", "imbuf", "freestyle", "addon_utils",
}  # fmt: skip
# The Blender side of the extension: its root package and the folders that import bpy.
BLENDER_SIDE = ("__init__.py", "clipmesh_addon/", "operators/")
# The engine's heavy dependencies (docs/ARCHITECTURE.md, "Layers"): Blender's Python has none
# of them, so nothing the Blender side imports may import one.
TORCH_SIDE = {"torch", "torchvision", "open_clip", "huggingface_hub", "safetensors", "scipy",
              "xatlas", "PIL", "diffusers", "transformers"}  # fmt: skip
# What clipmesh/weights (fetching weights, below the guidance) may import of the project: the
# process's progress mark, the lazy names, and the shipped CLIP models' names and folders
# (numpy only), which are names of weights.
WEIGHTS_MAY_IMPORT = ("clipmesh/weights/", "clipmesh/liveness.py", "clipmesh/lazy.py",
                      "clipmesh/guidance/shipped.py")  # fmt: skip


@pytest.fixture(scope="module")
def shipped() -> SourceTree:
    return SourceTree.from_folder(ROOT, SHIPPED)


def _cycle_text(cycle: list[str]) -> str:
    return " -> ".join(cycle)


def test_the_tree_holds_the_shipped_modules(shipped):
    # The fixture reads what the other tests judge: an empty tree would pass them all.
    for module in ("", "clipmesh.worker.run", "clipmesh_addon.session", "operators.generate"):
        assert module in shipped.modules, module
    assert len(shipped.imports()) > 100


def test_every_project_import_resolves(shipped):
    unresolved = [str(found) for found in shipped.unresolved()]
    assert not unresolved, unresolved


def test_no_import_cycle_between_the_projects_modules(shipped):
    cycles = shipped.cycles()
    assert not cycles, "import cycles:\n" + "\n".join(map(_cycle_text, cycles))


def test_the_engine_imports_neither_the_blender_side_nor_blender(shipped):
    engine = [found for found in shipped.imports() if found.source.startswith("clipmesh/")]
    assert engine
    offending = [
        f"{found} ({found.file})"
        for found in engine
        if found.target.split(".")[0] in BLENDER_MODULES
        or (found.file is not None and found.file.startswith(BLENDER_SIDE))
        or found.target.split(".")[0] in ("clipmesh_addon", "operators")
    ]
    assert not offending, offending


def test_the_add_on_never_imports_the_operators(shipped):
    """The operators drive the add-on's modules, not the other way round."""
    add_on = [found for found in shipped.imports() if found.source.startswith("clipmesh_addon/")]
    assert add_on
    offending = [str(found) for found in add_on if (found.file or "").startswith("operators/")]
    assert not offending, offending


def _reached(tree: SourceTree, sources: tuple[str, ...]) -> set[str]:
    """The tree's files that ``sources`` (paths or folder prefixes) import through any chain,
    themselves included."""
    graph = tree.graph()
    stack = [path for path in graph if path.startswith(sources)]
    seen = set(stack)
    while stack:
        for target in graph.get(stack.pop(), ()):
            if target not in seen:
                seen.add(target)
                stack.append(target)
    return seen


def test_nothing_the_blender_side_imports_imports_torch_or_its_kin(shipped):
    reached = _reached(shipped, BLENDER_SIDE)
    assert "clipmesh/optim/config.py" in reached  # the presets, read by the panel
    offending = [
        f"{found} ({found.file or found.target})"
        for path in sorted(reached)
        for found in shipped.imports(path)
        if found.target.split(".")[0] in TORCH_SIDE
    ]
    assert not offending, offending


def test_the_weights_sit_below_the_guidance(shipped):
    weights = [found for found in shipped.imports() if found.source.startswith("clipmesh/weights/")]
    assert {found.source for found in weights} >= {
        "clipmesh/weights/hub.py",
        "clipmesh/weights/clip_models.py",
        "clipmesh/weights/prior.py",
    }
    offending = [
        str(found)
        for found in weights
        if found.file is not None and not found.file.startswith(WEIGHTS_MAY_IMPORT)
    ]
    assert not offending, offending
    # Its names (the config's and the Blender side's) load neither torch nor the Hub's client.
    light = [
        str(found)
        for found in weights
        if found.source in ("clipmesh/weights/__init__.py", "clipmesh/weights/names.py")
        and found.target.split(".")[0] in TORCH_SIDE
    ]
    assert not light, light


# The graph helper itself, on small packages written to tmp_path.


def _tree(tmp_path: Path, files: dict[str, str], **kwargs) -> SourceTree:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    return SourceTree.from_folder(tmp_path, sorted({n.split("/")[0] for n in files}), **kwargs)


def test_a_cycle_through_function_level_imports_is_found_and_named(tmp_path):
    tree = _tree(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from . import b\n",
            "pkg/b.py": "def late():\n    from .c import thing\n",
            "pkg/c.py": "import pkg.a\nthing = 1\n",
            "pkg/d.py": "from .a import b\n",  # into the cycle, not part of it
        },
    )
    assert tree.cycles() == [["pkg/a.py", "pkg/b.py", "pkg/c.py", "pkg/a.py"]]
    assert not tree.unresolved()


def test_an_init_importing_its_submodules_is_no_cycle(tmp_path):
    tree = _tree(
        tmp_path,
        {
            "pkg/__init__.py": "from . import a, b\nfrom .b import helper\n",
            "pkg/a.py": "from . import b\nfrom pkg import b as again\n",
            "pkg/b.py": "def helper():\n    pass\n",
        },
    )
    graph = tree.graph()
    assert graph["pkg/__init__.py"] == {"pkg/a.py", "pkg/b.py"}
    assert graph["pkg/a.py"] == {"pkg/b.py"}
    assert tree.cycles() == []


def test_a_submodule_taking_a_name_of_its_packages_init_is_an_edge_to_it(tmp_path):
    tree = _tree(
        tmp_path,
        {
            "pkg/__init__.py": "from . import a\nSETTING = 1\n",
            "pkg/a.py": "from . import SETTING\n",
        },
    )
    assert tree.graph()["pkg/a.py"] == {"pkg/__init__.py"}
    assert tree.cycles() == [["pkg/__init__.py", "pkg/a.py", "pkg/__init__.py"]]


def test_relative_imports_resolve_from_a_root_package(tmp_path):
    # The extension's layout: a root package whose subpackages reach each other through it.
    tree = _tree(
        tmp_path,
        {
            "__init__.py": "def register():\n    from . import side\n",
            "side/__init__.py": "from ..engine.core import run\nfrom .. import engine\n",
            "engine/__init__.py": "",
            "engine/core.py": "import os\nimport numpy\nfrom engine import helpers\nrun = 1\n",
            "engine/helpers.py": "",
        },
    )
    graph = tree.graph()
    assert graph["__init__.py"] == {"side/__init__.py"}
    assert graph["side/__init__.py"] == {"engine/core.py", "engine/__init__.py"}
    assert graph["engine/core.py"] == {"engine/helpers.py"}
    assert not tree.unresolved() and not tree.cycles()


def test_a_script_folder_imports_its_neighbours(tmp_path):
    tree = _tree(tmp_path, {"scripts/run.py": "import loader\n", "scripts/loader.py": ""})
    assert tree.graph()["scripts/run.py"] == {"scripts/loader.py"}


def test_imports_of_missing_modules_and_names_are_unresolved(tmp_path):
    tree = _tree(
        tmp_path,
        {
            "pkg/__init__.py": "VALUE = 1\nfrom . import child\n",  # no such submodule
            "pkg/a.py": (
                "from . import VALUE\n"  # defined: resolves
                "from . import gone\n"  # neither a submodule nor a name of __init__
                "from .missing import x\n"
                "import pkg.absent\n"
                "from ... import beyond\n"  # above the top-level package
                "import json, numpy\n"  # outside the project: fine
                "from tools import helper\n"  # a left-out folder of the project
            ),
            "scripts/run.py": "import loader\n",  # a left-out neighbour
        },
        own_paths={"tools/helper.py", "scripts/loader.py"},
    )
    assert sorted(found.target for found in tree.unresolved()) == [
        "...",
        "pkg.absent",
        "pkg.child",
        "pkg.gone",
        "pkg.missing.x",
        "scripts.loader",
        "tools.helper",
    ]
