"""Tests of the Blender <-> worker framing (clipmesh.protocol)."""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from clipmesh import protocol
from clipmesh.protocol import (
    ARRAY_DTYPES,
    BLENDER_TO_WORKER,
    MAX_ARRAY_BYTES,
    MAX_FRAME_BYTES,
    MAX_JSON_DEPTH,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    WORKER_TO_BLENDER,
    MessageReader,
    ProtocolError,
    encode,
    iter_messages,
    read_message,
    write_message,
)

REPO = Path(__file__).resolve().parents[1]


def sample_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    """Several arrays of every whitelisted dtype, including 0-d, empty and non-contiguous."""
    rng = np.random.default_rng(seed)
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in ARRAY_DTYPES.items():
        native = dtype.newbyteorder("=")
        if native.kind == "f":
            big = rng.standard_normal((3, 4, 5)).astype(native)
        else:
            info = np.iinfo(native)
            big = rng.integers(info.min, info.max, size=(3, 4, 5), endpoint=True, dtype=native)
        arrays[f"{name}_3d"] = big
        arrays[f"{name}_0d"] = np.array(big.flat[7], dtype=native)
        arrays[f"{name}_empty"] = np.zeros((0, 3), dtype=native)
        arrays[f"{name}_strided"] = big[:, ::2, 1]  # not contiguous
    return arrays


def fields_for(message_type: str) -> dict:
    return {
        "iteration": 12,
        "losses": {"clip": 0.25, "prior": -1.5},
        "text": "héllo \u2603",
        "flags": [True, False, None],
        "kind": message_type,
    }


def assert_same(got: protocol.Message, message_type: str, fields: dict, arrays: dict) -> None:
    assert got.type == message_type
    assert got.fields == fields
    assert list(got.arrays) == list(arrays)
    for name, expected in arrays.items():
        actual = got.arrays[name]
        assert actual.dtype == expected.dtype.newbyteorder("="), name
        assert actual.dtype.isnative, name
        assert actual.shape == expected.shape, name
        assert actual.flags.c_contiguous and actual.flags.writeable, name
        np.testing.assert_array_equal(actual, expected, err_msg=name)


# --- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("message_type", sorted(MESSAGE_TYPES))
def test_round_trip_bytesio(message_type):
    arrays = sample_arrays()
    fields = fields_for(message_type)
    stream = io.BytesIO()
    write_message(stream, message_type, fields, arrays)
    stream.seek(0)
    got = read_message(stream)
    assert_same(got, message_type, fields, arrays)
    assert read_message(stream) is None


def test_round_trip_without_arrays_or_fields():
    frame = encode("stop", {})
    got = read_message(io.BytesIO(frame))
    assert got == protocol.Message("stop", {}, {})


def test_wire_format_exactly():
    frame = encode("log", {"line": "hi"}, {"a": np.array([1, 2], dtype=">i4")})
    (header_len,) = struct.unpack("<I", frame[:4])
    header = json.loads(frame[4 : 4 + header_len].decode("utf-8"))
    assert header == {
        "v": PROTOCOL_VERSION,
        "type": "log",
        "line": "hi",
        "arrays": [{"name": "a", "dtype": "int32", "shape": [2], "nbytes": 8}],
    }
    assert frame[4 + header_len :] == b"\x01\x00\x00\x00\x02\x00\x00\x00"


def test_arrays_are_independent_and_writable():
    frame = encode("update", {}, {"a": np.arange(4.0), "b": np.arange(4.0)})
    got = read_message(io.BytesIO(frame))
    got.arrays["a"][0] = 99.0
    assert got.arrays["b"][0] == 0.0
    assert not np.shares_memory(got.arrays["a"], got.arrays["b"])


def test_big_endian_input_arrives_as_native_values():
    values = np.array([[1.5, -2.25], [3.0, 1e30]])
    arrays = {
        "f64": values.astype(">f8"),
        "f32": values.astype(">f4"),
        "f16": np.array([1.5, -2.0], dtype=">f2"),
        "i64": np.array([1, -2, 2**40], dtype=">i8"),
        "i32": np.array([1, -2, 2**30], dtype=">i4"),
    }
    got = read_message(io.BytesIO(encode("update", {}, arrays)))
    np.testing.assert_array_equal(got.arrays["f64"], values)
    np.testing.assert_array_equal(got.arrays["f32"], values.astype(np.float32))
    np.testing.assert_array_equal(got.arrays["f16"], [1.5, -2.0])
    np.testing.assert_array_equal(got.arrays["i64"], [1, -2, 2**40])
    np.testing.assert_array_equal(got.arrays["i32"], [1, -2, 2**30])
    for array in got.arrays.values():
        assert array.dtype.isnative


def test_several_frames_then_clean_eof():
    stream = io.BytesIO()
    sent = []
    for i, message_type in enumerate(sorted(MESSAGE_TYPES)):
        arrays = {"x": np.full((i, 2), i, dtype=np.int32)}
        write_message(stream, message_type, {"i": i}, arrays)
        sent.append((message_type, {"i": i}, arrays))
    stream.seek(0)
    for message_type, fields, arrays in sent:
        assert_same(read_message(stream), message_type, fields, arrays)
    assert read_message(stream) is None
    assert read_message(stream) is None  # EOF stays EOF

    stream.seek(0)
    got = list(iter_messages(stream))
    assert [m.type for m in got] == [s[0] for s in sent]


def test_round_trip_through_os_pipe_with_short_reads():
    """A writer thread feeds the pipe a few bytes at a time, so reads come back partial."""
    messages = [
        (t, fields_for(t), sample_arrays(seed)) for seed, t in enumerate(sorted(MESSAGE_TYPES))
    ]
    data = b"".join(encode(t, f, a) for t, f, a in messages)
    read_fd, write_fd = os.pipe()
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            with open(write_fd, "wb", buffering=0) as out:
                for start in range(0, len(data), 7):
                    out.write(data[start : start + 7])
        except BaseException as exc:  # surfaced in the main thread
            errors.append(exc)

    thread = threading.Thread(target=writer)
    thread.start()
    # Unbuffered: every read(n) on the raw pipe returns what is there, often less than n.
    with open(read_fd, "rb", buffering=0) as stream:
        reader = MessageReader(stream)
        got = list(reader)
    thread.join()
    assert not errors
    assert reader.closed
    assert len(got) == len(messages)
    for message, (t, f, a) in zip(got, messages, strict=True):
        assert_same(message, t, f, a)


def test_write_message_to_real_pipe_buffered():
    read_fd, write_fd = os.pipe()
    arrays = {"pos": np.arange(3000, dtype=np.float32).reshape(1000, 3)}

    def writer() -> None:
        with open(write_fd, "wb") as out:
            for i in range(3):
                write_message(out, "update", {"i": i}, arrays)

    thread = threading.Thread(target=writer)
    thread.start()
    with open(read_fd, "rb") as stream:
        got = list(iter_messages(stream))
    thread.join()
    assert [m.fields["i"] for m in got] == [0, 1, 2]
    np.testing.assert_array_equal(got[2].arrays["pos"], arrays["pos"])


# --- truncation ------------------------------------------------------------------------------


def test_truncated_at_every_byte_offset():
    arrays = {
        "a": np.arange(6, dtype=np.int32).reshape(2, 3),
        "z": np.array(2.5, dtype=np.float16),
        "e": np.zeros((0,), dtype=np.uint8),
        "b": np.arange(3, dtype=np.float64),
    }
    frame = encode("update", {"i": 1}, arrays)
    header_len = struct.unpack("<I", frame[:4])[0]
    assert read_message(io.BytesIO(b"")) is None
    for n in range(1, len(frame)):
        stream = io.BytesIO(frame[:n])
        with pytest.raises(ProtocolError) as info:
            read_message(stream)
        message = str(info.value)
        if n < 4:
            assert f"truncated header length: expected 4 bytes, got {n}" in message
        elif n < 4 + header_len:
            assert f"truncated header: expected {header_len} bytes, got {n - 4}" in message
        else:
            assert "truncated data of array" in message and "expected" in message
        # The same cut after a complete frame: the first message is whole, the second refused.
        stream = io.BytesIO(frame + frame[:n])
        assert read_message(stream).type == "update"
        with pytest.raises(ProtocolError):
            read_message(stream)


def test_truncated_array_message_counts_bytes():
    frame = encode("update", {}, {"a": np.zeros(10, dtype=np.float32)})
    with pytest.raises(ProtocolError, match=r"array 'a'.*expected 40 bytes, got 13"):
        read_message(io.BytesIO(frame[:-27]))


# --- malformed headers -----------------------------------------------------------------------


def raw_frame(header, payload: bytes = b"") -> bytes:
    body = header if isinstance(header, bytes) else json.dumps(header).encode("utf-8")
    return struct.pack("<I", len(body)) + body + payload


def good_header(**overrides) -> dict:
    header = {
        "v": PROTOCOL_VERSION,
        "type": "update",
        "arrays": [{"name": "a", "dtype": "float32", "shape": [2, 3], "nbytes": 24}],
    }
    header.update(overrides)
    return header


def entry(**overrides) -> dict:
    item = {"name": "a", "dtype": "float32", "shape": [2, 3], "nbytes": 24}
    item.update(overrides)
    return item


def test_good_header_helper_is_accepted():
    got = read_message(io.BytesIO(raw_frame(good_header(), bytes(24))))
    assert got.arrays["a"].shape == (2, 3)


@pytest.mark.parametrize(
    ("frame", "pattern"),
    [
        (raw_frame(b"\xff\xfe{}"), "not valid UTF-8"),
        (raw_frame(b'{"v": 3, "type": '), "not valid JSON"),
        (raw_frame(b""), "not valid JSON"),
        (raw_frame(b'{"v": 3, "type": "log", "x": NaN, "arrays": []}'), "strict JSON"),
        (raw_frame(b"[" * 100000 + b"]" * 100000), "JSON"),
        (raw_frame([1, 2]), "must be a JSON object"),
        (raw_frame({"type": "log", "arrays": []}), "no protocol version"),
        (raw_frame(good_header(v=2)), "protocol version 2, this side speaks 3: update the ext"),
        (raw_frame(good_header(v="3")), "version must be an integer"),
        (raw_frame(good_header(v=True)), "version must be an integer"),
        (raw_frame(good_header(type="explode")), "unknown message type 'explode'"),
        (raw_frame(good_header(type=None)), "no message type"),
        (raw_frame({"v": 3, "type": "log"}), "'arrays' must be a list"),
        (raw_frame(good_header(arrays=[entry(dtype="bool")])), "dtype 'bool'"),
        (raw_frame(good_header(arrays=[entry(dtype="object")])), "dtype 'object'"),
        (raw_frame(good_header(arrays=[entry(dtype=">f4")])), "dtype '>f4'"),
        (raw_frame(good_header(arrays=[entry(nbytes=23)])), "declares nbytes 23"),
        (raw_frame(good_header(arrays=[entry(nbytes=-1)])), "non-negative"),
        (raw_frame(good_header(arrays=[entry(shape=[-2, -3])])), "negative dimension"),
        (raw_frame(good_header(arrays=[entry(shape=[2.0, 3])])), "list of integers"),
        (raw_frame(good_header(arrays=[entry(shape=[1] * 40, nbytes=4)])), "dimensions"),
        (raw_frame(good_header(arrays=[entry(), entry()])), "duplicate array name 'a'"),
        (raw_frame(good_header(arrays=[entry(name="")])), "no name"),
        (raw_frame(good_header(arrays=[{"name": "a"}])), "exactly the keys"),
        (raw_frame(good_header(arrays=["a"])), "exactly the keys"),
    ],
)
def test_malformed_header_raises(frame, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        read_message(io.BytesIO(frame + bytes(48)))


def test_protocol_error_is_value_error():
    assert issubclass(ProtocolError, ValueError)


def test_reader_narrows_types():
    frame = encode("start", {})
    with pytest.raises(ProtocolError, match="unknown message type 'start'"):
        read_message(io.BytesIO(frame), types=protocol.WORKER_TO_BLENDER)


class RecordingStream:
    """A read()-only stream that records every byte count requested of it."""

    def __init__(self, data: bytes) -> None:
        self._inner = io.BytesIO(data)
        self.requested: list[int] = []

    def read(self, n: int = -1) -> bytes:
        self.requested.append(n)
        return self._inner.read(n)


def test_oversized_header_refused_before_reading_it():
    # Just over the default 1 MiB: a regression would allocate little, but still fail here.
    stream = RecordingStream(struct.pack("<I", 2**20 + 1) + b"{" * 100)
    with pytest.raises(ProtocolError, match=r"header is 1048577 bytes, over the limit of 1048576"):
        read_message(stream)
    assert sum(stream.requested) == 4

    header = json.dumps(good_header()).encode()
    stream = RecordingStream(raw_frame(header, bytes(24)))
    with pytest.raises(ProtocolError, match="over the limit of 10 bytes"):
        read_message(stream, max_header=10)
    assert sum(stream.requested) == 4


def test_oversized_array_refused_before_reading_payload():
    huge = entry(shape=[2**28 + 1], nbytes=2**30 + 4)  # one float32 over the default 1 GiB
    header = json.dumps(good_header(arrays=[huge])).encode()
    stream = RecordingStream(raw_frame(header, bytes(1000)))
    with pytest.raises(ProtocolError, match=r"array 'a' is 1073741828 bytes, over the limit"):
        read_message(stream)
    assert sum(stream.requested) == 4 + len(header)

    # A per-reader limit; an earlier valid array is not read either: all checks come first.
    small = entry(name="ok", shape=[2], nbytes=8)
    header = json.dumps(good_header(arrays=[small, entry(name="big")])).encode()
    stream = RecordingStream(raw_frame(header, bytes(32)))
    with pytest.raises(ProtocolError, match="array 'big' is 24 bytes, over the limit of 23"):
        read_message(stream, max_array=23)
    assert sum(stream.requested) == 4 + len(header)


def test_too_many_arrays_refused():
    entries = [entry(name=f"a{i}", shape=[0], nbytes=0) for i in range(65)]
    with pytest.raises(ProtocolError, match="65 arrays in one frame, over the limit of 64"):
        read_message(io.BytesIO(raw_frame(good_header(arrays=entries))))
    assert read_message(io.BytesIO(raw_frame(good_header(arrays=entries[:64])))) is not None


# --- hostile headers (issue 15) ------------------------------------------------------------


def header_text(**fields) -> bytes:
    """A good header with ``fields`` spliced in as raw JSON text (values json cannot write)."""
    header = good_header(arrays=[])
    text = json.dumps(header)[:-1]
    return (text + "".join(f', "{k}": {v}' for k, v in fields.items()) + "}").encode()


@pytest.mark.parametrize(
    ("header", "pattern"),
    [
        # Python's json raises a bare ValueError past 4300 digits (finding 3)...
        (header_text(seed="9" * 5000), "integer of 5000 digits, over the limit of 40"),
        # ...and converts anything shorter in quadratic time: the limit comes before int().
        (header_text(seed="-" + "9" * 4000), "integer of 4001 digits"),
        (header_text(v="1" + "0" * 60), "integer of 61 digits"),
        (header_text(loss="1e999"), "out of a double's range"),
        (header_text(loss="-1e400"), "out of a double's range"),
        (header_text(x="[" * 40 + "]" * 40), f"nests deeper than {MAX_JSON_DEPTH} levels"),
        (header_text(x='{"a": ' * 40 + "1" + "}" * 40), "nests deeper"),
        (header_text(name='"\\ud800"'), "not valid Unicode"),
        (header_text(**{"\\udfff": "1"}), "not valid Unicode"),
    ],
    ids=["5000-digits", "4000-digits", "long-version", "inf", "-inf", "deep-list", "deep-dict",
         "surrogate", "surrogate-key"],
)  # fmt: skip
def test_hostile_json_is_a_protocol_error(header, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        read_message(io.BytesIO(raw_frame(header)))


def test_json_within_the_limits_is_accepted():
    header = header_text(seed="-" + "9" * 39, loss="1e308", x="[" * 30 + "]" * 30)
    got = read_message(io.BytesIO(raw_frame(header)))
    assert got.fields["seed"] == -int("9" * 39) and got.fields["loss"] == 1e308


@pytest.mark.parametrize(
    "shape",
    [[2**63, 0], [0, 2**63], [2**40, 2**40, 0], [2**31, 0, 2**31], [MAX_ARRAY_BYTES, 0]],
)
def test_an_empty_array_with_a_shape_numpy_cannot_build_is_refused(shape):
    """Finding 3: ``[2**63, 0]`` has 0 bytes, so the byte limits pass it, and numpy's reshape
    then raised a bare ValueError (or OverflowError)."""
    frame = raw_frame(good_header(arrays=[entry(shape=shape, nbytes=0)]))
    with pytest.raises(ProtocolError, match="empty, but its other dimensions are over"):
        read_message(io.BytesIO(frame))


def test_empty_arrays_with_sane_shapes_still_arrive():
    arrays = {"faces": np.zeros((0, 3), np.int32), "big": np.zeros((0, 2**20), np.uint8)}
    got = read_message(io.BytesIO(encode("update", {}, arrays)))
    assert got.arrays["faces"].shape == (0, 3) and got.arrays["big"].shape == (0, 2**20)


def test_the_arrays_of_a_frame_are_bounded_together_before_any_is_read():
    """Finding 7: 64 arrays of 1 GiB each passed every per-array check."""
    gib = [entry(name=f"a{i}", shape=[2**28], nbytes=2**30) for i in range(64)]
    header = json.dumps(good_header(arrays=gib)).encode()
    stream = RecordingStream(raw_frame(header, bytes(1000)))
    with pytest.raises(ProtocolError, match=r"68719476736 bytes together, over the limit"):
        read_message(stream)
    assert sum(stream.requested) == 4 + len(header)
    # The total is a limit of its own, below the per-array limit times the array count.
    assert MAX_FRAME_BYTES < protocol.MAX_ARRAYS * MAX_ARRAY_BYTES
    small = [entry(name=f"a{i}", shape=[4], nbytes=16) for i in range(3)]
    with pytest.raises(ProtocolError, match="48 bytes together, over the limit of 47"):
        read_message(io.BytesIO(raw_frame(good_header(arrays=small), bytes(48))), max_frame=47)
    reader = MessageReader(
        io.BytesIO(raw_frame(good_header(arrays=small), bytes(48))), max_frame=47
    )
    with pytest.raises(ProtocolError, match="per frame"):
        reader.read()


def test_encode_refuses_a_frame_over_the_total():
    arrays = {f"a{i}": np.zeros(4, np.float32) for i in range(3)}
    with pytest.raises(ProtocolError, match="48 bytes together, over the limit of 47"):
        encode("update", {}, arrays, max_frame=47)
    assert len(encode("update", {}, arrays, max_frame=48)) > 48


#: What reading a truncated frame may cost beyond the bytes it carried: the buffer grows by a
#: quarter of what arrived (at least one 1 MiB chunk), and tracemalloc counts a little more.
TRUNCATED_OVERHEAD = 1.25


def test_a_truncated_frame_costs_what_it_carried_not_what_it_declared():
    """Finding 7: a frame that declares 1 GiB and ends after 8 MiB allocated the 1 GiB."""
    carried = 8 << 20
    big = entry(shape=[2**28], nbytes=2**30)  # exactly the per-array limit
    stream = io.BytesIO(raw_frame(good_header(arrays=[big]), bytes(carried)))
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match=f"expected 1073741824 bytes, got {carried}"):
            read_message(stream)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < TRUNCATED_OVERHEAD * carried + (2 << 20), peak


def test_a_large_array_read_in_chunks_arrives_whole_and_costs_its_size():
    """The growing buffer: every byte in place, no second copy at the end."""
    values = np.random.default_rng(3).standard_normal((3 << 20, 3)).astype(np.float32)  # 36 MiB
    stream = io.BytesIO(encode("update", {}, {"v": values, "w": values[:5]}))
    tracemalloc.start()
    try:
        got = read_message(stream)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(got.arrays["v"], values)
    np.testing.assert_array_equal(got.arrays["w"], values[:5])
    assert got.arrays["v"].flags.writeable and got.arrays["v"].flags.c_contiguous
    assert peak < 1.1 * values.nbytes, peak


def test_messages_quote_hostile_values_briefly():
    frame = raw_frame(good_header(arrays=[entry(dtype="x" * 100_000)]))
    with pytest.raises(ProtocolError) as info:
        read_message(io.BytesIO(frame))
    assert "dtype 'xxx" in str(info.value) and len(str(info.value)) < 300


def test_encode_refuses_text_that_is_not_unicode():
    with pytest.raises(ProtocolError, match="not valid Unicode"):
        encode("log", {"message": "bad \ud800 name"})


def test_heartbeat_goes_from_the_worker_to_blender_only():
    frame = encode("heartbeat")
    got = read_message(io.BytesIO(frame), types=WORKER_TO_BLENDER)
    assert got == protocol.Message("heartbeat", {}, {})
    assert "heartbeat" not in BLENDER_TO_WORKER
    with pytest.raises(ProtocolError, match="unknown message type 'heartbeat'"):
        read_message(io.BytesIO(frame), types=BLENDER_TO_WORKER)


# --- encode errors ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (("explode", {}), "unknown message type 'explode'"),
        (("log", {"x": object()}), "not JSON-serializable"),
        (("log", {"x": np.float32(1.0)}), "not JSON-serializable"),
        (("log", {"x": float("nan")}), "not JSON-serializable"),
        (("log", {1: "a"}), "field names must be strings"),
        (("log", {"arrays": []}), "reserved"),
        (("log", {"v": 3}), "reserved"),
        (("update", {}, {"a": np.zeros(2, dtype=bool)}), "dtype bool"),
        (("update", {}, {"a": np.zeros(2, dtype=np.int16)}), "dtype int16"),
        (("update", {}, {"a": np.zeros(2, dtype=np.complex64)}), "dtype complex64"),
        (("update", {}, {"a": [1, 2]}), "must be a numpy.ndarray"),
        (("update", {}, {"": np.zeros(2)}), "non-empty strings"),
        (("update", {}, {f"a{i}": np.zeros(1) for i in range(65)}), "over the limit of 64"),
    ],
)
def test_encode_refuses(args, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        encode(*args)


def test_encode_refuses_oversized():
    with pytest.raises(ProtocolError, match="over the limit of 100 bytes"):
        encode("update", {}, {"a": np.zeros(13, dtype=np.float64)}, max_array=100)
    with pytest.raises(ProtocolError, match="header of 'log' message is"):
        encode("log", {"line": "x" * 200}, max_header=100)


# --- imports ---------------------------------------------------------------------------------


def test_import_pulls_in_only_stdlib_and_numpy():
    code = (
        "import sys\n"
        # numpy (and what it drags in, e.g. cython_runtime) is allowed; import it first so
        # that everything else protocol brings in must come from the standard library.
        "import numpy\n"
        "before = set(sys.modules)\n"
        "import clipmesh.protocol\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "new = {m.split('.')[0] for m in set(sys.modules) - before}\n"
        "bad = sorted(new - set(sys.stdlib_module_names) - {'clipmesh'})\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
