"""The worker process: reads ``start`` from stdin, runs ``generate``, streams the results out.

Message flow (types and fields in :mod:`clipmesh.worker.messages`)::

    Blender                          worker
    start  ------------------------>
                                     (scene, config; bad input: error "input", exit 2)
                              <----- log ...                   (the engine's INFO+ records)
                              <----- topology                  once, before the first update
                              <----- update                    every Streaming.every iterations:
                              <----- progress                  vertices, maps every maps_every
    stop (or stdin closed) -------->
                              <----- done                      full maps, stopped, iterations
                              <----- heartbeat                 every HEARTBEAT_INTERVAL_S, from
                                                               the start until done or error,
                                                               with the progress mark

A failed run ends with ``error`` instead of ``done`` (a numerical failure first sends its last
good state as an ``update``); nothing follows either. Every malformed input, whatever Python
error its decoding raises, is answered with an ``error`` of kind "input", and NaN or infinity
never leaves in a state: such a state fails the run ("numerical") instead. Exit codes:
:data:`EXIT_DONE`, :data:`EXIT_ERROR`, :data:`EXIT_INPUT`.

Frames travel over the process's original stdout only: :func:`take_std_streams` moves it to a
private descriptor and points fd 1 at stderr, so a stray ``print`` (ours, a library's, or a
child process's) lands in the log instead of in the middle of a frame. The engine (torch) is
imported only once the input has been checked, so input errors come back at once.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

from .. import liveness
from ..geometry import MeshError
from ..optim.config import Config, preset
from ..protocol import BLENDER_TO_WORKER, MessageReader, ProtocolError, write_message
from ..scene import Scene
from ..targets import shrink_image
from . import messages
from .messages import ObjectUpdate, StartRequest

if TYPE_CHECKING:
    from ..optim.loop import ObjectResult, Progress, Result

__all__ = [
    "EXIT_DONE",
    "EXIT_ERROR",
    "EXIT_INPUT",
    "Worker",
    "config_from_request",
    "main",
    "take_std_streams",
]

log = logging.getLogger(__name__)

EXIT_DONE = 0  # ``done`` was sent
EXIT_ERROR = 1  # ``error`` (offline, numerical, internal) was sent, or Blender went away
EXIT_INPUT = 2  # ``error`` of kind "input": a bad start message or a malformed frame

#: ``extra`` of a log record that goes to stderr only, not to Blender as a ``log`` message.
_LOCAL = {"stderr_only": True}

#: Frames that end the stream: nothing is sent after one.
_FINAL = frozenset({"done", "error"})
#: Frames sent on the side (log records, the heartbeat thread): dropped after a final frame
#: instead of failing, since the thread sending them cannot know the stream has ended.
_SIDE = frozenset({"log", "heartbeat"})
#: Characters of an error message (and of its traceback) that go out: a message echoing a
#: hostile value must not grow the error frame past the header limit.
_MAX_MESSAGE = 4000
_MAX_TRACEBACK = 64000


class _Gone(Exception):
    """Writing to Blender failed: it closed its end of the pipe (or died)."""


class _NonFinite(Exception):
    """A state about to be sent holds NaN or infinity; the message names the object."""


def _sendable(text: str, limit: int, keep_end: bool = False) -> str:
    """``text`` clipped to ``limit`` characters (its end kept for a traceback, whose last
    lines matter most), lone surrogates escaped: such a character (from a hostile object
    name, say) cannot be encoded as UTF-8 and would make the frame itself fail."""
    if len(text) > limit:
        text = "..." + text[-limit:] if keep_end else text[:limit] + "..."
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _input_message(error: Exception, clear: type[Exception]) -> str:
    """An input error's message: a ``clear`` error's own text (it names the problem), any
    other's type and text (a reader or decoder error that names nothing by itself)."""
    if isinstance(error, clear):
        return str(error)
    return f"malformed start message: {type(error).__name__}: {error}"


# --------------------------------------------------------------------------------------------
# Process plumbing


def take_std_streams() -> tuple[BinaryIO, BinaryIO]:
    """Take the process's stdin and stdout for frames; (frames_in, frames_out), unbuffered.

    Afterwards fd 1 and ``sys.stdout`` write to stderr and fd 0 reads an empty file, so
    nothing else in the process (libraries, C code, child processes, which inherit fds 0-2
    but not the private duplicates) can write into the frame stream or read frames meant for
    the worker.
    """
    sys.stdout.flush()
    frames_in = os.dup(0)
    frames_out = os.dup(1)
    if sys.platform == "win32":  # the C runtime would otherwise translate newlines
        import msvcrt

        for fd in (frames_in, frames_out):
            msvcrt.setmode(fd, os.O_BINARY)
    os.dup2(2, 1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.stdout = sys.stderr
    # Raw (unbuffered) files: write_message loops over short writes itself, and a raw reader
    # holds no lock that a daemon thread blocked in read() could keep at interpreter exit.
    return os.fdopen(frames_in, "rb", buffering=0), os.fdopen(frames_out, "wb", buffering=0)


class _ForwardHandler(logging.Handler):
    """Sends log records to Blender as ``log`` messages."""

    def __init__(self, worker: Worker) -> None:
        super().__init__(logging.INFO)
        self.worker = worker
        self.setFormatter(logging.Formatter("%(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(record, "stderr_only", False):
            return
        try:
            self.worker.send("log", {"level": record.levelname, "message": self.format(record)})
        except Exception:  # a log line must never break the run
            pass


# --------------------------------------------------------------------------------------------
# Input: the config of a start message (its objects come decoded and checked)


def config_from_request(request: StartRequest) -> Config:
    """``preset(request.preset, **request.config)`` with the streaming's ``progress_every``.

    Raises ``ValueError`` for unknown keys and bad values.
    """
    overrides = {**request.config, "progress_every": request.streaming.every}
    try:
        return preset(request.preset, **overrides)
    except TypeError as error:  # a value of the wrong type, e.g. a string for a number
        raise ValueError(f"bad config: {error}") from None


# --------------------------------------------------------------------------------------------
# Output values


def _finite(value: float) -> float | None:
    """JSON has no NaN or infinity: such a value goes out as null."""
    value = float(value)
    return value if math.isfinite(value) else None


# --------------------------------------------------------------------------------------------
# The worker


class Worker:
    """One run: reads frames from ``frames_in``, writes frames to ``frames_out``.

    ``run()`` returns the process's exit code. A reader thread watches stdin during the run:
    ``stop``, the end of the stream and a malformed frame all set :attr:`stop`, which the
    progress callback hands to ``generate``. With ``heartbeat_s``, a thread of its own sends
    a ``heartbeat`` every ``heartbeat_s`` seconds from the moment ``start`` is read until
    ``done`` or ``error`` (:func:`main` passes ``messages.HEARTBEAT_INTERVAL_S``), each with
    the latest progress mark (:mod:`clipmesh.liveness`): this thread marks the start and the
    engine's imports, the engine marks the rest as it works.
    """

    def __init__(
        self, frames_in: BinaryIO, frames_out: BinaryIO, heartbeat_s: float | None = None
    ) -> None:
        self.reader = MessageReader(frames_in, types=BLENDER_TO_WORKER)
        self.frames_out = frames_out
        self.heartbeat_s = heartbeat_s
        self.stop = threading.Event()
        self.input_error: str | None = None  # a malformed frame seen by the reader thread
        self.gone = False  # Blender's end of stdout is closed
        self.ended = False  # ``done`` or ``error`` was sent
        self._sending = threading.local()
        # Held from the check of ``ended`` to the end of the write: a frame from another
        # thread (heartbeat, log) is either wholly before ``done``/``error`` or not sent.
        self._send_lock = threading.Lock()
        self._quiet = threading.Event()  # the run is over: the heartbeat thread ends
        self.request: StartRequest | None = None
        self.optimized: list[int] = []  # indices of the objects with trainable parts
        self.updates = 0
        self.topology_sent = False

    # Sending ---------------------------------------------------------------------------------

    def send(
        self,
        message_type: str,
        fields: Mapping[str, Any] | None = None,
        arrays: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Write one frame; raises ``_Gone`` once Blender's end is closed. Thread-safe.

        A log record emitted while a frame is being written (by this thread) is not forwarded:
        it would re-enter the writer's lock. Nor is a log record or a heartbeat after ``done``
        or ``error``: those end the stream.
        """
        if getattr(self._sending, "active", False):
            return
        self._sending.active = True
        try:
            with self._send_lock:
                if self.ended and message_type in _SIDE:
                    return
                if self.gone:
                    raise _Gone
                try:
                    write_message(self.frames_out, message_type, fields, arrays)
                except OSError as error:  # EPIPE, or EINVAL on Windows pipes
                    self.gone = True
                    self._quiet.set()
                    raise _Gone from error
                if message_type in _FINAL:
                    self.ended = True
                    self._quiet.set()
        finally:
            self._sending.active = False

    def fail(self, kind: str, message: str, trace: str | None = None) -> int:
        """Send ``error`` (and log it); the exit code for ``kind``."""
        # The error message itself carries this to Blender; the record is for stderr.
        log.error("%s error: %s%s", kind, message, f"\n{trace}" if trace else "", extra=_LOCAL)
        message = _sendable(message, _MAX_MESSAGE)
        trace = None if trace is None else _sendable(trace, _MAX_TRACEBACK, keep_end=True)
        self.send("error", {"kind": kind, "message": message, "traceback": trace})
        return EXIT_INPUT if kind == "input" else EXIT_ERROR

    def _states(
        self, objects: Sequence[ObjectResult], max_side: int | None, maps: bool, iteration: int
    ) -> Iterator[ObjectUpdate]:
        """The optimized objects' states; maps (downsampled to ``max_side``) if ``maps``.

        Raises ``_NonFinite`` for a state with NaN or infinity, before any of it is sent: the
        optimizer restores its last good state on a non-finite step, so this is the last line
        that keeps such values out of a Blender mesh or image.
        """
        for i in self.optimized:
            obj = objects[i]
            # float32, as they go out: a float64 vertex past float32's range arrives infinite
            # (and is refused below, so numpy's overflow warning would only repeat that).
            with np.errstate(over="ignore"):
                vertices = np.asarray(obj.vertices, dtype=np.float32)
            albedo = normal = None
            if maps:
                albedo, normal = obj.albedo, obj.normal_map
                if max_side is not None:
                    albedo, normal = (shrink_image(m, max_side) for m in (albedo, normal))
                albedo, normal = messages.pixels_from_map(albedo), messages.pixels_from_map(normal)
            sent = {"vertices": vertices, "albedo": albedo, "normal map": normal}
            for what, values in sent.items():
                if values is not None and not np.isfinite(values).all():
                    raise _NonFinite(
                        f"object {obj.name!r}: NaN or infinity in its {what} at iteration "
                        f"{iteration}: the optimization became numerically unstable"
                    )
            yield ObjectUpdate(i, vertices, albedo, normal)

    def _send_topology(self, objects: Sequence[ObjectResult]) -> None:
        if not self.topology_sent:
            meshes = {}
            for i in self.optimized:
                # The vertex count travels too: loose vertices are in no face.
                o = objects[i]
                meshes[i] = (len(o.vertices), o.faces, o.uvs, o.uv_faces)
            self.send("topology", *messages.encode_topology(meshes))
            self.topology_sent = True

    def send_update(
        self, iteration: int, objects: Sequence[ObjectResult], maps: bool, full_size: bool = False
    ) -> None:
        """``topology`` if not sent yet, then an ``update``; with ``maps``, the maps at the
        streaming size (at full size with ``full_size``)."""
        self._send_topology(objects)
        max_side = None if full_size else self.request.streaming.maps_res
        states = self._states(objects, max_side, maps, iteration)
        self.send("update", *messages.encode_update(iteration, states))
        self.updates += 1

    def send_done(self, result: Result) -> None:
        """``done`` with full-resolution maps (``_NonFinite``, and nothing sent but the
        topology, if they or the vertices are not finite)."""
        self._send_topology(result.objects)
        fields, arrays = messages.encode_update(
            result.iterations, self._states(result.objects, None, True, result.iterations)
        )
        fields.update(stopped=bool(result.stopped), iterations=int(result.iterations))
        # Before ``done``: nothing follows it on the stream.
        log.info("done: %d iterations%s", result.iterations, " (stopped)" if result.stopped else "")
        self.send("done", fields, arrays)

    def on_progress(self, progress: Progress) -> bool:
        """``generate``'s callback: (topology,) update, progress; True asks it to stop.

        The state goes first: once Blender reads "iteration N", the state of iteration N has
        already arrived, so the progress it shows never runs ahead of the viewport.
        """
        maps = self.updates % self.request.streaming.maps_every == 0
        self.send_update(progress.iteration, progress.snapshot(), maps)
        self.send(
            "progress",
            {
                "iteration": progress.iteration,
                "iterations": progress.iterations,
                "loss": _finite(progress.loss),
                "parts": {k: _finite(v) for k, v in progress.parts.items()},
                "elapsed_s": _finite(progress.elapsed_s),
                "eta_s": _finite(progress.eta_s),
            },
        )
        return self.stop.is_set()

    # Receiving -------------------------------------------------------------------------------

    def _listen(self) -> None:
        """Reader thread: ``stop`` and the end of stdin stop the run, so does a bad frame.

        Whatever the reader raises ends up here as a stop: a thread that died of an
        unexpected exception type would leave every later ``stop`` and the end of stdin
        unheard, and the run going on to its end.
        """
        try:
            for message in self.reader:
                if message.type != "stop":
                    self.input_error = f"unexpected {message.type!r} message during a run"
                    break
                log.info("stop requested")
                self.stop.set()
            else:
                log.info("stdin closed: stopping the run")
        except ProtocolError as error:
            self.input_error = str(error)
        except OSError as error:
            log.info("stdin failed (%s): stopping the run", error)
        except Exception as error:  # a decoding error of another type: still a bad frame
            self.input_error = f"malformed message during a run: {type(error).__name__}: {error}"
        finally:
            self.stop.set()

    def _beat(self, interval: float) -> None:
        """Heartbeat thread: a ``heartbeat`` every ``interval`` seconds until the run ends,
        each with the latest progress mark.

        A thread of its own, so that the beat goes on while the main thread is busy for long
        (importing torch, loading models): Blender tells a dead worker from a live one by the
        beat, and a working one from one whose main thread is blocked by the mark it carries.
        """
        deadline = time.monotonic() + interval
        while not self._quiet.wait(max(0.0, deadline - time.monotonic())):
            try:
                self.send("heartbeat", messages.encode_heartbeat(liveness.current()))
            except _Gone:
                return
            except Exception:  # a bug here must not take the run down; Blender's watchdog
                log.exception("the heartbeat failed", extra=_LOCAL)  # will then say so
                return
            # A fixed rate; after a stall (the process descheduled) one beat, not a burst.
            deadline = max(deadline + interval, time.monotonic())

    # The run ---------------------------------------------------------------------------------

    def run(self) -> int:
        """Read ``start``, run it; the exit code. Raises ``_Gone`` if Blender went away."""
        try:
            return self._run()
        finally:
            self._quiet.set()

    def _run(self) -> int:
        try:
            message = self.reader.read()
        except Exception as error:  # whatever the reader raises, Blender gets an answer
            return self.fail("input", _input_message(error, ProtocolError))
        if message is None:
            log.info("stdin closed before a start message: nothing to do")
            return EXIT_ERROR
        liveness.mark(liveness.STARTING, 0)
        if self.heartbeat_s is not None:
            threading.Thread(
                target=self._beat, args=(self.heartbeat_s,), name="clipmesh-heartbeat", daemon=True
            ).start()
        if message.type != "start":
            return self.fail("input", f"the first message must be 'start', not {message.type!r}")
        try:
            request = self.request = messages.decode_start(message)
            scene = Scene(request.objects, request.prompt, request.images, request.negatives)
            config = config_from_request(request)
        except Exception as error:  # ProtocolError and MeshError are ValueErrors, clear ones
            return self.fail("input", _input_message(error, ValueError))
        self.optimized = [i for i, obj in enumerate(scene.objects) if not obj.frozen]
        log.info(
            "generating %r: %d iterations, %d of %d objects optimized",
            scene.prompt,
            config.iterations,
            len(self.optimized),
            len(scene.objects),
        )
        threading.Thread(target=self._listen, name="clipmesh-stdin", daemon=True).start()
        return self._generate(scene, config)

    def _generate(self, scene: Scene, config: Config) -> int:
        try:
            with liveness.marking_imports(liveness.LOADING_ENGINE):  # seconds: torch, open_clip
                from ..guidance import OfflineError
                from ..optim.loop import (
                    NumericalError,
                    OutOfMemory,
                    check_guidance,
                    generate,
                    load_diffusion,
                    load_guidance,
                    load_prior,
                    pick_device,
                )
                from ..optim.memory import is_out_of_memory, out_of_memory_message
        except ModuleNotFoundError as error:
            return self.fail("setup", _missing_module(error))

        def load(what: str, build: Callable[[], Any]) -> tuple[Any, int | None]:
            """(``build()``, None), or (None, the exit code of its failure): weights missing
            offline are offline; a name or file that does not exist, or a prior for a CLIP
            model the guidance lacks, is the user's input to fix, not an internal error with
            a traceback."""
            try:
                return build(), None
            except OfflineError as error:
                return None, self.fail("offline", str(error))
            except ImportError as error:  # diffusers, for score distillation
                return None, self.fail("setup", f"cannot load {what}: {error}")
            except (ValueError, FileNotFoundError) as error:
                return None, self.fail("input", f"cannot load {what}: {error}")
            except Exception as error:
                if not is_out_of_memory(error):
                    trace = traceback.format_exc()
                    return None, self.fail("internal", f"{type(error).__name__}: {error}", trace)
                return None, self.fail("memory", out_of_memory_message(pick_device(config.device)))

        try:
            check_guidance(scene, config)
        except ValueError as error:
            return self.fail("input", str(error))
        # The models are loaded before the run starts, so that each failure is said first.
        guidance = diffusion = prior = None  # prior: generate's prompt -> targets
        if config.uses_clip:
            guidance, failed = load("the CLIP model", lambda: load_guidance(config))
            if failed is not None:
                return failed
            if config.prior_weight > 0 and config.prior_checkpoint:
                prior, failed = load("the diffusion prior", lambda: load_prior(config, guidance))
                if failed is not None:
                    return failed
        if config.uses_sds:
            diffusion, failed = load("the diffusion model", lambda: load_diffusion(config))
            if failed is not None:
                return failed
        try:
            result = generate(
                scene,
                config,
                on_progress=self.on_progress,
                guidance=guidance,
                prior=prior,
                diffusion=diffusion,
            )
        except _Gone:
            raise
        except OfflineError as error:
            return self.fail("offline", str(error))
        except MeshError as error:  # e.g. UVs the limit surface cannot use
            return self.fail("input", str(error))
        except ModuleNotFoundError as error:  # xatlas and scipy load on first use
            return self.fail("setup", _missing_module(error))
        except (NumericalError, OutOfMemory) as error:
            kind = "memory" if isinstance(error, OutOfMemory) else "numerical"
            try:
                # No ``done`` follows: this last good state is what Blender keeps, maps in full.
                self.send_update(
                    error.result.iterations, error.result.objects, True, full_size=True
                )
            except _NonFinite as bad:  # Blender keeps the last update it had instead
                return self.fail(kind, f"{error}; the last good state was not sent: {bad}")
            return self.fail(kind, str(error))
        except _NonFinite as error:  # from an update, in the progress callback
            return self.fail("numerical", str(error))
        except Exception as error:  # every failure must reach Blender
            return self.fail("internal", f"{type(error).__name__}: {error}", traceback.format_exc())
        if self.input_error is not None:
            return self.fail("input", self.input_error)
        try:
            self.send_done(result)
        except _NonFinite as error:
            return self.fail("numerical", str(error))
        return EXIT_DONE


def _missing_module(error: ModuleNotFoundError) -> str:
    return (
        f"the worker's Python ({sys.executable}) cannot import {error.name!r}: install the "
        "engine's dependencies (CLIP-Mesh preferences: Install Dependencies) or name a worker "
        "Python that has them"
    )


def main() -> int:
    """``python -m clipmesh.worker``: one run over stdin/stdout; the exit code."""
    frames_in, frames_out = take_std_streams()
    logging.basicConfig(
        level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    worker = Worker(frames_in, frames_out, heartbeat_s=messages.HEARTBEAT_INTERVAL_S)
    engine_log = logging.getLogger("clipmesh")
    engine_log.setLevel(logging.INFO)
    forward = _ForwardHandler(worker)
    engine_log.addHandler(forward)
    try:
        return worker.run()
    except _Gone:
        log.info("Blender closed the pipe: exiting")
        return EXIT_ERROR
    except KeyboardInterrupt:  # Ctrl-C in the terminal Blender runs in reaches us too
        return EXIT_ERROR
    finally:
        engine_log.removeHandler(forward)
