"""A generation run seen from Blender: scene -> start message -> worker -> updates -> scene.

``Session.start`` describes the objects taking part (``scene_objects.start_request``), starts
the worker and sends ``start``; ``Session.pump`` applies whatever the worker sent since the
last call. The N-panel's modal operator pumps from a timer; headless runs
(``scripts/generate.py``), where timers do not fire, call :meth:`Session.run_blocking`. Only
one session runs at a time (:func:`active_session`), and :func:`shutdown` ends it on
unregister, on loading another file and on quitting.

Blender data is looked up by name at every step, never held across steps: the user may undo,
delete or rename while a run goes on, and a stale reference would crash, where a missing name
ends the run with a message.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..clipmesh.protocol import Message, ProtocolError
from ..clipmesh.worker import messages
from ..clipmesh.worker.process import StreamEnd, WorkerFault, WorkerProcess
from . import result_objects
from .preferences import get_preferences
from .scene_objects import StartError, start_request
from .worker_env import WorkerSettings, worker_argv, worker_env, worker_settings

__all__ = ["Session", "SessionError", "active_session", "shutdown"]

log = logging.getLogger(__name__)


class SessionError(RuntimeError):
    """A run cannot start (the message says which objects and why) or another one runs."""


# --------------------------------------------------------------------------------------------
# The session


@dataclass
class _Target:
    """An optimized object and the datablocks the run made for it (by name)."""

    object_name: str
    mesh_name: str = ""
    albedo_name: str = ""
    normal_name: str = ""


@dataclass
class Status:
    """What the panel shows."""

    state: str = "starting"  # starting, running, finished, stopped, failed
    iteration: int = 0
    iterations: int = 0
    loss: float | None = None
    eta_s: float | None = None
    message: str = ""

    @property
    def active(self) -> bool:
        return self.state in ("starting", "running")

    @property
    def fraction(self) -> float:
        return self.iteration / self.iterations if self.iterations else 0.0


_ACTIVE: Session | None = None


def active_session() -> Session | None:
    """The session that is running, if any."""
    if _ACTIVE is not None and _ACTIVE.status.active:
        return _ACTIVE
    return None


def last_session() -> Session | None:
    """The most recent session, running or ended (the panel shows how it ended)."""
    return _ACTIVE


@dataclass
class Session:
    """One run: its worker, the objects it writes to, and its status."""

    request: messages.StartRequest
    worker: WorkerProcess
    targets: dict[int, _Target]
    map_size: int
    status: Status = field(default_factory=Status)
    stop_requested: bool = False

    @classmethod
    def start(
        cls,
        context: bpy.types.Context,
        objects: Iterable[bpy.types.Object] | None = None,
        settings: WorkerSettings | None = None,
    ) -> Session:
        """Start a run on ``objects`` (default: the selected ones).

        Raises:
            SessionError: another run is going on, or the objects cannot take part.
        """
        global _ACTIVE
        if active_session() is not None:
            raise SessionError("A generation is already running; stop it first")
        objects = list(context.selected_objects if objects is None else objects)
        try:
            request = start_request(context, objects)
        except StartError as error:
            raise SessionError(str(error)) from None
        settings = settings or worker_settings(get_preferences(context))
        try:
            worker = WorkerProcess(worker_argv(settings), worker_env(settings))
        except OSError as error:
            raise SessionError(f"{error}; set the worker's Python in the preferences") from None
        targets = {i: _Target(o.name) for i, o in enumerate(request.objects) if not o.frozen}
        session = cls(request, worker, targets, int(request.config["texture_res"]))
        fields, arrays = messages.encode_start(request)
        if not worker.send("start", fields, arrays):
            session._fail("the worker exited before it could be given the scene")
        _ACTIVE = session
        return session

    # ----------------------------------------------------------------------------------------
    # Driving

    def stop(self) -> None:
        """Ask the worker to end after the iteration it is in; it then sends the result."""
        if self.status.active and not self.stop_requested:
            self.stop_requested = True
            self.status.message = "Stopping after the current iteration..."
            if not self.worker.send("stop"):
                self._fail("the worker is gone")

    def pump(self, timeout: float = 0.0) -> bool:
        """Apply what the worker sent since the last call; True while the run goes on.

        Only the newest ``update`` of a batch is applied (older ones are coalesced away, but
        maps an older one carried are kept when the newest has none).
        """
        if not self.status.active:
            return False
        items = self.worker.messages(timeout)
        pending_update: Message | None = None
        pending_maps: dict[str, np.ndarray] = {}
        for item in items:
            if not self.status.active:
                break
            if isinstance(item, Message) and item.type == "update":
                maps = {k: v for k, v in item.arrays.items() if not k.endswith(".vertices")}
                pending_maps.update(maps)
                pending_update = item
                continue
            if pending_update is not None:  # keep the order: an update before done or error
                self._apply_update(pending_update, pending_maps)
                pending_update, pending_maps = None, {}
            self._handle(item)
        if pending_update is not None and self.status.active:
            self._apply_update(pending_update, pending_maps)
        if self.status.active and not items and self.worker.returncode is not None:
            self._fail(f"the worker exited unexpectedly (exit code {self.worker.returncode})")
        return self.status.active

    def run_blocking(self, on_status: Callable[[Status], None] | None = None) -> Status:
        """Pump until the run ends (headless: no timers fire there)."""
        while self.pump(timeout=1.0):
            if on_status is not None:
                on_status(self.status)
        if on_status is not None:
            on_status(self.status)
        return self.status

    def close(self) -> None:
        """End the worker now (unregister, file load, quit); the result so far stays."""
        if self.status.active:
            self._end("stopped", "Stopped: the worker was ended")
        self.worker.close()

    # ----------------------------------------------------------------------------------------
    # Messages

    def _handle(self, item) -> None:
        if isinstance(item, WorkerFault):
            self._fail(item.message)
        elif isinstance(item, StreamEnd):
            code = self.worker.returncode
            self._fail(
                "the worker exited without finishing"
                + (f" (exit code {code})" if code is not None else "")
            )
        elif item.type == "topology":
            self._apply_topology(item)
        elif item.type == "progress":
            f = item.fields
            self.status.state = "running"
            self.status.iteration = int(f.get("iteration", 0))
            self.status.iterations = int(f.get("iterations", 0))
            self.status.loss = f.get("loss")
            self.status.eta_s = f.get("eta_s")
            if not self.stop_requested:
                self.status.message = ""
        elif item.type == "done":
            self._apply_update(item, item.arrays)
            if self.status.active:
                stopped = bool(item.fields.get("stopped"))
                done = int(item.fields.get("iterations", self.status.iteration))
                self.status.iteration = done
                self._end(
                    "stopped" if stopped else "finished",
                    f"{'Stopped' if stopped else 'Finished'} after {done} iterations",
                )
        elif item.type == "error":
            kind = item.fields.get("kind", "internal")
            self._fail(str(item.fields.get("message", "unknown error")), kind=kind)
        elif item.type == "log":
            log.info("worker: %s", item.fields.get("message", ""))

    def _object(self, index: int) -> bpy.types.Object:
        name = self.targets[index].object_name
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise LookupError(f"the object {name!r} is gone (deleted or renamed during the run)")
        return obj

    def _apply_topology(self, message: Message) -> None:
        try:
            topology = messages.decode_topology(message, len(self.request.objects))
            for index, (faces, uvs, uv_faces) in topology.items():
                if index not in self.targets:
                    raise ProtocolError(f"topology for object {index}, which is not optimized")
                obj = self._object(index)
                mesh = result_objects.attach_result_mesh(obj, faces, uvs, uv_faces)
                material, albedo, normal = result_objects.create_result_material(
                    obj.name, self.map_size, self.map_size
                )
                result_objects.assign_result_material(obj, material)
                target = self.targets[index]
                target.mesh_name, target.albedo_name = mesh.name, albedo.name
                target.normal_name = normal.name
        except (ProtocolError, LookupError, ValueError) as error:
            self._fail(str(error))

    def _apply_update(self, message: Message, maps: dict[str, np.ndarray]) -> None:
        try:
            merged = Message(message.type, message.fields, {**message.arrays, **maps})
            for state in messages.decode_update(merged, len(self.request.objects)):
                target = self.targets.get(state.index)
                if target is None or not target.mesh_name:
                    raise ProtocolError(f"an update for object {state.index} before its topology")
                mesh = bpy.data.meshes.get(target.mesh_name)
                if mesh is None:
                    raise LookupError(f"the mesh {target.mesh_name!r} is gone")
                result_objects.set_vertices(mesh, state.vertices)
                for pixels, name in (
                    (state.albedo, target.albedo_name),
                    (state.normal, target.normal_name),
                ):
                    image = bpy.data.images.get(name)
                    if pixels is not None and image is not None:
                        result_objects.set_pixels(image, pixels)
        except (ProtocolError, LookupError, ValueError) as error:
            self._fail(str(error))

    # ----------------------------------------------------------------------------------------
    # Ending

    def _images(self) -> list[bpy.types.Image]:
        names = [n for t in self.targets.values() for n in (t.albedo_name, t.normal_name) if n]
        return [bpy.data.images[n] for n in names if n in bpy.data.images]

    def _end(self, state: str, message: str) -> None:
        self.status.state = state
        self.status.message = message
        self.status.eta_s = None
        # Generated images live only in memory until packed: saving the .blend would lose them.
        try:
            result_objects.pack_images(*self._images())
        except RuntimeError as error:
            log.warning("could not pack the generated maps: %s", error)
        self.worker.close()

    def _fail(self, reason: str, kind: str = "internal") -> None:
        if not self.status.active:
            return
        self.worker.close()
        tail = self.worker.log_tail(8)
        text = f"Generation failed: {reason}"
        if tail and kind not in ("input", "setup", "offline", "memory"):
            text += "\nLast worker log lines:\n" + "\n".join(tail)
        self._end("failed", text)


def shutdown() -> None:
    """End the running session, if any (unregister, loading a file, quitting Blender)."""
    session = last_session()
    if session is not None:
        session.close()
