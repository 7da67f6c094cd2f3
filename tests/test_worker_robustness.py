"""The worker against hostile or broken input, its heartbeat, and its guard against NaN.

Issue 15: whatever a frame holds, and whatever Python error decoding it raises, the worker
answers with one ``error`` of kind "input" and a clean exit, before or during a run; it sends
a ``heartbeat`` from a thread of its own from ``start`` until ``done`` or ``error``, each with
the progress mark of its main thread's work; and no state it sends holds NaN or infinity.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from io import BytesIO

import numpy as np
import pytest
from test_worker import Child, frames, plane_object, request, sphere_object, start_message
from tiny_clip import write_tiny_model_dir

from clipmesh import liveness
from clipmesh.geometry import uv_sphere
from clipmesh.optim.loop import NumericalError, ObjectResult, Progress, Result, _Loop
from clipmesh.protocol import WORKER_TO_BLENDER, Message, encode, iter_messages
from clipmesh.worker import messages as worker_messages
from clipmesh.worker.messages import decode_heartbeat, decode_update, encode_start
from clipmesh.worker.run import EXIT_ERROR, EXIT_INPUT, Worker


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> str:
    return write_tiny_model_dir(tmp_path_factory.mktemp("tiny-clip"))


def raw_frame(header: bytes) -> bytes:
    """A frame of raw header bytes and no arrays: what ``encode`` would refuse to write."""
    return struct.pack("<I", len(header)) + header


def huge_integer_frame(message_type: str) -> bytes:
    """A header with a 5000-digit integer: past Python's int conversion limit (4300)."""
    header = b'{"v":3,"type":"%s","n":%s,"arrays":[]}' % (message_type.encode(), b"7" * 5000)
    return raw_frame(header)


def start_frame(**changes) -> bytes:
    """A start frame of ``test_worker.start_message(**changes)``."""
    return encode("start", *start_message(**changes))


def run_bytes(data: bytes, worker: Worker | None = None) -> tuple[int, list[Message]]:
    """A ``Worker`` reading ``data`` (its stdin ends there): its exit code and what it sent."""
    frames_out = BytesIO()
    worker = worker or Worker(BytesIO(data), frames_out)
    code = worker.run()
    return code, list(iter_messages(BytesIO(worker.frames_out.getvalue()), types=WORKER_TO_BLENDER))


# --------------------------------------------------------------------------------------------
# Finding 3: a malformed start is answered with an error frame, whatever its decoding raises

NOT_A_NUMBER_MATRIX = [[{}, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
HUGE_SHAPE = raw_frame(
    b'{"v":3,"type":"start","arrays":[{"name":"0.faces","dtype":"int32",'
    b'"shape":[9223372036854775808,0],"nbytes":0}]}'
)
ISSUE_REPRO = raw_frame(
    b'{"v":3,"type":"start","objects":[{"trainable":5}],"prompt":"x","arrays":[]}'
)


@pytest.mark.parametrize(
    "data",
    [
        huge_integer_frame("start"),
        HUGE_SHAPE,
        ISSUE_REPRO,
        start_frame(**{"objects.0.trainable": 5}),
        start_frame(**{"objects.0.transform": NOT_A_NUMBER_MATRIX}),
        start_frame(**{"objects.0.transform": [[1, 2], [3]]}),
        start_frame(**{"streaming": {"every": "2"}}),
        start_frame(**{"config": {"iterations": [1]}}),
    ],
    ids=[
        "huge-integer", "huge-shape", "issue-repro", "trainable-number", "matrix-element-object",
        "ragged-matrix", "streaming-string", "config-list",
    ],
)  # fmt: skip
def test_a_malformed_start_is_an_input_error(monkeypatch, data):
    def accepted(config):
        raise AssertionError("the malformed start was accepted")

    monkeypatch.setattr("clipmesh.optim.loop.load_guidance", accepted)
    code, received = run_bytes(data)
    assert code == EXIT_INPUT
    assert [m.type for m in received] == ["error"]
    error = received[0].fields
    assert error["kind"] == "input" and error["message"] and not error["traceback"]


@pytest.mark.parametrize(
    "error",
    [TypeError("unhashable"), OverflowError("too big"), RecursionError("too deep"), KeyError(3)],
    ids=lambda error: type(error).__name__,
)
def test_any_error_decoding_the_start_is_an_input_error_naming_its_type(monkeypatch, error):
    """The worker's own guarantee, whatever the decoder below it lets through."""

    def broken(message):
        raise error

    monkeypatch.setattr(worker_messages, "decode_start", broken)
    code, received = run_bytes(start_frame())
    assert code == EXIT_INPUT and [m.type for m in received] == ["error"]
    assert received[0].fields["kind"] == "input"
    expected = f"malformed start message: {type(error).__name__}: {error}"
    assert received[0].fields["message"] == expected


@pytest.mark.parametrize(
    "error", [ValueError("bad digits"), MemoryError(), RecursionError("deep")], ids=repr
)
def test_any_error_reading_the_start_is_an_input_error(error):
    worker = Worker(BytesIO(start_frame()), BytesIO())

    def broken():
        raise error

    worker.reader.read = broken
    code, received = run_bytes(b"", worker)
    assert code == EXIT_INPUT and [m.type for m in received] == ["error"]
    message = received[0].fields["message"]
    assert received[0].fields["kind"] == "input"
    assert message.startswith(f"malformed start message: {type(error).__name__}")


@pytest.mark.parametrize(
    "data",
    [huge_integer_frame("start"), start_frame(**{"objects.0.transform": NOT_A_NUMBER_MATRIX})],
    ids=["huge-integer", "matrix-element-object"],
)
def test_the_worker_process_answers_a_malformed_start_without_a_traceback(tmp_path, data):
    child = Child(tmp_path)
    child.write(data)
    child.proc.stdin.close()
    received = child.rest()
    assert child.wait() == EXIT_INPUT, child.stderr
    assert [m.type for m in frames(received)] == ["error"]
    assert received[-1].fields["kind"] == "input"
    assert "Traceback" not in child.stderr


# --------------------------------------------------------------------------------------------
# Finding 7: NaN in a frozen object's map is that object's input error


def test_nan_in_a_frozen_objects_albedo_is_an_input_error_naming_it():
    albedo = start_message()[1]["1.albedo"].copy()
    albedo[1, 2, 0] = np.nan
    code, received = run_bytes(start_frame(**{"1.albedo": albedo}))
    assert code == EXIT_INPUT and [m.type for m in received] == ["error"]
    error = received[0].fields
    assert error["kind"] == "input"
    assert "'Ground'" in error["message"] and "albedo" in error["message"]
    assert "non-finite" in error["message"] and "iteration" not in error["message"]


# --------------------------------------------------------------------------------------------
# Finding 4: the stdin listener survives any frame


def test_a_frame_that_breaks_the_decoder_during_a_run_ends_the_run(tiny_model, tmp_path):
    """The stop frame's 5000-digit integer once killed the listener thread: the run went on
    to its end, every later ``stop`` and the end of stdin unheard. Here stdin stays open, so
    only the bad frame can end the run early."""
    child = Child(tmp_path)
    child.write(encode("start", *encode_start(request(tiny_model, iterations=400))))
    child.until("progress")
    child.write(huge_integer_frame("stop"))
    after = frames(child.rest())
    assert child.wait() == EXIT_INPUT, child.stderr
    assert after[-1].type == "error" and after[-1].fields["kind"] == "input"
    # 200 reports if it ran to its end; the one in flight, at most one more, otherwise.
    assert [m.type for m in after].count("progress") <= 2
    assert "Traceback" not in child.stderr


@pytest.mark.parametrize(
    "error", [ValueError("digits"), TypeError("unhashable"), RecursionError("deep")], ids=repr
)
def test_any_error_the_listener_meets_stops_the_run_as_an_input_error(tiny_model, error):
    worker = Worker(BytesIO(encode("start", *encode_start(request(tiny_model)))), BytesIO())
    read = worker.reader.read
    calls = []

    def start_then_broken() -> Message | None:
        calls.append(1)
        if len(calls) == 1:
            return read()
        raise error

    worker.reader.read = start_then_broken
    code, received = run_bytes(b"", worker)
    assert code == EXIT_INPUT
    final = received[-1]
    assert final.type == "error" and final.fields["kind"] == "input"
    assert type(error).__name__ in final.fields["message"]
    # Stopped at the first report (iteration 2 of 6): the listener lived to set the stop.
    assert [m.fields["iteration"] for m in received if m.type == "progress"] == [2]


# --------------------------------------------------------------------------------------------
# The heartbeat

INTERVAL_S = 0.25
LOAD_S = 4 * INTERVAL_S

#: The worker's main with a short heartbeat interval and a model that takes a while to load.
SLOW_LOADING_WORKER = f"""
import sys, time
import clipmesh.optim.loop as loop
from clipmesh.worker import messages
from clipmesh.worker.run import main

messages.HEARTBEAT_INTERVAL_S = {INTERVAL_S}
load_guidance = loop.load_guidance


def slow_load_guidance(config):
    time.sleep({LOAD_S})  # a large CLIP model loading
    return load_guidance(config)


loop.load_guidance = slow_load_guidance
sys.exit(main())
"""


def test_heartbeats_come_from_start_to_done_and_never_after(tiny_model, tmp_path):
    child = Child(tmp_path, code=SLOW_LOADING_WORKER)
    child.write(encode("start", *encode_start(request(tiny_model))))
    received = child.rest_timed()  # every frame parsed: heartbeats never split another frame
    assert child.wait() == 0, child.stderr
    types = [m.type for _, m in received]
    assert types[-1] == "done", types  # nothing after done, no heartbeat either
    beats = [(t, m) for t, m in received if m.type == "heartbeat"]
    assert all(decode_heartbeat(m).phase in liveness.PHASES and m.arrays == {} for _, m in beats)
    # While the model loads, before anything of the run.
    first_frame = types.index("topology")
    assert types[:first_frame].count("heartbeat") >= 2
    # At the interval, from the first beat on to done.
    elapsed = received[-1][0] - beats[0][0]
    assert len(beats) >= elapsed / INTERVAL_S - 1, (len(beats), elapsed)


def test_the_heartbeat_carries_the_mark_of_the_main_threads_work(tiny_model, monkeypatch):
    """Each beat carries the latest progress mark: the phases in their order, the iteration
    while optimizing, also between reports; a main thread that blocks (here in iteration 3)
    leaves the mark where it was while the beats go on: what Blender tells it by."""
    blocked, release = threading.Event(), threading.Event()
    step = _Loop.step

    def blocking_step(loop):
        if loop.run.iteration == 3 and not release.is_set():
            blocked.set()
            release.wait(30)
        return step(loop)

    def unblock_later():
        blocked.wait(30)
        time.sleep(10 * 0.02)  # ten beats' time
        release.set()

    monkeypatch.setattr(_Loop, "step", blocking_step)
    read_fd, write_fd = os.pipe()  # stdin stays open: its end would stop the run
    frames_out = BytesIO()
    worker = Worker(os.fdopen(read_fd, "rb", buffering=0), frames_out, heartbeat_s=0.02)
    frame = encode("start", *encode_start(request(tiny_model)))
    threading.Thread(target=os.write, args=(write_fd, frame), daemon=True).start()
    threading.Thread(target=unblock_later, daemon=True).start()
    try:
        assert worker.run() == 0
    finally:
        os.close(write_fd)
    sent = list(iter_messages(BytesIO(frames_out.getvalue()), types=WORKER_TO_BLENDER))
    marks = [decode_heartbeat(m) for m in sent if m.type == "heartbeat"]
    phases = [liveness.PHASES.index(m.phase) for m in marks]
    assert phases == sorted(phases), marks  # never back to an earlier phase
    counts = [m.count for m in marks if m.phase == liveness.OPTIMIZING]
    assert counts == sorted(counts) and counts[-1] >= 3, marks
    # Blocked in iteration 3 (between the reports of 2 and 4): the same mark, beat after beat.
    assert marks.count(liveness.Mark(liveness.OPTIMIZING, 3)) >= 5, marks


def test_no_heartbeat_follows_an_error(monkeypatch):
    failed = threading.Event()

    def failing_load(config):
        time.sleep(10 * 0.02)  # ten heartbeats' time
        failed.set()
        raise ValueError("no such model")

    monkeypatch.setattr("clipmesh.optim.loop.load_guidance", failing_load)
    frames_out = BytesIO()
    worker = Worker(BytesIO(start_frame()), frames_out, heartbeat_s=0.02)
    assert worker.run() == EXIT_INPUT
    sent_at_the_end = frames_out.getvalue()
    time.sleep(5 * 0.02)  # five more heartbeats' time: none may come
    assert frames_out.getvalue() == sent_at_the_end
    types = [m.type for m in iter_messages(BytesIO(sent_at_the_end), types=WORKER_TO_BLENDER)]
    assert failed.is_set() and types[-1] == "error" and "heartbeat" in types


# --------------------------------------------------------------------------------------------
# NaN and infinity never reach Blender


def object_result(name: str) -> ObjectResult:
    """A finite result of the sphere: maps of 16 x 16 texels."""
    mesh = uv_sphere()
    return ObjectResult(
        name,
        mesh.vertices.copy(),
        mesh.vertices.copy(),
        mesh.faces,
        mesh.uvs,
        mesh.uv_faces,
        mesh.vertices.copy(),
        np.full((16, 16, 4), 0.5),
        np.full((16, 16, 3), 0.5),
    )


def broken_results(part: str) -> list[ObjectResult]:
    """The sphere (optimized) with ``part`` broken, and the ground (frozen)."""
    sphere = object_result("Sphere.001")
    if part == "vertices":
        sphere.vertices[5, 1] = np.nan
    elif part == "float32 vertices":
        sphere.vertices[5, 1] = 1e39  # finite in float64, infinite in float32 as it goes out
    elif part == "albedo":
        sphere.albedo[3, 4, 0] = np.inf
    else:
        sphere.normal_map[3, 4, 2] = -np.inf
    return [sphere, object_result("Ground")]


PARTS = {"vertices": "vertices", "float32 vertices": "vertices", "albedo": "albedo"}
PARTS["normal map"] = "normal map"


@pytest.fixture
def no_model(monkeypatch):
    monkeypatch.setattr("clipmesh.optim.loop.load_guidance", lambda config: None)


def assert_numerical_error_naming_the_sphere(
    code: int, received: list[Message], part: str
) -> Message:
    assert code == EXIT_ERROR
    assert [m.type for m in received] == ["topology", "error"]  # no update, no done
    error = received[-1].fields
    assert error["kind"] == "numerical"
    assert "'Sphere.001'" in error["message"] and PARTS[part] in error["message"]
    return received[-1]


@pytest.mark.usefixtures("no_model")
@pytest.mark.parametrize("part", ["vertices", "float32 vertices", "albedo", "normal map"])
def test_a_non_finite_update_is_not_sent(monkeypatch, part):
    def generate(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        objects = broken_results(part)
        on_progress(Progress(2, 6, 1.0, {}, 0.1, 0.2, lambda: objects))
        raise AssertionError("the worker went on after a non-finite update")

    monkeypatch.setattr("clipmesh.optim.loop.generate", generate)
    code, received = run_bytes(start_frame())
    error = assert_numerical_error_naming_the_sphere(code, received, part)
    assert "iteration 2" in error.fields["message"]


@pytest.mark.usefixtures("no_model")
@pytest.mark.parametrize("part", ["vertices", "float32 vertices", "albedo", "normal map"])
def test_a_non_finite_result_is_not_sent(monkeypatch, part):
    def generate(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        return Result(broken_results(part), [1.0] * 6, 6)

    monkeypatch.setattr("clipmesh.optim.loop.generate", generate)
    code, received = run_bytes(start_frame())
    error = assert_numerical_error_naming_the_sphere(code, received, part)
    assert "iteration 6" in error.fields["message"]


@pytest.mark.usefixtures("no_model")
def test_a_non_finite_last_good_state_is_not_sent(monkeypatch):
    def generate(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        raise NumericalError("3 non-finite steps in a row", Result(broken_results("albedo"), [], 4))

    monkeypatch.setattr("clipmesh.optim.loop.generate", generate)
    code, received = run_bytes(start_frame())
    error = assert_numerical_error_naming_the_sphere(code, received, "albedo")
    assert error.fields["message"].startswith("3 non-finite steps in a row")


@pytest.mark.usefixtures("no_model")
def test_a_finite_state_is_sent_as_it_was(monkeypatch):
    """The guard changes nothing else: the same run with finite values ends in ``done``."""

    def generate(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        objects = [object_result("Sphere.001"), object_result("Ground")]
        on_progress(Progress(2, 6, 1.0, {}, 0.1, 0.2, lambda: objects))
        return Result(objects, [1.0] * 6, 6)

    monkeypatch.setattr("clipmesh.optim.loop.generate", generate)
    code, received = run_bytes(start_frame())
    assert code == 0
    assert [m.type for m in received] == ["topology", "update", "progress", "done"]
    (state,) = decode_update(received[-1], 2)
    assert np.array_equal(state.vertices, uv_sphere().vertices.astype(np.float32))


def test_an_error_goes_out_whatever_its_message_holds():
    """A message echoing a hostile value: ten million characters (past the header limit),
    a lone surrogate (valid in JSON, not in UTF-8). Clipped and escaped, not a failed frame."""
    out = BytesIO()
    worker = Worker(BytesIO(), out)
    assert worker.fail("input", "bad \ud800 " + "x" * 10**7, "y" * 10**7 + " \udfff") == EXIT_INPUT
    (error,) = iter_messages(BytesIO(out.getvalue()), types=WORKER_TO_BLENDER)
    message, trace = error.fields["message"], error.fields["traceback"]
    assert message.startswith("bad \\ud800 xxx") and len(message) < 10_000
    assert trace.endswith("yyy \\udfff") and len(trace) < 100_000


# --------------------------------------------------------------------------------------------
# Values of the wrong type or past any sense: refused by name, before any work

ONE_POINT = np.zeros_like(sphere_object().vertices)  # the optimized sphere, collapsed
FAR = plane_object().vertices.copy()  # the frozen ground, one corner far away
FAR[4] = (1e300, 0.0, 0.0)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"config.device": 5}, "device must be 'auto', 'cpu', 'mps' or a match of"),
        ({"config.seed": "s"}, "seed must be an integer in [0, 9223372036854775807], got 's'"),
        ({"config.texture_res": 10**9}, "texture_res must be an integer in [1, 8192]"),
        ({"config.iterations": "x"}, "iterations must be an integer in [0, 1000000], got 'x'"),
        ({"0.vertices": ONE_POINT}, "'Sphere.001': its faces have no size to frame"),
        ({"1.vertices": FAR}, "'Ground': vertex 4 lies beyond 1e+07 from the origin (1e+300, 0,"),
        (
            {"negatives": [{"text": "blurry", "weight": 1e308, "label": "", "size": None}]},
            "the weight must be a finite number above 0 and at most 1000, got 1e+308",
        ),
    ],
    ids=["device", "seed", "texture-res", "iterations", "one-point", "far-vertex", "weight"],
)
def test_absurd_values_are_input_errors_naming_the_field(changes, expected):
    code, sent = run_bytes(start_frame(**changes))
    assert code == EXIT_INPUT
    assert [m.type for m in sent] == ["error"]
    assert sent[0].fields["kind"] == "input"
    assert expected in sent[0].fields["message"]
