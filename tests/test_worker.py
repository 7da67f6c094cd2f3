"""The worker process (``python -m clipmesh.worker``) over real pipes, with a tiny CLIP on disk.

The reference for what the worker streams is the same run made in this process through
``generate`` (same seed, one thread each): the worker must send exactly that state, in object
space and in Blender's pixel layout.
"""

import os
import queue
import subprocess
import sys
import threading
import time
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
import torch
from devices import device_params
from tiny_clip import write_tiny_model_dir

from clipmesh.geometry import grid, uv_sphere
from clipmesh.optim.config import preset
from clipmesh.optim.loop import NumericalError, OutOfMemory, generate
from clipmesh.protocol import (
    WORKER_TO_BLENDER,
    Message,
    ProtocolError,
    encode,
    iter_messages,
    read_message,
    write_message,
)
from clipmesh.scene import Scene, SceneObject, plain_color, template_sphere
from clipmesh.worker.messages import (
    StartRequest,
    Streaming,
    decode_start,
    decode_topology,
    decode_update,
    encode_start,
)
from clipmesh.worker.run import Worker, config_from_request

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

#: The sphere's placement in the world: scale 2, then a translation.
MATRIX = np.diag([2.0, 2.0, 2.0, 1.0])
MATRIX[:3, 3] = (1.0, -2.0, 0.5)
STREAMING = Streaming(every=2, maps_every=2, maps_res=8)
TINY = dict(iterations=6, batch=2, render_res=32, texture_res=16, device="cpu")


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> str:
    return write_tiny_model_dir(tmp_path_factory.mktemp("tiny-clip"))


def sphere_object() -> SceneObject:
    mesh = uv_sphere()
    return SceneObject(
        "Sphere.001", mesh.vertices, mesh.faces, mesh.uvs, mesh.uv_faces, transform=MATRIX
    )


def plane_object() -> SceneObject:
    """Frozen context below the sphere: one colour, no UVs of its own."""
    plane = grid(2, 2, size=8.0)
    albedo, uvs, uv_faces = plain_color((0.2, 0.6, 0.3, 1.0), len(plane.faces), None, None)
    vertices = plane.vertices - (0, 0, 2.5)
    return SceneObject("Ground", vertices, plane.faces, uvs, uv_faces, albedo, trainable=())


def request(model: str, objects=None, **config) -> StartRequest:
    config = {**TINY, "clip_models": [[model, None]], **config}
    objects = objects if objects is not None else [sphere_object(), plane_object()]
    return StartRequest("a red apple", objects, "draft", config, STREAMING)


class Child:
    """The worker on pipes (``python -m clipmesh.worker``, or ``python -c code``); a thread
    queues (arrival time, message), then None at the end of its stdout."""

    def __init__(self, tmp_path: Path, threaded: bool = True, code: str | None = None) -> None:
        self.log_path = tmp_path / f"worker-{time.monotonic_ns()}.log"
        argv = ["-m", "clipmesh.worker"] if code is None else ["-c", code]
        with open(self.log_path, "wb") as log:  # a file: a full stderr pipe would block it
            self.proc = subprocess.Popen(
                [sys.executable, *argv],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                cwd=ROOT,
                env=ENV,
            )
        self.queue: queue.Queue = queue.Queue()
        if threaded:
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        try:
            for message in iter_messages(self.proc.stdout, types=WORKER_TO_BLENDER):
                self.queue.put((time.monotonic(), message))
            self.queue.put(None)
        except Exception as error:  # handed to the test
            self.queue.put(error)

    def send(self, message_type: str, fields=None, arrays=None) -> None:
        write_message(self.proc.stdin, message_type, fields, arrays)

    def write(self, data: bytes) -> None:
        """Raw bytes onto the worker's stdin (a frame that ``send`` could not make)."""
        self.proc.stdin.write(data)
        self.proc.stdin.flush()

    def start(self, req: StartRequest) -> None:
        self.send("start", *encode_start(req))

    def next_timed(self, timeout: float = 60) -> tuple[float, Message] | None:
        item = self.queue.get(timeout=timeout)
        if isinstance(item, Exception):
            raise item
        return item

    def next(self, timeout: float = 60) -> Message | None:
        item = self.next_timed(timeout)
        return None if item is None else item[1]

    def until(self, message_type: str) -> list[Message]:
        """Messages up to and including the first of ``message_type``."""
        seen = []
        while (message := self.next()) is not None:
            seen.append(message)
            if message.type == message_type:
                return seen
        raise AssertionError(f"the worker ended before a {message_type!r}: {self.stderr}")

    def rest_timed(self) -> list[tuple[float, Message]]:
        """(arrival time, message) of everything up to the end of its stdout."""
        seen = []
        while (item := self.next_timed()) is not None:
            seen.append(item)
        return seen

    def rest(self) -> list[Message]:
        return [message for _, message in self.rest_timed()]

    def wait(self, timeout: float = 30) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self.proc.kill()

    @property
    def stderr(self) -> str:
        return self.log_path.read_text(errors="replace")


def frames(messages: list[Message]) -> list[Message]:
    """Without the ``log`` and ``heartbeat`` messages: sent from other threads, they come
    in at any point of a run."""
    return [m for m in messages if m.type not in ("log", "heartbeat")]


# --------------------------------------------------------------------------------------------
# A full run, and the same run in-process


@pytest.fixture(scope="module")
def full_run(tiny_model, tmp_path_factory):
    req = request(tiny_model)
    child = Child(tmp_path_factory.mktemp("worker"))
    child.start(req)
    messages = child.rest()
    return req, messages, child.wait(), child.stderr


@pytest.fixture(scope="module")
def reference(tiny_model):
    """Snapshots at each progress call and the result of the same run in this process, the
    sphere given in object space (the template itself) with the transform."""
    sphere = template_sphere("Sphere.001", kind="uv_sphere")  # sphere_object()'s mesh
    sphere.transform = MATRIX
    ground = plane_object()
    config = preset("draft", **TINY, clip_models=[[tiny_model, None]], progress_every=2)
    snapshots = {}

    def keep(progress):
        snapshots[progress.iteration] = progress.snapshot()

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = generate(Scene([sphere, ground], "a red apple"), config, on_progress=keep)
    finally:
        torch.set_num_threads(threads)
    return snapshots, result


def test_messages_come_in_order_and_the_run_ends_with_done(full_run):
    _, messages, returncode, stderr = full_run
    assert returncode == 0, stderr
    assert "Traceback" not in stderr
    types = [m.type for m in frames(messages)]
    # Each report's state before its progress: the progress shown never runs ahead of it.
    expected = ["topology", "update", "progress", "update", "progress", "update", "progress"]
    assert types == [*expected, "done"]
    progress = [m.fields for m in messages if m.type == "progress"]
    assert [p["iteration"] for p in progress] == [2, 4, 6]
    assert all(p["iterations"] == 6 and np.isfinite(p["loss"]) for p in progress)
    assert {"clip", "laplacian"} <= set(progress[0]["parts"])
    assert [m.fields["iteration"] for m in messages if m.type == "update"] == [2, 4, 6]
    done = messages[-1]
    assert done.fields["stopped"] is False and done.fields["iterations"] == 6
    # The engine's INFO records are forwarded as log messages too.
    logs = [m.fields for m in messages if m.type == "log"]
    assert any("generating 'a red apple'" in entry["message"] for entry in logs)
    assert all(entry["level"] in ("INFO", "WARNING") for entry in logs)


def test_topology_and_updates_hold_only_the_optimized_object(full_run, reference):
    _, messages, _, _ = full_run
    snapshots, _ = reference
    topology = decode_topology(next(m for m in messages if m.type == "topology"), 2)
    assert list(topology) == [0]  # the frozen ground is not streamed
    n_vertices, faces, uvs, uv_faces = topology[0]
    ref = snapshots[2][0]
    assert n_vertices == len(ref.vertices)
    assert np.array_equal(faces, ref.faces) and np.array_equal(uv_faces, ref.uv_faces)
    assert np.allclose(uvs, ref.uvs, atol=1e-6)
    for update in (m for m in messages if m.type in ("update", "done")):
        states = decode_update(update, 2)
        assert [s.index for s in states] == [0]
        assert len(states[0].vertices) == n_vertices


def test_vertices_come_back_in_object_space(full_run, reference):
    _, messages, _, _ = full_run
    snapshots, result = reference
    updates = [m for m in messages if m.type == "update"]
    for update in updates:
        (state,) = decode_update(update, 2)
        expected = snapshots[update.fields["iteration"]][0].vertices
        assert np.allclose(state.vertices, expected, atol=1e-4)
    (final,) = decode_update(messages[-1], 2)
    assert np.allclose(final.vertices, result.objects[0].vertices, atol=1e-4)
    # Near the template's unit sphere at the origin, not the world's radius-2 one at (1,-2,.5).
    radii = np.linalg.norm(final.vertices, axis=1)
    assert 0.8 < radii.min() and radii.max() < 1.1
    assert np.abs(final.vertices.mean(axis=0)).max() < 0.05


def mean_of_2x2_blocks(image: np.ndarray) -> np.ndarray:
    return (image[0::2, 0::2] + image[1::2, 0::2] + image[0::2, 1::2] + image[1::2, 1::2]) / 4


def with_alpha(image: np.ndarray) -> np.ndarray:
    return np.concatenate([image, np.ones((*image.shape[:2], 1))], axis=-1)


def test_maps_follow_maps_every_and_maps_res_bottom_row_first(full_run, reference):
    _, messages, _, _ = full_run
    snapshots, result = reference
    updates = [m for m in messages if m.type == "update"]
    has_maps = [decode_update(m, 2)[0].albedo is not None for m in updates]
    assert has_maps == [True, False, True]  # the first update, then every 2nd
    for update in (updates[0], updates[2]):
        (state,) = decode_update(update, 2)
        ref = snapshots[update.fields["iteration"]][0]
        assert state.albedo.shape == state.normal.shape == (8, 8, 4)
        assert np.allclose(state.albedo, mean_of_2x2_blocks(ref.albedo)[::-1], atol=1e-5)
        normal = with_alpha(mean_of_2x2_blocks(ref.normal_map))[::-1]
        assert np.allclose(state.normal, normal, atol=1e-5)
    (done,) = decode_update(messages[-1], 2)
    final = result.objects[0]
    assert done.albedo.shape == done.normal.shape == (16, 16, 4)  # texture_res, full size
    assert np.allclose(done.albedo, final.albedo[::-1], atol=1e-5)
    assert np.allclose(done.normal, with_alpha(final.normal_map)[::-1], atol=1e-5)
    assert not np.allclose(done.albedo, final.albedo, atol=1e-3)  # the flip is not a no-op


# --------------------------------------------------------------------------------------------
# Stopping, and Blender going away


def test_stop_ends_the_run_with_done(tiny_model, tmp_path):
    child = Child(tmp_path)
    child.start(request(tiny_model, iterations=300))
    child.until("update")
    child.send("stop")
    messages = child.rest()
    assert child.wait() == 0, child.stderr
    done = messages[-1]
    assert done.type == "done" and done.fields["stopped"] is True
    assert done.fields["iterations"] < 20
    (state,) = decode_update(done, 2)
    assert state.albedo.shape == (16, 16, 4)
    logs = [m.fields["message"] for m in messages if m.type == "log"]
    assert any("stopped at iteration" in line for line in logs)


def test_blender_going_away_ends_the_worker_quietly(tiny_model, tmp_path):
    child = Child(tmp_path, threaded=False)
    watchdog = threading.Timer(120, child.proc.kill)
    watchdog.start()
    try:
        child.start(request(tiny_model, iterations=300))
        while read_message(child.proc.stdout, types=WORKER_TO_BLENDER).type != "update":
            pass
        closed = time.monotonic()
        child.proc.stdin.close()
        child.proc.stdout.close()  # its next frame meets a broken pipe
        returncode = child.wait(timeout=30)
        took = time.monotonic() - closed
    finally:
        watchdog.cancel()
    assert took < 5.0, f"the worker took {took:.1f} s to exit"
    assert returncode == 1
    assert "Traceback" not in child.stderr and "BrokenPipe" not in child.stderr
    assert "stdin closed: stopping the run" in child.stderr


# --------------------------------------------------------------------------------------------
# Bad input


def test_a_malformed_frame_during_the_run_is_an_input_error(tiny_model, tmp_path):
    child = Child(tmp_path)
    child.start(request(tiny_model, iterations=300))
    child.until("progress")
    child.proc.stdin.write(b"\x05\x00\x00\x00{bad}")
    child.proc.stdin.flush()
    last = frames(child.rest())[-1]
    assert child.wait() == 2
    assert last.type == "error" and last.fields["kind"] == "input"
    assert "not valid JSON" in last.fields["message"]


def start_message(**changes) -> tuple[dict, dict]:
    """The (fields, arrays) of a good start message for the sphere and the ground, then
    ``changes``: ``"objects.0.transform"``-style paths into the fields, ``"0.faces"``-style
    array names; what a hostile or broken client could send, past Blender's own checks."""
    fields, arrays = encode_start(request("unused"))
    for key, value in changes.items():
        if key in arrays or key.split(".")[0].isdigit():
            arrays[key] = value
            continue
        *path, last = key.split(".")
        target = fields
        for part in path:
            target = target[int(part)] if part.isdigit() else target[part]
        target[last] = value
    return fields, arrays


FIN_VERTICES = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
FIN_FACES = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]], np.int32)
GROUND_FACES = len(plane_object().faces)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        (
            {"1.vertices": FIN_VERTICES, "1.faces": FIN_FACES, "1.uv_faces": FIN_FACES * 0},
            ["'Ground'", "shared by 3 faces"],
        ),
        ({"objects.0.transform": np.diag([1.0, 1.0, 0, 1]).tolist()}, ["'Sphere.001'", "singular"]),
        ({"objects.0.trainable": ["vertices", "colour"]}, ["'Sphere.001'", "unknown trainable"]),
        ({"objects.1.level": -1}, ["'Ground'", "level"]),
        ({"objects.1.level": 2**40}, ["'Ground'", "level must be an integer in 0..6"]),
        ({"1.uv_faces": np.full((GROUND_FACES, 3), 7, np.int32)}, ["'Ground'", "UV indices"]),
        ({"config.iterationz": 3}, ["unknown config keys", "iterationz"]),
        ({"config.batch": 0}, ["batch must be an integer in [1, 256], got 0"]),
        ({"streaming.every": 0}, ["streaming.every must be a positive integer"]),
        ({"objects.0.name": "Ground"}, ["names must be unique"]),
        ({"objects.0.trainable": []}, ["every object is frozen"]),
    ],
    ids=[
        "non-manifold", "zero-scale", "unknown-part", "negative-level", "huge-level", "uv-range",
        "config-key", "config-value", "streaming", "duplicate-names", "all-frozen",
    ],
)  # fmt: skip
def test_bad_input_is_an_input_error_naming_the_culprit(tmp_path, changes, expected):
    child = Child(tmp_path)
    child.send("start", *start_message(**changes))
    messages = frames(child.rest())
    assert child.wait() == 2
    assert [m.type for m in messages] == ["error"]
    assert messages[0].fields["kind"] == "input"
    for text in expected:
        assert text in messages[0].fields["message"]


def test_a_start_message_lacking_a_field_is_a_protocol_error():
    """No field has a default on the wire: a client that leaves ``trainable`` out must not
    get a frozen object on one side and a trained one on the other."""
    for key in ("trainable", "transform", "name", "level", "prompt"):
        fields, arrays = start_message()
        del fields["objects"][0][key]
        with pytest.raises(ProtocolError, match=f"object 0 lacks '{key}'"):
            decode_start(Message("start", fields, arrays))


def start_frame() -> bytes:
    return encode("start", *encode_start(request("unused")))


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"\xff\xff\xff\xff", "over the limit"),
        (start_frame()[:-100], "truncated data of array"),
        (b"\x05\x00\x00\x00{bad}", "not valid JSON"),
        (encode("stop"), "first message must be 'start'"),
    ],
    ids=["huge-header", "truncated", "garbage", "stop-first"],
)
def test_a_malformed_first_frame_is_an_input_error(tmp_path, data, expected):
    child = Child(tmp_path)
    child.proc.stdin.write(data)
    child.proc.stdin.close()
    messages = frames(child.rest())
    assert child.wait() == 2
    assert [m.type for m in messages] == ["error"]
    assert messages[0].fields["kind"] == "input" and expected in messages[0].fields["message"]


# --------------------------------------------------------------------------------------------
# The pieces, in-process


STRAY_OUTPUT = """
import os, sys
from clipmesh.protocol import write_message
from clipmesh.worker.run import take_std_streams

frames_in, frames_out = take_std_streams()
print("stray print")
os.write(1, b"stray fd write\\n")
os.system("echo stray child process")
write_message(frames_out, "log", {"level": "INFO", "message": "one"})
sys.stdout.write("stray sys.stdout\\n")
sys.stdout.flush()
stdin_text = sys.stdin.read()  # a library reading stdin gets nothing
write_message(frames_out, "log", {"level": "INFO", "message": frames_in.read().decode()})
write_message(frames_out, "log", {"level": "INFO", "message": repr(stdin_text)})
"""


def test_stray_output_cannot_reach_the_frame_stream():
    result = subprocess.run(
        [sys.executable, "-c", STRAY_OUTPUT],
        input=b"the frames",
        capture_output=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr.decode()
    messages = list(iter_messages(BytesIO(result.stdout)))  # every byte belongs to a frame
    assert [m.fields["message"] for m in messages] == ["one", "the frames", "''"]
    for line in ("stray print", "stray fd write", "stray child process", "stray sys.stdout"):
        assert line in result.stderr.decode()


def test_a_start_message_carries_the_scene_objects_exactly():
    """What Blender builds is what the worker gets: local vertices bit for bit, the transform,
    the trainable set, UVs and maps (float32 on the wire, as Blender stores them), prompt and
    level."""
    image = np.random.default_rng(2).random((4, 6, 4)).astype(np.float32)
    plane = grid(2, 2)
    mapped = SceneObject(
        "Mapped", plane.vertices, plane.faces, plane.uvs, plane.uv_faces, image, trainable=(),
        prompt="a floor", level=2,
    )  # fmt: skip
    shape_only = sphere_object()
    shape_only.trainable = frozenset({"vertices"})
    sent = StartRequest("x", [sphere_object(), mapped, shape_only, plane_object()])
    received = decode_start(Message("start", *encode_start(sent)))
    assert received.streaming == sent.streaming and received.prompt == "x"
    for a, b in zip(sent.objects, received.objects, strict=True):
        assert (a.name, a.trainable, a.prompt, a.level) == (b.name, b.trainable, b.prompt, b.level)
        assert np.array_equal(a.vertices, b.vertices) and b.vertices.dtype == np.float64
        assert np.array_equal(a.faces, b.faces) and np.array_equal(a.transform, b.transform)
        assert np.array_equal(a.uvs.astype(np.float32), b.uvs)
        assert np.array_equal(a.uv_faces, b.uv_faces)
        for what in ("albedo", "normal_map"):
            x, y = getattr(a, what), getattr(b, what)
            assert (x is None and y is None) or np.array_equal(x.astype(np.float32), y)


def test_plain_color_keeps_the_objects_uvs_or_gives_it_one_point():
    plane = grid(2, 2)
    albedo, uvs, uv_faces = plain_color((0.1, 0.2, 0.3, 1.0), 2, plane.uvs, plane.uv_faces)
    assert albedo.shape == (4, 4, 4) and np.allclose(albedo, [0.1, 0.2, 0.3, 1.0])
    assert uvs is plane.uvs and uv_faces is plane.uv_faces
    _, uvs, uv_faces = plain_color((0.1, 0.2, 0.3, 1.0), 2, None, None)
    assert np.array_equal(uvs, [[0.5, 0.5]]) and np.array_equal(uv_faces, np.zeros((2, 3)))


def test_config_from_request_applies_preset_overrides_and_streaming():
    req = request("m", iterations=9)
    config = config_from_request(req)
    assert (config.iterations, config.batch, config.progress_every) == (9, 2, 2)
    assert config.clip_models == (("m", None),)
    assert config.lr_decay == preset("draft").lr_decay
    with pytest.raises(ValueError, match=r"streaming\.every"):
        Streaming(every=0)


def run_in_process(req: StartRequest) -> tuple[int, list[Message]]:
    """A ``Worker`` on in-memory streams: the exit code and what it sent. Its stdin ends right
    after ``start``, so a run that gets as far as a progress report stops there."""
    frames_out = BytesIO()
    code = Worker(BytesIO(encode("start", *encode_start(req))), frames_out).run()
    return code, list(iter_messages(BytesIO(frames_out.getvalue())))


@pytest.mark.parametrize(
    ("failure", "kind", "message"),
    [
        (NumericalError, "numerical", "3 non-finite steps in a row"),
        (OutOfMemory, "memory", "out of memory on cuda:0 rendering 8 views of 512x512 px"),
    ],
)
def test_a_failure_with_a_result_sends_the_last_good_state_then_error(
    tiny_model, reference, monkeypatch, failure, kind, message
):
    _, result = reference

    def failing(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        raise failure(message, result)

    monkeypatch.setattr("clipmesh.optim.loop.generate", failing)
    code, messages = run_in_process(request(tiny_model))
    assert code == 1
    assert [m.type for m in messages] == ["topology", "update", "error"]
    (state,) = decode_update(messages[1], 2)
    assert np.allclose(state.vertices, result.objects[0].vertices, atol=1e-6)
    assert np.allclose(state.albedo, result.objects[0].albedo[::-1], atol=1e-6)  # full size
    error = messages[2].fields
    assert error["kind"] == kind and error["message"] == message and not error["traceback"]


def test_out_of_memory_loading_the_models_is_a_memory_error(tiny_model, monkeypatch):
    def too_big(config):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    monkeypatch.setattr("clipmesh.optim.loop.load_guidance", too_big)
    code, messages = run_in_process(request(tiny_model))
    assert code == 1
    assert [m.type for m in messages] == ["error"]
    error = messages[0].fields
    assert error["kind"] == "memory" and "loading the CLIP models" in error["message"]
    assert "out of memory on cpu" in error["message"]  # the request's device


@pytest.mark.parametrize("device", device_params(include_cpu=False))
def test_the_worker_runs_on_an_accelerator(tiny_model, device):
    # stdin ends after ``start``: the run stops at its first report, with ``done``.
    code, messages = run_in_process(request(tiny_model, device=device))
    assert code == 0, messages[-1].fields
    kinds = [m.type for m in messages if m.type != "log"]
    assert kinds == ["topology", "update", "progress", "done"]
    assert messages[-1].fields["stopped"] is True
    (state,) = decode_update(messages[1], 2)
    assert np.isfinite(state.vertices).all() and np.isfinite(state.albedo).all()


def test_missing_weights_offline_are_an_offline_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "hf"))
    req = request("unused")
    req.config["clip_models"] = [["ViT-B-32", "openai"]]
    code, messages = run_in_process(req)
    assert code == 1
    assert [m.type for m in messages] == ["error"]
    error = messages[0].fields
    assert error["kind"] == "offline" and "ViT-B-32" in error["message"]
    assert str(tmp_path / "hf") in error["message"]  # where to put the file


def test_an_unknown_clip_model_is_an_input_error():
    code, messages = run_in_process(request("no-such-clip-model"))
    assert code == 2
    assert [m.type for m in messages] == ["error"]
    error = messages[0].fields
    assert error["kind"] == "input" and "no-such-clip-model" in error["message"]
    assert not error["traceback"]


def test_other_failures_are_internal_errors_with_the_traceback(tiny_model, monkeypatch):
    def broken(scene, config, on_progress=None, guidance=None, prior=None, diffusion=None):
        raise RuntimeError("a bug in the engine")

    monkeypatch.setattr("clipmesh.optim.loop.generate", broken)
    code, messages = run_in_process(request(tiny_model))
    assert code == 1
    assert [m.type for m in messages] == ["error"]
    error = messages[0].fields
    assert error["kind"] == "internal" and "a bug in the engine" in error["message"]
    assert error["traceback"].startswith("Traceback") and "broken" in error["traceback"]


def test_a_mixed_scene_by_score_distillation(tmp_path):
    """An optimized object with a prompt of its own and a mesh painted by its own prompt, both
    by SDS (a tiny random Stable-Diffusion-architecture model), beside a frozen ground: the
    ground is never streamed, and the painted mesh comes back with its own vertices, faces
    and UVs bit for bit, its maps painted."""
    from tiny_diffusion import RESOLUTION, write_tiny_diffusion

    pytest.importorskip("diffusers")
    folder = write_tiny_diffusion(tmp_path / "tiny-sd")
    apple = sphere_object()
    apple.prompt = "a red apple"
    box = grid(3, 3, size=2.0)
    painted = SceneObject(
        "Box", box.vertices - np.array([0.0, 0.0, 1.0]), box.faces, box.uvs, box.uv_faces,
        trainable=frozenset({"texture"}), prompt="a wooden box",
    )  # fmt: skip
    config = {**TINY, "iterations": 2, "render_res": RESOLUTION}
    config.update(guidance="sds", diffusion_model=str(folder), progress_every=2)
    req = StartRequest("a still life", [apple, painted, plane_object()], "draft", config, STREAMING)
    child = Child(tmp_path)
    child.start(req)
    messages = child.rest()
    assert child.wait() == 0, child.stderr
    assert messages[-1].type == "done", [m.fields for m in messages if m.type == "error"]
    progress = next(m for m in messages if m.type == "progress")
    assert {"sds", "sds:Sphere.001", "sds:Box"} <= set(progress.fields["parts"])
    topology = decode_topology(next(m for m in messages if m.type == "topology"), 3)
    assert sorted(topology) == [0, 1]  # the frozen ground is not streamed
    _, faces, uvs, uv_faces = topology[1]
    assert np.array_equal(faces, painted.faces) and np.array_equal(uv_faces, painted.uv_faces)
    assert np.array_equal(uvs, painted.uvs.astype(np.float32))
    done = {state.index: state for state in decode_update(messages[-1], 3)}
    assert np.array_equal(done[1].vertices, painted.vertices.astype(np.float32))
    assert done[1].albedo is not None and np.ptp(done[1].albedo[..., :3]) > 0
