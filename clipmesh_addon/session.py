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
import signal
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..clipmesh import liveness
from ..clipmesh.protocol import Message, ProtocolError
from ..clipmesh.worker import messages
from ..clipmesh.worker.process import StreamEnd, WorkerFault, WorkerProcess
from . import result_objects
from .preferences import get_preferences
from .scene_objects import StartError, start_request
from .worker_env import (
    DEFAULT_HANG_TIMEOUT_S,
    WorkerSettings,
    worker_argv,
    worker_env,
    worker_settings,
)

__all__ = ["Session", "SessionError", "active_session", "shutdown"]

log = logging.getLogger(__name__)


#: Seconds a Stop waits for the worker to finish its iteration before it is ended.
STOP_GRACE_S = 10.0
#: Seconds to wait for the exit code of a worker whose output ended.
_EXIT_WAIT_S = 1.0
#: Error kinds the worker reports whose message says it all: no log lines added.
_SELF_EXPLAINED = frozenset({"input", "setup", "offline", "memory"})
#: Frames that only the worker's main thread sends: each is work done, as a moved mark is.
_WORK = frozenset({"topology", "update", "progress"})


def exit_status(code: int | None) -> str:
    """How a process ended, for a message: "exit code 1", "exit code -9, SIGKILL"."""
    if code is None:
        return "it did not exit and was ended"
    if code < 0:
        try:
            return f"exit code {code}, {signal.Signals(-code).name}"
        except ValueError:
            pass
    return f"exit code {code}"


class SessionError(RuntimeError):
    """A run cannot start (the message says which objects and why) or another one runs."""


# --------------------------------------------------------------------------------------------
# The session


@dataclass
class _Target:
    """An optimized object and the datablocks the run made for it (by name)."""

    object_name: str
    mesh_name: str = ""
    material_name: str = ""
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
    hang_timeout_s: float = DEFAULT_HANG_TIMEOUT_S
    stop_grace_s: float = STOP_GRACE_S
    # time.monotonic() of the last frame from the worker (its heartbeat comes every second).
    heard_at: float = field(default_factory=time.monotonic)
    # The worker's latest progress mark (its heartbeat carries it), and the time.monotonic()
    # it last moved at: a new mark, or a frame only the worker's main thread sends (_WORK).
    mark: liveness.Mark | None = None
    moved_at: float = field(default_factory=time.monotonic)
    # When a Stop that the worker has not answered ends the run regardless.
    stop_deadline: float | None = None
    # The scene's Transparency setting at the start: blended alpha kept at the end, or not.
    keep_blend: bool = False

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
        map_size = int(request.config["texture_res"])
        session = cls(
            request,
            worker,
            targets,
            map_size,
            hang_timeout_s=settings.hang_timeout_s,
            keep_blend=context.scene.clipmesh.alpha == "BLEND",
        )
        fields, arrays = messages.encode_start(request)
        if not worker.send("start", fields, arrays):
            session._fail("the worker exited before it could be given the scene")
        _ACTIVE = session
        return session

    # ----------------------------------------------------------------------------------------
    # Driving

    def stop(self) -> None:
        """Ask the worker to end after the iteration it is in; it then sends the result. A
        worker that has not done so within ``stop_grace_s`` is ended, and the run with it."""
        if self.status.active and not self.stop_requested:
            self.stop_requested = True
            self.stop_deadline = time.monotonic() + self.stop_grace_s
            self.status.message = "Stopping after the current iteration..."
            if not self.worker.send("stop"):
                self._exited()

    def pump(self, timeout: float = 0.0) -> bool:
        """Apply what the worker sent since the last call, and watch that it still lives;
        True while the run goes on. Nothing escapes: a message that cannot be applied ends the
        run with a message, and an ended run stays ended."""
        if not self.status.active:
            return False
        items = self.worker.messages(timeout)
        if items:
            self.heard_at = time.monotonic()
        if any(isinstance(item, Message) and item.type in _WORK for item in items):
            self.moved_at = self.heard_at
        try:
            self._apply(items)
        except Exception as error:  # the timer must go on, and the run must not look alive
            log.exception("applying the worker's messages failed")
            self._fail(f"cannot apply the worker's message: {type(error).__name__}: {error}")
        if self.status.active:
            self._watch(heard=bool(items))
        return self.status.active

    def _apply(self, items: list) -> None:
        """Handle ``items`` in order; of consecutive ``update``s only the newest is applied
        (maps an older one carried are kept when the newest has none)."""
        pending_update: Message | None = None
        pending_maps: dict[str, np.ndarray] = {}
        for item in items:
            if not self.status.active:
                return  # a failure is final: nothing after it changes the state or message
            if isinstance(item, Message) and item.type == "update":
                maps = {k: v for k, v in item.arrays.items() if not k.endswith(".vertices")}
                pending_maps.update(maps)
                pending_update = item
                continue
            if pending_update is not None:  # keep the order: an update before done or error
                self._apply_update(pending_update, pending_maps)
                pending_update, pending_maps = None, {}
                if not self.status.active:
                    return
            try:
                self._handle(item)
            except ProtocolError as error:
                self._fail(f"the worker sent a malformed {item.type!r} message: {error}")
        if pending_update is not None and self.status.active:
            self._apply_update(pending_update, pending_maps)

    def _watch(self, heard: bool) -> None:
        """End a run whose worker died, has not answered a Stop in time, went silent, or
        still beats but has not moved its progress mark (a blocked main thread)."""
        now = time.monotonic()
        if not heard and self.worker.returncode is not None:
            self._exited()
        elif self.stop_deadline is not None and now >= self.stop_deadline:
            self.worker.close(graceful=False)
            self._end(
                "stopped",
                f"Stopped: the worker did not finish its iteration within "
                f"{self.stop_grace_s:.0f} s and was ended; the result so far stays",
            )
        elif now - self.heard_at > self.hang_timeout_s:
            self._fail(
                f"the worker stopped responding (nothing for {now - self.heard_at:.0f} s) and "
                "was ended; the result so far stays",
            )
        elif now - self.moved_at > self.hang_timeout_s:
            self._fail(
                f"the worker made no progress for {now - self.moved_at:.0f} s (stuck while "
                f"{liveness.describe(self.mark)}) and was ended; the result so far stays",
            )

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
            self._exited()
        elif item.type == "heartbeat":
            mark = messages.decode_heartbeat(item)
            if mark != self.mark:
                self.mark, self.moved_at = mark, time.monotonic()
        elif item.type == "topology":
            self._apply_topology(item)
        elif item.type == "progress":
            report = messages.decode_progress(item)
            self.status.state = "running"
            self.status.iteration, self.status.iterations = report.iteration, report.iterations
            self.status.loss, self.status.eta_s = report.loss, report.eta_s
            if not self.stop_requested:
                self.status.message = ""
        elif item.type == "done":
            done = messages.decode_done(item, len(self.request.objects))
            self._apply_states(done.objects)
            if self.status.active:
                self.status.iteration = done.iterations
                word = "Stopped" if done.stopped else "Finished"
                self._end(word.lower(), f"{word} after {done.iterations} iterations")
        elif item.type == "error":
            error = messages.decode_error(item)
            self._fail(error.message, reported=error.kind)
        elif item.type == "log":
            log.info("worker: %s", messages.decode_log(item).message)

    def _object(self, index: int) -> bpy.types.Object:
        name = self.targets[index].object_name
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise LookupError(f"the object {name!r} is gone (deleted or renamed during the run)")
        return obj

    def _apply_topology(self, message: Message) -> None:
        try:
            topology = messages.decode_topology(message, len(self.request.objects))
            for index, (n_vertices, faces, uvs, uv_faces) in topology.items():
                if index not in self.targets:
                    raise ProtocolError(f"topology for object {index}, which is not optimized")
                obj = self._object(index)
                # Sized by the count the worker sends: loose vertices are vertices too.
                placeholder = np.zeros((n_vertices, 3), dtype=np.float32)
                mesh = result_objects.attach_result_mesh(obj, faces, uvs, uv_faces, placeholder)
                material, albedo, normal = result_objects.create_result_material(
                    obj.name, self.map_size, self.map_size
                )
                result_objects.assign_result_material(obj, material)
                target = self.targets[index]
                target.mesh_name, target.albedo_name = mesh.name, albedo.name
                target.material_name, target.normal_name = material.name, normal.name
        except (ProtocolError, LookupError, ValueError) as error:
            self._fail(str(error))

    def _apply_update(self, message: Message, maps: dict[str, np.ndarray]) -> None:
        """Apply an ``update`` with ``maps`` (of it or of older coalesced updates)."""
        try:
            merged = Message(message.type, message.fields, {**message.arrays, **maps})
            states = messages.decode_update(merged, len(self.request.objects))
        except ProtocolError as error:
            self._fail(str(error))
            return
        self._apply_states(states)

    def _apply_states(self, states: list[messages.ObjectUpdate]) -> None:
        """Vertices and maps onto the result meshes and images."""
        try:
            for state in states:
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

    def _set_alpha_modes(self) -> None:
        """Each result material drawn as its final albedo's alpha asks (opaque, alpha clip, or
        blended when the user keeps it; ``result_objects.apply_alpha_mode``): what the viewport
        shows and what the glTF exporter writes. A partial result gets it too: it is what the
        user keeps."""
        for target in self.targets.values():
            material = bpy.data.materials.get(target.material_name)
            albedo = bpy.data.images.get(target.albedo_name)
            mesh = bpy.data.meshes.get(target.mesh_name)
            if material is None or albedo is None or mesh is None:
                continue  # no topology yet, or the user removed them during the run
            try:
                mode = result_objects.apply_alpha_mode(
                    material, albedo, mesh, keep_blend=self.keep_blend
                )
            except (ValueError, RuntimeError) as error:
                log.warning("could not set the alpha mode of %r: %s", material.name, error)
            else:
                log.info("%r: alpha %s", target.object_name, mode.mode)

    def _end(self, state: str, message: str) -> None:
        self.status.state = state
        self.status.message = message
        self.status.eta_s = None
        self._set_alpha_modes()
        # Generated images live only in memory until packed: saving the .blend would lose them.
        try:
            result_objects.pack_images(*self._images())
        except RuntimeError as error:
            log.warning("could not pack the generated maps: %s", error)
        self.worker.close()

    def _exited(self) -> None:
        """The worker's output ended without ``done`` or ``error``: it crashed or was killed."""
        code = self.worker.wait(_EXIT_WAIT_S)
        self._fail(f"the worker exited unexpectedly ({exit_status(code)})")

    def _fail(self, reason: str, reported: str | None = None) -> None:
        """End the run as failed (once: a later failure does not replace the first).

        ``reported``: the error kind when the worker reported the failure itself; it is
        exiting then, while a worker whose failure Blender found is ended at once.
        """
        if not self.status.active:
            return
        self.worker.close(graceful=reported is not None)
        tail = self.worker.log_tail(8)
        text = f"Generation failed: {reason}"
        if tail and reported not in _SELF_EXPLAINED:
            text += "\nLast worker log lines:\n" + "\n".join(tail)
        self._end("failed", text)


def shutdown() -> None:
    """End the running session, if any (unregister, loading a file, quitting Blender)."""
    session = last_session()
    if session is not None:
        session.close()
