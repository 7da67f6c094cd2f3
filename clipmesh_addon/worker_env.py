"""Which Python runs the worker, and the command line and environment it is started with.

Functions of their arguments: :func:`worker_settings` takes the add-on preferences (or None) as
an argument and imports nothing of the add-on's; :func:`worker_argv`, :func:`worker_env` and
:func:`extension_root` need no bpy. Only Blender's path and extension APIs are used, imported
inside the functions that need them: :func:`user_dir` (where the dependencies go) and the
blend-relative paths (``//...``) of :func:`worker_settings`.

How the worker finds its code: ``PYTHONPATH`` is the extension root (the folder holding the
engine package ``clipmesh/``), then the dependencies' ``site-packages`` that "Install
Dependencies" fills (when it exists), then whatever ``PYTHONPATH`` the user had. The worker's
Python is Blender's own by default; a user may name any interpreter that has torch.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

# The extension's root package: "bl_ext.user_default.clipmesh" in Blender, whatever name the
# tests load the repository under. The add-on preferences are registered under this name.
ADDON_PACKAGE = __package__.rpartition(".")[0]

# Overrides where the add-on keeps its installed dependencies and logs (tests, portable setups).
USER_DIR_ENV = "CLIPMESH_USER_DIR"

__all__ = [
    "ADDON_PACKAGE",
    "DEFAULT_HANG_TIMEOUT_S",
    "WorkerPreferences",
    "WorkerSettings",
    "extension_root",
    "site_packages_dir",
    "user_dir",
    "worker_argv",
    "worker_env",
    "worker_settings",
]


#: Seconds of silence, or of no progress, after which a worker counts as hung: longer than any
#: legitimate gap, since the worker's heartbeat thread sends a frame every second even while
#: torch imports or a model loads from a slow disk, and the progress mark it carries moves at
#: every module imported, model step, downloaded chunk and iteration.
DEFAULT_HANG_TIMEOUT_S = 60.0


@dataclass
class WorkerSettings:
    """How to start the worker.

    Attributes:
        python: the interpreter (a path; Blender's own is ``sys.executable``).
        cache_dir: the Hugging Face hub cache for model weights; empty: the standard one.
        offline: never touch the network (``HF_HUB_OFFLINE=1``).
        site_packages: the folder "Install Dependencies" installs into for this interpreter;
            used only when it exists. Empty: none.
        hang_timeout_s: seconds without a frame (the worker sends a heartbeat every
            ``HEARTBEAT_INTERVAL_S``, also while it loads models), or without its progress
            mark moving (the heartbeat carries it), after which a run's worker counts as hung
            and is ended.
    """

    python: str
    cache_dir: str
    offline: bool
    site_packages: str
    hang_timeout_s: float = DEFAULT_HANG_TIMEOUT_S


def extension_root() -> Path:
    """The folder that holds the engine package ``clipmesh/`` (the extension's own folder)."""
    return Path(__file__).resolve().parents[1]


def user_dir() -> Path:
    """Where the add-on keeps what it installs and writes (not created here).

    ``$CLIPMESH_USER_DIR`` when set, else Blender's extension user directory
    (``bpy.utils.extension_path_user``: kept across upgrades of the extension, unlike the
    extension's own folder), else, when the package is not loaded as an extension (a legacy
    add-on install), ``<Blender config>/clipmesh``.
    """
    override = os.environ.get(USER_DIR_ENV)
    if override:
        return Path(override)
    import bpy

    try:
        return Path(bpy.utils.extension_path_user(ADDON_PACKAGE))
    except ValueError:
        # Raised for a package name that is not "bl_ext.<repo>.<id>".
        return Path(bpy.utils.user_resource("CONFIG", path="clipmesh"))


def _is_own_python(python: str) -> bool:
    # abspath, not realpath: a venv's python is a symlink to the base interpreter, yet it is a
    # different environment.
    return os.path.normcase(os.path.abspath(python)) == os.path.normcase(
        os.path.abspath(sys.executable)
    )


def site_packages_dir(python: str, base: Path | None = None) -> Path:
    """The folder that "Install Dependencies" fills for the interpreter ``python``.

    Blender's own Python gets ``<user dir>/site-packages``; any other interpreter a folder of
    its own, keyed by its path: compiled wheels (torch, scipy) only work with the Python they
    were built for, so switching the worker's Python must not pick up another one's packages.
    """
    base = user_dir() if base is None else base
    if _is_own_python(python):
        return base / "site-packages"
    key = os.path.normcase(os.path.abspath(python)).encode("utf-8")
    return base / f"site-packages-{hashlib.sha1(key).hexdigest()[:10]}"


class WorkerPreferences(Protocol):
    """What :func:`worker_settings` reads of the add-on preferences
    (``preferences.CLIPMESH_AddonPreferences``; empty strings: the defaults)."""

    worker_python: str
    cache_dir: str
    offline: bool
    hang_timeout: int


def _user_path(path: str) -> str:
    """A path as the user typed it into the preferences: ``~`` expanded, ``//`` (Blender's
    prefix for a path relative to the open blend file) resolved."""
    import bpy

    return os.path.expanduser(bpy.path.abspath(path))


def worker_settings(prefs: WorkerPreferences | None) -> WorkerSettings:
    """The worker's settings from the add-on preferences ``prefs``; with None (the extension
    loaded without being enabled, e.g. headless) the defaults: Blender's own Python, the
    standard cache, online."""
    python, cache_dir, offline = sys.executable, "", False
    hang_timeout_s = DEFAULT_HANG_TIMEOUT_S
    if prefs is not None:
        hang_timeout_s = float(prefs.hang_timeout)
        if prefs.worker_python.strip():
            python = _user_path(prefs.worker_python.strip())
        if prefs.cache_dir.strip():
            cache_dir = _user_path(prefs.cache_dir.strip())
        offline = bool(prefs.offline)
    return WorkerSettings(
        python=python,
        cache_dir=cache_dir,
        offline=offline,
        site_packages=str(site_packages_dir(python)),
        hang_timeout_s=hang_timeout_s,
    )


def worker_argv(settings: WorkerSettings, module: str = "clipmesh.worker", *args: str) -> list[str]:
    """The command that starts ``module`` in the worker's Python: ``[python, "-m", module, *args]``.

    No ``-I``: it implies ``-E``, which ignores ``PYTHONPATH``, and ``PYTHONPATH`` is how the
    worker finds the engine and the installed dependencies. No ``-s``/``-P`` flags either: an
    interpreter the user names may be older than 3.11 (no ``-P``); :func:`worker_env` gets the
    same isolation through ``PYTHONSAFEPATH`` and ``PYTHONNOUSERSITE``, which older Pythons
    ignore instead of refusing to start.
    """
    return [settings.python, "-m", module, *args]


def worker_env(settings: WorkerSettings, base: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The worker's environment: ``base`` plus what the worker needs.

    - ``PYTHONPATH``: the extension root first, then ``settings.site_packages`` if it exists,
      then ``base``'s own ``PYTHONPATH``; so our engine and our pinned packages win over
      anything else of the same name.
    - ``PYTHONSAFEPATH=1``: ``-m`` would otherwise put the current directory first on
      ``sys.path``, ahead of ``PYTHONPATH`` (a stray ``clipmesh/`` or ``torch.py`` in Blender's
      working directory would shadow ours). Honoured from Python 3.11.
    - ``PYTHONNOUSERSITE=1`` when our ``site-packages`` is used: we manage that environment,
      and packages the user installed with ``pip --user`` for the same Python version must not
      mix into it. An interpreter the user names without our folder keeps its user site.
    - ``PYTHONUNBUFFERED=1`` (log lines arrive as they are written), ``PYTHONIOENCODING=utf-8``
      (the log is read as UTF-8 whatever the console's code page).
    - ``HF_HUB_CACHE`` when a cache folder is set; ``HF_HUB_OFFLINE=1`` in offline mode.
      Offline off leaves a user's own ``HF_HUB_OFFLINE`` as it is.
    """
    env = dict(base)
    paths = [str(extension_root())]
    if settings.site_packages and os.path.isdir(settings.site_packages):
        paths.append(settings.site_packages)
        env["PYTHONNOUSERSITE"] = "1"
    if base.get("PYTHONPATH"):
        paths.append(base["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONSAFEPATH"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    if settings.cache_dir:
        env["HF_HUB_CACHE"] = settings.cache_dir
    if settings.offline:
        env["HF_HUB_OFFLINE"] = "1"
    return env
