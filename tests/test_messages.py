"""Tests of the message contents (clipmesh.worker.messages) against hostile input (issue 15).

Each message is built the way a hostile or broken peer could send it, then framed and read
back, so that every check between the wire and the decoded value is exercised.
"""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from clipmesh.liveness import MAX_COUNT, MAX_PHASE_CHARS, OPTIMIZING, Mark
from clipmesh.protocol import Message, ProtocolError, encode, read_message
from clipmesh.scene import SceneObject
from clipmesh.targets import MAX_IMAGE_SIDE, MAX_TARGETS, Target
from clipmesh.worker.messages import (
    MAX_ITERATIONS,
    MAX_MAP_SIDE,
    MAX_RESULT_VERTICES,
    DoneReport,
    ErrorReport,
    LogRecord,
    ObjectUpdate,
    ProgressReport,
    StartRequest,
    decode_done,
    decode_error,
    decode_heartbeat,
    decode_log,
    decode_progress,
    decode_start,
    decode_topology,
    decode_update,
    encode_heartbeat,
    encode_start,
    encode_topology,
    encode_update,
)

#: A closed tetrahedron: the smallest mesh SceneObject accepts.
TETRA_VERTICES = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
TETRA_FACES = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], np.int32)


def tetra(name: str, **changes) -> SceneObject:
    return SceneObject(name, TETRA_VERTICES, TETRA_FACES, **changes)


def start_fields() -> tuple[dict, dict]:
    request = StartRequest("a cube", [tetra("A"), tetra("B", trainable=())], "draft", {})
    return encode_start(request)


def wire(message_type: str, fields: dict, arrays: dict | None = None) -> Message:
    """The message as the other side reads it, after a round trip through a frame."""
    return read_message(io.BytesIO(encode(message_type, fields, arrays or {})))


def raw_start(header_text: bytes) -> Message:
    """A start frame whose header is ``header_text`` exactly (JSON ``encode`` cannot write)."""
    return read_message(io.BytesIO(struct.pack("<I", len(header_text)) + header_text))


# --------------------------------------------------------------------------------------------
# start (finding 3)


def test_the_good_start_message_decodes():
    request = decode_start(wire("start", *start_fields()))
    assert [o.name for o in request.objects] == ["A", "B"]
    assert request.objects[1].frozen and not request.objects[0].frozen


def test_the_issue_repro_frame_is_a_protocol_error():
    header = b'{"v":3,"type":"start","objects":[{"trainable":5}],"prompt":"x","arrays":[]}'
    with pytest.raises(ProtocolError):
        decode_start(raw_start(header))
    # The same object in an otherwise complete message: refused for the object's field.
    fields, arrays = start_fields()
    fields["objects"][0]["trainable"] = 5
    with pytest.raises(ProtocolError, match="object 0: 'trainable' must be a list of strings"):
        decode_start(wire("start", fields, arrays))


@pytest.mark.parametrize(
    ("path", "value", "pattern"),
    [
        # A matrix element of the wrong JSON type raised TypeError from numpy (finding 3).
        (("transform", 1, 2), {}, "'transform' must be 4 rows of 4 numbers"),
        (("transform", 0, 0), [], "'transform' must be 4 rows of 4 numbers"),
        (("transform", 3, 3), "1", "'transform' must be 4 rows of 4 numbers"),
        (("transform", 0, 1), True, "'transform' must be 4 rows of 4 numbers"),
        (("transform", 2), [1.0, 2.0, 3.0], "'transform' must be 4 rows of 4 numbers"),
        (("transform",), [[1.0] * 4] * 3, "'transform' must be 4 rows of 4 numbers"),
        (("trainable",), ["vertices", 5], "'trainable' must be a list of strings"),
        (("name",), None, "'name' must be a string"),
        (("prompt",), 5, "'prompt' must be a string or null"),
        (("level",), True, "'level' must be an integer or null"),
        (("level",), 1.0, "'level' must be an integer"),
    ],
)
def test_a_field_of_the_wrong_json_type_is_a_protocol_error(path, value, pattern):
    fields, arrays = start_fields()
    target = fields["objects"][1]
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(ProtocolError, match=f"object 1: {pattern}"):
        decode_start(wire("start", fields, arrays))


def test_a_matrix_element_too_large_for_a_double_is_a_protocol_error():
    """A 400-digit integer raised OverflowError from numpy; now the reader refuses it."""
    fields, arrays = start_fields()
    fields["objects"][0]["transform"][0][0] = "HUGE"
    frame = encode("start", fields, arrays).replace(b'"HUGE"', b"9" * 400)
    header_len = struct.unpack("<I", frame[:4])[0] + 400 - 6
    frame = struct.pack("<I", header_len) + frame[4:]
    with pytest.raises(ProtocolError, match="integer of 400 digits"):
        decode_start(read_message(io.BytesIO(frame)))


@pytest.mark.parametrize(
    "streaming",
    [{"every": "x"}, {"every": 0}, {"maps_res": None}, {"every": True}, {"maps_every": []}],
)
def test_bad_streaming_is_a_protocol_error(streaming):
    fields, arrays = start_fields()
    fields["streaming"].update(streaming)
    with pytest.raises(ProtocolError, match="bad 'streaming'"):
        decode_start(wire("start", fields, arrays))


#: The JSON values the fuzzer substitutes too (tests/test_protocol_fuzz.py).
OTHER_TYPES = [None, True, -1, 2**70, 1e308, "x", [], {}, [[[]]]]
TOP_LEVEL = {
    "prompt": str,
    "preset": str,
    "config": dict,
    "streaming": dict,
    "objects": list,
    "images": list,
    "negatives": list,
}


@pytest.mark.parametrize(
    ("key", "value"),
    [(k, v) for k, kind in TOP_LEVEL.items() for v in OTHER_TYPES if not isinstance(v, kind)],
)
def test_every_top_level_field_refuses_other_json_types(key, value):
    fields, arrays = start_fields()
    fields[key] = value
    with pytest.raises(ProtocolError, match=f"'{key}' must be"):
        decode_start(wire("start", fields, arrays))


def test_unknown_object_fields_are_ignored_known_ones_checked():
    """``color: 5`` (finding 3): the wire has no colour; an unknown field is ignored (a newer
    Blender side may send more), a known one of the wrong type is refused."""
    fields, arrays = start_fields()
    fields["objects"][0]["color"] = 5
    fields["objects"][0]["prompt"] = "a red one"
    fields["streaming"]["colour"] = 1
    fields["streaming"]["every"] = 4
    fields["tempo"] = "fast"
    request = decode_start(wire("start", fields, arrays))
    assert request.objects[0].prompt == "a red one" and request.streaming.every == 4
    assert not hasattr(request.objects[0], "color")


def test_an_object_its_own_checks_refuse_is_a_value_error_naming_it():
    """The one documented exception to ProtocolError: SceneObject's own, naming the object."""
    fields, arrays = start_fields()
    fields["objects"][1]["trainable"] = ["colour"]
    with pytest.raises(ValueError, match=r"^object 'B': unknown trainable parts") as info:
        decode_start(wire("start", fields, arrays))
    assert not isinstance(info.value, ProtocolError)
    fields, arrays = start_fields()
    arrays["0.vertices"] = TETRA_VERTICES * np.array([1.0, np.nan, 1.0])
    with pytest.raises(ValueError, match=r"^object 'A': vertex 0 has a non-finite"):
        decode_start(wire("start", fields, arrays))


# --------------------------------------------------------------------------------------------
# start: reference images and negatives (issue 17)


def picture(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((h, w, 3)).astype(np.float32)


def targets_request() -> StartRequest:
    """Images and negatives on the scene and on object A, none on B."""
    a = tetra(
        "A",
        images=[Target(image=picture(3, 5, 1), weight=0.5, label="a.png")],
        negatives=[Target(text="blurry", weight=2.0), Target(image=picture(2, 2, 2))],
    )
    return StartRequest(
        "",
        [a, tetra("B", trainable=())],
        images=[Target(image=picture(4, 1, 3), label="scene.png"), Target(image=picture(1, 1, 4))],
        negatives=[Target(text="red")],
    )


def test_images_and_negatives_arrive_as_sent_in_one_pixels_array():
    sent = targets_request()
    fields, arrays = encode_start(sent)
    assert [name for name in arrays if "pixels" in name] == ["pixels"]
    assert arrays["pixels"].shape == (15 + 4 + 1 + 4, 3)
    got = decode_start(wire("start", fields, arrays))
    pairs = [(sent.images, got.images), (sent.negatives, got.negatives)]
    for before, after in zip(sent.objects, got.objects, strict=True):
        pairs += [(before.images, after.images), (before.negatives, after.negatives)]
    for before, after in pairs:
        assert len(before) == len(after)
        for b, a in zip(before, after, strict=True):
            assert (a.text, a.weight, a.label) == (b.text, b.weight, b.label)
            assert (a.image is None) == (b.image is None)
            if b.image is not None:
                assert a.image.dtype == np.float32 and np.array_equal(a.image, b.image)
    assert got.objects[1].images == [] and got.objects[1].negatives == []


def object_target(fields: dict) -> dict:
    return fields["objects"][0]["images"][0]


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (lambda f, a: f.pop("images"), "start message lacks 'images'"),
        (lambda f, a: f["objects"][0].pop("negatives"), "object 0 lacks 'negatives'"),
        (lambda f, a: object_target(f).update(size=[3]), "'size' must be null or"),
        (lambda f, a: object_target(f).update(size=[0, 5]), "'size' must be null or"),
        (lambda f, a: object_target(f).update(size=[3, MAX_IMAGE_SIDE + 1]), "'size' must be"),
        (lambda f, a: object_target(f).update(size=[3.0, 5]), "'size' must be null or"),
        (lambda f, a: object_target(f).update(size=None), "give a text or an image's size"),
        (lambda f, a: object_target(f).update(text="x"), "give a text or an image's size"),
        (lambda f, a: object_target(f).update(weight="1"), "'weight' must be a number"),
        (lambda f, a: object_target(f).update(weight=True), "'weight' must be a number"),
        (lambda f, a: object_target(f).pop("label"), "lacks 'label'"),
        (lambda f, a: f["negatives"].append(7), "negatives 1 must be a JSON object"),
        (lambda f, a: f.update(images=[f["negatives"][0]] * (MAX_TARGETS + 1)), "more than 16"),
        (lambda f, a: a.update(pixels=a["pixels"][:-1]), "'pixels' has shape"),
        (lambda f, a: a.update(pixels=a["pixels"].astype(np.float64)), "'pixels' is float64"),
        (lambda f, a: a.pop("pixels"), "lacks the array 'pixels'"),
        (lambda f, a: a["pixels"].__setitem__((0, 0), np.nan), "'pixels' holds NaN"),
    ],
)
def test_a_malformed_target_is_a_protocol_error_before_any_image_is_made(change, pattern):
    fields, arrays = encode_start(targets_request())
    change(fields, arrays)
    with pytest.raises(ProtocolError, match=pattern):
        decode_start(wire("start", fields, arrays))


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (lambda f, a: f["negatives"][0].update(text=" "), "the scene: target: the text is empty"),
        (
            lambda f, a: f["images"][0].update(weight=-1),
            "the scene: target 'scene.png': the weight",
        ),
        (lambda f, a: a["pixels"].__setitem__((0, 0), -0.5), "the scene: image 'scene.png'"),
    ],
)
def test_a_bad_target_of_the_scene_is_a_protocol_error(change, pattern):
    """Blender checks its targets before sending them: one the worker's checks refuse is a
    broken message (only objects have their own ValueError, naming them)."""
    fields, arrays = encode_start(targets_request())
    arrays = {**arrays, "pixels": arrays["pixels"].copy()}
    change(fields, arrays)
    with pytest.raises(ProtocolError, match=f"start message: {pattern}"):
        decode_start(wire("start", fields, arrays))


def test_pixels_without_an_image_target_are_refused():
    fields, arrays = start_fields()
    arrays["pixels"] = np.zeros((4, 3), np.float32)
    with pytest.raises(ProtocolError, match="no target is an image"):
        decode_start(wire("start", fields, arrays))


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (
            lambda f, a: object_target(f).update(weight=0),
            r"^object 'A': target 'a.png': the weight",
        ),
        (lambda f, a: object_target(f).update(weight=-2.5), "the weight must be a finite number"),
        # Rows 0-4 are the scene's images (4x1, 1x1), then object A's 3x5 one.
        (lambda f, a: a["pixels"].__setitem__((5, 1), 1.5), r"^object 'A': image 'a.png' must"),
    ],
)
def test_a_target_its_own_checks_refuse_is_a_value_error_naming_where(change, pattern):
    fields, arrays = encode_start(targets_request())
    arrays = {**arrays, "pixels": arrays["pixels"].copy()}
    change(fields, arrays)
    with pytest.raises(ValueError, match=pattern) as info:
        decode_start(wire("start", fields, arrays))
    assert not isinstance(info.value, ProtocolError)


# --------------------------------------------------------------------------------------------
# topology (finding 5)


def topology_mesh(n_vertices: int = 4) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    uvs = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    return n_vertices, TETRA_FACES, uvs, np.zeros_like(TETRA_FACES)


def test_topology_carries_each_objects_vertex_count_loose_vertices_included():
    """Loose vertices (finding 1's cause): the count, not ``faces.max() + 1``, sizes the mesh."""
    message = wire("topology", *encode_topology({1: topology_mesh(6), 0: topology_mesh(4)}))
    assert message.fields["vertex_counts"] == [6, 4]
    topology = decode_topology(message, 2)
    assert list(topology) == [1, 0]
    n_vertices, faces, uvs, uv_faces = topology[1]
    assert n_vertices == 6 and faces.max() + 1 == 4
    np.testing.assert_array_equal(faces, TETRA_FACES)
    assert uvs.shape == (3, 2) and uv_faces.shape == (4, 3)


@pytest.mark.parametrize("index", [2**31 - 1, 4, -1])
def test_a_face_index_past_the_vertex_count_is_refused(index):
    """Finding 5: a face index 2**31 - 1 made Blender allocate 24 GiB for the mesh."""
    fields, arrays = encode_topology({0: topology_mesh(4)})
    arrays["0.faces"] = arrays["0.faces"].copy()
    arrays["0.faces"][2, 1] = index
    with pytest.raises(ProtocolError, match=r"vertex indices out of range 0\.\.3"):
        decode_topology(wire("topology", fields, arrays), 1)


@pytest.mark.parametrize(
    ("counts", "pattern"),
    [
        ([MAX_RESULT_VERTICES + 1], "not an integer in 0"),
        ([2**31 - 1], "not an integer in 0"),
        ([-1], "not an integer in 0"),
        ([4.0], "not an integer in 0"),
        ([True], "not an integer in 0"),
        ([4, 4], "one count per object"),
        ([], "one count per object"),
        (None, "one count per object"),
        ("4", "one count per object"),
    ],
)
def test_vertex_counts_are_bounded_before_any_array_is_looked_at(counts, pattern):
    fields, _ = encode_topology({0: topology_mesh(4)})
    fields["vertex_counts"] = counts
    # No arrays at all: the count is refused first, so nothing sized by it is ever touched.
    with pytest.raises(ProtocolError, match=pattern):
        decode_topology(wire("topology", fields), 1)


def test_topology_refuses_repeated_objects_and_bad_uvs():
    fields, arrays = encode_topology({0: topology_mesh(4)})
    fields = {"objects": [0, 0], "vertex_counts": [4, 4]}
    with pytest.raises(ProtocolError, match="lists an object twice"):
        decode_topology(wire("topology", fields, arrays), 1)
    fields, arrays = encode_topology({0: topology_mesh(4)})
    arrays["0.uvs"] = np.array([[0, 0], [np.inf, 0], [0, 1]], np.float32)
    with pytest.raises(ProtocolError, match=r"'0\.uvs' holds NaN or infinite values"):
        decode_topology(wire("topology", fields, arrays), 1)
    fields, arrays = encode_topology({0: topology_mesh(4)})
    arrays["0.uv_faces"] = np.full((4, 3), 3, np.int32)
    with pytest.raises(ProtocolError, match="UV indices out of range"):
        decode_topology(wire("topology", fields, arrays), 1)


# --------------------------------------------------------------------------------------------
# update and done (findings 5 and 7)


def update(**pixels: np.ndarray) -> tuple[dict, dict]:
    """An update of object 0; ``pixels`` replace its maps as they are (encode_update would
    convert them to float32)."""
    vertices = TETRA_VERTICES.astype(np.float32)
    maps = np.full((2, 3, 4), 0.5, np.float32)
    fields, arrays = encode_update(7, [ObjectUpdate(0, vertices, maps, maps)])
    arrays.update({f"0.{k}": v for k, v in pixels.items()})
    return fields, arrays


def test_a_good_update_decodes():
    states = decode_update(wire("update", *update()), 1)
    assert [s.index for s in states] == [0]
    assert states[0].albedo.shape == (2, 3, 4) and states[0].vertices.dtype == np.float32


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["vertices", "albedo", "normal"])
def test_non_finite_values_never_reach_a_mesh_or_an_image(bad, where):
    """Finding 7: NaN vertices in an update were written into the Blender mesh."""
    fields, arrays = update()
    array = arrays[f"0.{where}"].copy()
    array.reshape(-1)[-1] = bad
    arrays[f"0.{where}"] = array
    with pytest.raises(ProtocolError, match=f"'0.{where}' holds NaN or infinite values"):
        decode_update(wire("update", fields, arrays), 1)


@pytest.mark.parametrize(
    ("pixels", "pattern"),
    [
        (np.zeros((2, 3, 4), np.float64), "is float64, expected float32"),
        (np.zeros((2, 3, 4), np.uint8), "is uint8, expected float32"),
        (np.zeros((2, 3, 3), np.float32), "expected \\?x\\?x4"),
        (np.zeros((6, 4), np.float32), "expected \\?x\\?x4"),
        (np.zeros((0, 3, 4), np.float32), "is 0x3, sides must be in 1"),
        (np.zeros((MAX_MAP_SIDE + 1, 1, 4), np.float32), f"sides must be in 1..{MAX_MAP_SIDE}"),
    ],
)
def test_map_pixels_must_be_float32_rgba_of_bounded_size(pixels, pattern):
    fields, arrays = update(albedo=pixels)
    with pytest.raises(ProtocolError, match=pattern):
        decode_update(wire("update", fields, arrays), 1)


@pytest.mark.parametrize("value", [None, "aaa", [1], -1, 2**31, 1.5, True])
def test_update_iteration_must_be_a_bounded_count(value):
    fields, arrays = update()
    fields["iteration"] = value
    with pytest.raises(ProtocolError, match="'iteration' must be an integer in 0"):
        decode_update(wire("update", fields, arrays), 1)


def done_fields(**changes) -> tuple[dict, dict]:
    fields, arrays = update()
    fields.update(stopped=False, iterations=7)
    fields.update(changes)
    return fields, arrays


def test_decode_done_reports_how_the_run_ended():
    report = decode_done(wire("done", *done_fields(stopped=True, iterations=9)), 1)
    assert isinstance(report, DoneReport)
    assert (report.iteration, report.iterations, report.stopped) == (7, 9, True)
    assert [s.index for s in report.objects] == [0]


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        ({"iterations": None}, "'iterations' must be an integer"),
        ({"iterations": "aaa"}, "'iterations' must be an integer"),
        ({"iterations": [1]}, "'iterations' must be an integer"),
        ({"iterations": MAX_ITERATIONS + 1}, "'iterations' must be an integer"),
        ({"iteration": [1]}, "'iteration' must be an integer"),
        ({"stopped": 1}, "'stopped' must be true or false"),
        ({"stopped": "no"}, "'stopped' must be true or false"),
        ({"stopped": None}, "'stopped' must be true or false"),
    ],
)
def test_done_fields_of_the_wrong_type_are_protocol_errors(changes, pattern):
    """Finding 5: ``int()`` on these raised out of ``Session.pump``."""
    with pytest.raises(ProtocolError, match=pattern):
        decode_done(wire("done", *done_fields(**changes)), 1)


def test_done_without_stopped_is_refused():
    fields, arrays = done_fields()
    del fields["stopped"]
    with pytest.raises(ProtocolError, match="lacks 'stopped'"):
        decode_done(wire("done", fields, arrays), 1)


# --------------------------------------------------------------------------------------------
# progress, error, log (finding 5)


def progress_fields(**changes) -> dict:
    fields = {
        "iteration": 20,
        "iterations": 300,
        "loss": 0.75,
        "parts": {"clip": 0.5, "prior": None},
        "elapsed_s": 3,
        "eta_s": None,
    }
    fields.update(changes)
    return fields


def test_decode_progress_gives_numbers_as_floats_and_nulls_as_none():
    report = decode_progress(wire("progress", progress_fields()))
    assert report == ProgressReport(20, 300, 0.75, {"clip": 0.5, "prior": None}, 3.0, None)
    assert isinstance(report.elapsed_s, float)


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        ({"iteration": None}, "'iteration' must be an integer"),
        ({"iteration": "aaa"}, "'iteration' must be an integer"),
        ({"iteration": [1]}, "'iteration' must be an integer"),
        ({"iteration": -1}, "'iteration' must be an integer"),
        ({"iteration": 2**31}, "'iteration' must be an integer"),
        ({"iterations": 1.0}, "'iterations' must be an integer"),
        ({"loss": "0.5"}, "'loss' must be a number or null"),
        ({"loss": True}, "'loss' must be a number or null"),
        ({"eta_s": [1]}, "'eta_s' must be a number or null"),
        ({"elapsed_s": {}}, "'elapsed_s' must be a number or null"),
        ({"parts": []}, "'parts' must be an object"),
        ({"parts": {"clip": "x"}}, "part 'clip' must be a number or null"),
    ],
)
def test_progress_fields_of_the_wrong_type_are_protocol_errors(changes, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        decode_progress(wire("progress", progress_fields(**changes)))


def test_progress_refuses_non_finite_numbers_of_an_in_process_message():
    """The wire cannot carry NaN (the reader refuses it); a message built in-process can."""
    with pytest.raises(ProtocolError, match="'loss' must be a number or null"):
        decode_progress(Message("progress", progress_fields(loss=float("nan"))))
    with pytest.raises(ProtocolError, match="'eta_s' must be a number or null"):
        decode_progress(Message("progress", progress_fields(eta_s=10**400)))


def test_decode_error_and_log():
    report = decode_error(wire("error", {"kind": "input", "message": "bad", "traceback": None}))
    assert report == ErrorReport("input", "bad", None)
    assert decode_log(wire("log", {"level": "INFO", "message": "hi"})) == LogRecord("INFO", "hi")
    for fields, pattern in [
        ({"kind": [], "message": "bad", "traceback": None}, "'kind' must be a kind's name"),
        ({"kind": "input", "message": 5, "traceback": None}, "'message' must be a string"),
        ({"kind": "input", "message": "bad", "traceback": 1}, "'traceback' must be a string"),
    ]:
        with pytest.raises(ProtocolError, match=pattern):
            decode_error(wire("error", fields))
    with pytest.raises(ProtocolError, match="'level' must be a level's name"):
        decode_log(wire("log", {"level": None, "message": "hi"}))


# --------------------------------------------------------------------------------------------
# heartbeat


def test_a_heartbeat_carries_the_progress_mark():
    mark = Mark(OPTIMIZING, 12)
    assert decode_heartbeat(wire("heartbeat", encode_heartbeat(mark))) == mark
    edge = Mark("p" * MAX_PHASE_CHARS, MAX_COUNT)  # the bounds themselves pass
    assert decode_heartbeat(wire("heartbeat", encode_heartbeat(edge))) == edge
    # A field a newer sender adds is ignored.
    assert decode_heartbeat(wire("heartbeat", {"phase": "x", "count": 0, "more": 1})).phase == "x"


@pytest.mark.parametrize(
    ("fields", "pattern"),
    [
        ({}, "heartbeat message lacks 'phase'"),
        ({"phase": "optimizing"}, "heartbeat message lacks 'count'"),
        ({"phase": None, "count": 1}, "'phase' must be a printable string of 1 to 64"),
        ({"phase": 5, "count": 1}, "'phase' must be a printable string"),
        ({"phase": "", "count": 1}, "'phase' must be a printable string"),
        ({"phase": "p" * (MAX_PHASE_CHARS + 1), "count": 1}, "'phase' must be a printable"),
        ({"phase": "two\nlines", "count": 1}, "'phase' must be a printable string"),
        ({"phase": "x", "count": -1}, f"'count' must be an integer in 0..{MAX_COUNT}"),
        ({"phase": "x", "count": MAX_COUNT + 1}, "'count' must be an integer"),
        ({"phase": "x", "count": 1.0}, "'count' must be an integer"),
        ({"phase": "x", "count": True}, "'count' must be an integer"),
        ({"phase": "x", "count": "1"}, "'count' must be an integer"),
        ({"phase": "x", "count": None}, "'count' must be an integer"),
    ],
)
def test_a_malformed_heartbeat_is_a_protocol_error(fields, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        decode_heartbeat(wire("heartbeat", fields))
