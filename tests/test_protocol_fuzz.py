"""A seeded fuzzer of the Blender <-> worker protocol, both directions (issue 15).

Good frames of every message type are mutated (truncated, bytes flipped, lengths and sizes
made huge or negative, dtypes off the whitelist, shapes that disagree with the bytes or the
message, NaN and infinity in the arrays, wrong versions, deep nesting, text that is not UTF-8
or not Unicode, fields missing or added, and every field given every JSON type in turn), then
read the way each side reads them: ``MessageReader`` narrowed to the direction, then the
message's ``decode_*`` function.

What must hold for every mutation:

* the only exception is ``ProtocolError``; for ``decode_start`` also the ``ValueError`` that
  ``SceneObject`` raises for an object its own checks refuse, whose message names the object
  (``object '<name>': ...``): the worker answers both with an ``error`` of kind "input";
* nothing hangs (the whole run has a timeout, a hang catcher, not a measure of speed);
* the peak of traced memory over the whole run stays under :data:`FUZZ_PEAK_BYTES`, although
  mutations declare arrays of up to 64 GiB in total.

Then 50 of the Blender -> worker mutations that the in-process decode refuses go through a
real worker process: each must end with exactly one ``error`` frame of kind "input", exit code
2, and no traceback on stderr.
"""

from __future__ import annotations

import copy
import io
import json
import re
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from test_worker import ENV, ROOT

from clipmesh.liveness import OPTIMIZING, Mark
from clipmesh.protocol import (
    BLENDER_TO_WORKER,
    WORKER_TO_BLENDER,
    Message,
    MessageReader,
    ProtocolError,
    encode,
    iter_messages,
)
from clipmesh.scene import SceneObject
from clipmesh.targets import Target
from clipmesh.worker.messages import (
    ObjectUpdate,
    StartRequest,
    Streaming,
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

SEED = 15
#: Random mutations per run, on top of the systematic ones (every field x every JSON type,
#: every field removed, an unknown field added to every object).
RANDOM_MUTATIONS = 1200
#: Peak of traced memory (tracemalloc) over the whole in-process run. The frames themselves
#: are a few kilobytes; what a mutation may cost is a chunk of a declared array (1 MiB) or a
#: header (1 MiB at most), so anything near this figure means a size was trusted.
FUZZ_PEAK_BYTES = 64 << 20
#: A hang catcher for the whole in-process run (it takes seconds).
FUZZ_TIMEOUT_S = 300
#: Mutations sent through a real worker, and the timeout of each.
WORKER_RUNS = 50
WORKER_TIMEOUT_S = 60

#: The JSON values substituted for every field in turn.
OTHER_TYPES: list[Any] = [None, True, -1, 2**70, 1e308, "x", [], {}, [[[]]]]
#: Versions other than 1, in the types JSON has.
BAD_VERSIONS: list[Any] = [0, 2, 4, -1, "3", 3.0, None, True, 2**70, [3], {}]
#: Dtype names off the whitelist (and a few that are not names at all).
BAD_DTYPES: list[Any] = ["bool", "object", "int16", ">f4", "<f8", "complex64", "U10", "V8"]
BAD_DTYPES += ["", "float32 ", "O", 5, None, ["float32"]]
#: Byte sequences that are not UTF-8: a bare continuation byte, 0xff, an overlong '/', an
#: encoded surrogate, a sequence cut short.
NOT_UTF8 = [b"\x80", b"\xff", b"\xc0\xaf", b"\xed\xa0\x80", b"\xe2\x82", b"\xf8\x88\x80\x80\x80"]
#: Numbers as JSON text that no field can hold: past Python's 4300 digits (a bare ValueError
#: from json), just under it (quadratic to convert), past a double (1e999 reads as infinity).
LONG_NUMBERS = ["9" * 5000, "-" + "9" * 4299, "9" * 400, "1" + "0" * 41, "1e999", "-1e999"]

TO_WORKER, TO_BLENDER = "to-worker", "to-blender"
N_OBJECTS = 2  # objects in the start message the worker -> Blender messages refer to


# --------------------------------------------------------------------------------------------
# Good messages of every type


TETRA_VERTICES = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
TETRA_FACES = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], np.int64)


def base_messages() -> dict[str, tuple[str, dict, dict]]:
    """Message type -> (direction, fields, arrays) of a good message of that type."""
    rng = np.random.default_rng(0)
    uvs = rng.random((4, 2))
    trained = SceneObject(
        "Tetra",
        TETRA_VERTICES,
        TETRA_FACES,
        uvs,
        TETRA_FACES,
        albedo=rng.random((2, 2, 4)),
        normal_map=rng.random((2, 2, 3)),
        transform=np.diag([2.0, 2.0, 2.0, 1.0]),
        prompt="a red one",
        level=1,
        images=[Target(image=rng.random((3, 2, 3)), weight=0.5, label="own.png")],
        negatives=[Target(text="blurry"), Target(image=rng.random((1, 2, 3)))],
    )
    frozen = SceneObject("Ground", TETRA_VERTICES - 3, TETRA_FACES, trainable=())
    request = StartRequest(
        "a tetrahedron",
        [trained, frozen],
        "draft",
        {"iterations": 3},
        images=[Target(image=rng.random((2, 2, 3)), label="scene.png")],
        negatives=[Target(text="red", weight=2.0)],
    )
    request.streaming = Streaming(every=2, maps_every=2, maps_res=8)
    pixels = rng.random((2, 2, 4)).astype(np.float32)
    state = ObjectUpdate(0, TETRA_VERTICES.astype(np.float32), pixels, pixels)
    update_fields, update_arrays = encode_update(4, [state])
    topology = {0: (len(TETRA_VERTICES), TETRA_FACES, uvs, TETRA_FACES)}
    progress = {
        "iteration": 4,
        "iterations": 300,
        "loss": 0.5,
        "parts": {"clip": 0.25, "prior": None},
        "elapsed_s": 1.5,
        "eta_s": 30.0,
    }
    return {
        "start": (TO_WORKER, *encode_start(request)),
        "stop": (TO_WORKER, {}, {}),
        "topology": (TO_BLENDER, *encode_topology(topology)),
        "update": (TO_BLENDER, update_fields, update_arrays),
        "progress": (TO_BLENDER, progress, {}),
        "done": (TO_BLENDER, {**update_fields, "stopped": False, "iterations": 4}, update_arrays),
        "error": (TO_BLENDER, {"kind": "input", "message": "bad", "traceback": None}, {}),
        "log": (TO_BLENDER, {"level": "INFO", "message": "hello"}, {}),
        "heartbeat": (TO_BLENDER, encode_heartbeat(Mark(OPTIMIZING, 4)), {}),
    }


DECODERS: dict[str, Callable[[Message], Any]] = {
    "start": decode_start,
    "stop": lambda m: None,
    "topology": lambda m: decode_topology(m, N_OBJECTS),
    "update": lambda m: decode_update(m, N_OBJECTS),
    "progress": decode_progress,
    "done": lambda m: decode_done(m, N_OBJECTS),
    "error": decode_error,
    "log": decode_log,
    "heartbeat": decode_heartbeat,
}


def decode_stream(direction: str, data: bytes) -> str:
    """Read and decode every frame of ``data`` as the receiving side does.

    Returns "ok", "refused" (a ``ProtocolError``) or "object" (an object ``SceneObject``
    refused, named in the message); any other exception propagates: that is a finding.
    """
    types = BLENDER_TO_WORKER if direction == TO_WORKER else WORKER_TO_BLENDER
    try:
        for message in MessageReader(io.BytesIO(data), types=types):
            DECODERS[message.type](message)
    except ProtocolError:
        return "refused"
    except ValueError as error:
        if direction == TO_WORKER and str(error).startswith("object '"):
            return "object"
        raise
    return "ok"


# --------------------------------------------------------------------------------------------
# Mutations


@dataclass
class Mutation:
    kind: str
    base: str  # the message type it started from
    direction: str
    data: bytes
    note: str


def split(frame: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack_from("<I", frame)
    return json.loads(frame[4 : 4 + n]), frame[4 + n :]


def join(header: dict | bytes, payload: bytes = b"") -> bytes:
    """A frame of ``header`` (a dict is written with json's defaults: ASCII, NaN allowed)."""
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<I", len(text)) + text + payload


def paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into ``value`` (lists: their first two items)."""
    if isinstance(value, dict):
        items = list(value.items())
    elif isinstance(value, list):
        items = list(enumerate(value))[:2]
    else:
        return []
    found = []
    for key, item in items:
        found.append((*prefix, key))
        found.extend(paths(item, (*prefix, key)))
    return found


def field_paths(header: dict) -> list[tuple]:
    """The paths of a header's fields and of its array entries (not the version)."""
    return [p for p in paths(header) if p[0] != "v"]


def at(header: dict, path: tuple) -> tuple[Any, Any]:
    """(container, key) of ``path`` in ``header``."""
    target = header
    for key in path[:-1]:
        target = target[key]
    return target, path[-1]


def with_value(header: dict, path: tuple, value: Any) -> dict:
    header = copy.deepcopy(header)
    target, key = at(header, path)
    target[key] = value
    return header


def without(header: dict, path: tuple) -> dict:
    header = copy.deepcopy(header)
    target, key = at(header, path)
    del target[key]
    return header


def systematic(bases: dict[str, tuple[str, dict, dict]]) -> Iterator[Mutation]:
    """Every field x every JSON type, every field removed, an unknown field in every object."""
    for name, (direction, fields, arrays) in bases.items():
        header, payload = split(encode(name, fields, arrays))
        for path in field_paths(header):
            label = ".".join(map(str, path))
            for value in OTHER_TYPES:
                frame = join(with_value(header, path, value), payload)
                yield Mutation("wrong-type", name, direction, frame, f"{label} = {value!r}")
            yield Mutation("missing", name, direction, join(without(header, path), payload), label)
        # Records only: the arrays' entries have exactly their keys, and "parts" maps names
        # to numbers (any name is a known one there).
        records = [()] + [
            p
            for p in field_paths(header)
            if isinstance(at(header, p)[0][p[-1]], dict) and p[0] not in ("arrays", "parts")
        ]
        for path in records:
            extra = copy.deepcopy(header)
            (at(extra, path)[0][path[-1]] if path else extra)["zz_unknown"] = [1, {"a": None}]
            note = ".".join(map(str, path)) or "top level"
            yield Mutation("extra", name, direction, join(extra, payload), note)


def nested(depth: int, rng: np.random.Generator) -> str:
    if rng.random() < 0.5:
        return "[" * depth + "]" * depth
    return '{"a":' * depth + "1" + "}" * depth


def mutate(
    rng: np.random.Generator, name: str, base: tuple[str, dict, dict], frame: bytes
) -> Mutation:
    """One random mutation of ``frame`` (the good frame of message type ``name``)."""
    direction, fields, arrays = base
    header, payload = split(frame)
    header_len = struct.unpack_from("<I", frame)[0]
    entries = header["arrays"]
    kind = str(
        rng.choice(
            [
                "truncate", "flip", "flip", "header-length", "sizes", "sizes", "dtype", "reshape",
                "nan-inf", "version", "nesting", "not-utf8", "surrogate", "extra-array",
                "drop-array", "long-number",
            ]
        )
    )  # fmt: skip

    def mutation(data: bytes, note: str, as_kind: str = kind) -> Mutation:
        return Mutation(as_kind, name, direction, data, note)

    if kind == "truncate":
        n = int(rng.integers(1, len(frame)))
        return mutation(frame[:n], f"first {n} of {len(frame)} bytes")
    if kind == "flip":
        data = bytearray(frame)
        # Half the flips land in the header, where they change structure rather than values.
        end = 4 + header_len if rng.random() < 0.5 else len(frame)
        spots = rng.integers(0, end, size=int(rng.integers(1, 9)))
        for spot in spots:
            data[spot] ^= int(rng.integers(1, 256))
        return mutation(bytes(data), f"bytes {sorted(spots.tolist())}")
    if kind == "header-length":
        choices = [0, 1, header_len - 1, header_len + 1, 1 << 20, (1 << 20) + 1, 2**31, 2**32 - 1]
        n = int(rng.choice([*choices, int(rng.integers(0, 2**32))]))
        return mutation(struct.pack("<I", n % 2**32) + frame[4:], f"header length {n}")
    if kind in ("sizes", "dtype", "reshape", "drop-array", "nan-inf") and not entries:
        kind = "version"  # messages without arrays: mutate what they have
    if kind == "sizes":
        i = int(rng.integers(len(entries)))
        item = entries[i]
        if rng.random() < 0.5:
            nbytes = [-1, -(2**63), 2**62, 2**30 + 4, 2**70, item["nbytes"] + 1, 1.0, None]
            item = {**item, "nbytes": nbytes[int(rng.integers(len(nbytes)))]}
        else:
            shapes = [
                [-1, 3], [2**63, 0], [0, 2**63], [2**31, 2**31, 0], [2**28] * 3, [1] * 40, [],
                [3.0], ["3"], [2**64], None, "3",
            ]  # fmt: skip
            item = {**item, "shape": shapes[int(rng.integers(len(shapes)))]}
            sizes = item["shape"] if isinstance(item["shape"], list) else [None]
            if rng.random() < 0.7 and all(isinstance(d, int) for d in sizes):
                # The bytes agree with the shape: only the shape itself is hostile.
                itemsize = np.dtype(item["dtype"]).itemsize
                item["nbytes"] = int(np.prod(np.array(sizes, dtype=object))) * itemsize
        if rng.random() < 0.2:  # the declared sizes agree, and are huge: 1 GiB, 64 of them
            item = {"name": item["name"], "dtype": "uint8", "shape": [2**30], "nbytes": 2**30}
            if rng.random() < 0.5:
                extra = [dict(item, name=f"big{k}") for k in range(63)]
                return mutation(join({**header, "arrays": [item, *extra]}, payload), "64 GiB")
        new = {**header, "arrays": [*entries[:i], item, *entries[i + 1 :]]}
        return mutation(join(new, payload), f"array {i}: {item}")
    if kind == "dtype":
        i = int(rng.integers(len(entries)))
        dtype = BAD_DTYPES[int(rng.integers(len(BAD_DTYPES)))]
        new = with_value(header, ("arrays", i, "dtype"), dtype)
        return mutation(join(new, payload), f"array {i} dtype {dtype!r}")
    if kind == "reshape":
        # Bytes and frame agree; the message's expected dtype or shape does not.
        key = str(rng.choice(sorted(arrays)))
        array = np.asarray(arrays[key])
        changes = [
            lambda a: a.reshape(-1),
            lambda a: a.reshape(*a.shape, 1),
            lambda a: a.reshape(a.shape[::-1]),
            lambda a: a[:-1] if len(a) else a,
            lambda a: np.concatenate([a, a]) if a.ndim else a,
            lambda a: a.view(np.int32 if a.dtype.itemsize == 4 else np.float32),
            lambda a: a.astype(np.float64 if a.dtype != np.float64 else np.float32),
            lambda a: a.astype(np.uint8),
        ]
        change = int(rng.integers(len(changes)))
        try:
            changed = changes[change](array)
        except ValueError:  # a view that does not fit the itemsize
            changed = array.reshape(-1)
        data = encode(name, fields, {**arrays, key: changed})
        return mutation(data, f"{key} change {change}: {array.shape} -> {changed.shape}")
    if kind == "nan-inf":
        floats = [k for k, v in arrays.items() if np.asarray(v).dtype.kind == "f"]
        key = str(rng.choice(floats))
        array = np.array(arrays[key], dtype=np.asarray(arrays[key]).dtype.newbyteorder("="))
        flat = array.reshape(-1)
        flat[int(rng.integers(flat.size))] = rng.choice([np.nan, np.inf, -np.inf])
        data = encode(name, fields, {**arrays, key: array})
        return mutation(data, f"{key}")
    if kind == "drop-array":
        key = str(rng.choice(sorted(arrays)))
        rest = {k: v for k, v in arrays.items() if k != key}
        return mutation(encode(name, fields, rest), key)
    if kind == "extra-array":
        key = str(rng.choice(["0.color", "9.vertices", "x", "0.vertices.1", "-1.faces"]))
        extra = {key: np.zeros((2, 3), np.float32)}
        return mutation(encode(name, fields, {**arrays, **extra}), key)
    if kind == "version":
        version = BAD_VERSIONS[int(rng.integers(len(BAD_VERSIONS)))]
        return mutation(join({**header, "v": version}, payload), f"v = {version!r}")
    if kind == "long-number":
        spots = field_paths(header)
        path = spots[int(rng.integers(len(spots)))] if spots else ("zz",)
        number = LONG_NUMBERS[int(rng.integers(len(LONG_NUMBERS)))]
        text = json.dumps(with_value(header, path, "NUMBER-HERE")).encode()
        text = text.replace(b'"NUMBER-HERE"', number.encode())
        return mutation(join(text, payload), f"{'.'.join(map(str, path))} = {number[:12]}...")
    if kind == "nesting":
        depth = int(rng.choice([33, 100, 999, 1001, 5000, 100_000]))
        spots = field_paths(header)
        path = spots[int(rng.integers(len(spots)))] if spots else ("zz",)
        text = json.dumps(with_value(header, path, "NEST-HERE")).encode()
        text = text.replace(b'"NEST-HERE"', nested(depth, rng).encode())
        return mutation(join(text, payload), f"{'.'.join(map(str, path))} depth {depth}")
    if kind == "not-utf8":
        text = json.dumps(header).encode()
        strings = [m.start() + 1 for m in re.finditer(rb'"[^"\\]+"', text)]
        spot = strings[int(rng.integers(len(strings)))]
        bad = NOT_UTF8[int(rng.integers(len(NOT_UTF8)))]
        return mutation(join(text[:spot] + bad + text[spot:], payload), f"{bad!r} at {spot}")
    # surrogate: a string (value or key) that is valid JSON and valid UTF-8, but not Unicode
    spots = [p for p in field_paths(header) if isinstance(at(header, p)[0][p[-1]], str)]
    if spots and rng.random() < 0.7:
        path = spots[int(rng.integers(len(spots)))]
        new = with_value(header, path, at(header, path)[0][path[-1]] + "\ud800")
        return mutation(join(new, payload), ".".join(map(str, path)))
    return mutation(join({**header, "\udfff": 1}, payload), "a key")


def all_mutations(bases: dict[str, tuple[str, dict, dict]]) -> list[Mutation]:
    rng = np.random.default_rng(SEED)
    frames = {name: encode(name, fields, arrays) for name, (_, fields, arrays) in bases.items()}
    mutations = list(systematic(bases))
    names = sorted(bases)
    for _ in range(RANDOM_MUTATIONS):
        name = names[int(rng.integers(len(names)))]
        mutations.append(mutate(rng, name, bases[name], frames[name]))
    return mutations


# --------------------------------------------------------------------------------------------
# The in-process run


@dataclass
class FuzzRun:
    mutations: list[Mutation]
    outcomes: list[str]  # per mutation: ok / refused / object / error: <exception>
    seconds: float
    peak_bytes: int


def run_fuzz(mutations: list[Mutation]) -> FuzzRun:
    """Decode every mutation in a thread of its own (so that a hang is caught by a timeout)
    with tracemalloc on; the outcome of each and the peak of traced memory."""
    outcomes: list[str] = []

    def work() -> None:
        for mutation in mutations:
            try:
                outcomes.append(decode_stream(mutation.direction, mutation.data))
            except BaseException as error:  # a finding: recorded, reported below
                outcomes.append(f"error: {type(error).__name__}: {error}"[:300])

    tracemalloc.start()
    started = time.perf_counter()
    try:
        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        thread.join(FUZZ_TIMEOUT_S)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert not thread.is_alive(), (
        f"the fuzzer hung on mutation {len(outcomes)}: {mutations[len(outcomes)]}"
    )
    return FuzzRun(mutations, outcomes, time.perf_counter() - started, peak)


@pytest.fixture(scope="module")
def bases() -> dict[str, tuple[str, dict, dict]]:
    return base_messages()


@pytest.fixture(scope="module")
def fuzz(bases) -> FuzzRun:
    result = run_fuzz(all_mutations(bases))
    kinds = Counter(m.kind for m in result.mutations)
    print(
        f"\nprotocol fuzz: {len(result.mutations)} mutations in {result.seconds:.1f} s, "
        f"peak traced memory {result.peak_bytes / 2**20:.1f} MiB "
        f"(limit {FUZZ_PEAK_BYTES / 2**20:.0f} MiB); {dict(sorted(kinds.items()))}; "
        f"outcomes {dict(Counter(o.split(':')[0] for o in result.outcomes))}"
    )
    return result


def outcomes_of(fuzz: FuzzRun, kind: str, base: str | None = None) -> list[str]:
    return [
        o
        for m, o in zip(fuzz.mutations, fuzz.outcomes, strict=True)
        if m.kind == kind and (base is None or m.base == base)
    ]


def test_the_good_messages_decode(bases):
    """The fuzzer starts from frames that are good: a refusal is the mutation's doing."""
    for name, (direction, fields, arrays) in bases.items():
        assert decode_stream(direction, encode(name, fields, arrays)) == "ok", name


def test_the_fuzzer_runs_a_thousand_mutations_of_every_kind_both_ways(fuzz):
    kinds = Counter(m.kind for m in fuzz.mutations)
    assert len(fuzz.mutations) >= 1000 + RANDOM_MUTATIONS // 2
    expected = {
        "truncate", "flip", "header-length", "sizes", "dtype", "reshape", "nan-inf", "version",
        "nesting", "not-utf8", "surrogate", "missing", "extra", "extra-array", "drop-array",
        "wrong-type", "long-number",
    }  # fmt: skip
    assert set(kinds) == expected
    directions = Counter(m.direction for m in fuzz.mutations)
    assert directions[TO_WORKER] >= 500 and directions[TO_BLENDER] >= 500
    # Every field of every message type got every JSON type.
    wrong = {(m.base, m.note.split(" = ")[0]) for m in fuzz.mutations if m.kind == "wrong-type"}
    for name, (_, fields, _) in base_messages().items():
        for key in fields:
            assert (name, key) in wrong, (name, key)


def test_no_exception_but_the_protocols(fuzz):
    found = [
        (m.kind, m.base, m.note[:120], o)
        for m, o in zip(fuzz.mutations, fuzz.outcomes, strict=True)
        if o.startswith("error")
    ]
    assert not found, f"{len(found)} mutations raised other exceptions, e.g. {found[:5]}"


def test_peak_memory_stays_under_the_named_figure(fuzz):
    # Mutations declared up to 64 x 1 GiB; a size trusted before its bytes arrived shows here.
    assert fuzz.peak_bytes < FUZZ_PEAK_BYTES, f"{fuzz.peak_bytes / 2**20:.1f} MiB"


@pytest.mark.parametrize(
    "kind",
    ["truncate", "version", "nesting", "not-utf8", "surrogate", "header-length", "long-number"],
)
def test_broken_frames_are_always_refused(fuzz, kind):
    outcomes = outcomes_of(fuzz, kind)
    assert outcomes and set(outcomes) == {"refused"}, Counter(outcomes)


def test_nan_or_infinity_never_reaches_blender(fuzz):
    for base in ("topology", "update", "done"):
        outcomes = outcomes_of(fuzz, "nan-inf", base)
        assert outcomes and set(outcomes) == {"refused"}, (base, Counter(outcomes))
    # In a start message, the object that holds them is refused by name.
    assert set(outcomes_of(fuzz, "nan-inf", "start")) <= {"refused", "object"}


def test_unknown_fields_are_ignored(fuzz):
    outcomes = outcomes_of(fuzz, "extra")
    assert outcomes and set(outcomes) == {"ok"}, Counter(outcomes)


def test_a_missing_field_is_refused(fuzz):
    """The fields have no defaults on the wire. Not counted: an item of a list (a shorter
    list may be as good), and keys of the free-form maps (config overrides, loss parts) and
    of streaming (whose fields have defaults)."""
    checked = 0
    for m, o in zip(fuzz.mutations, fuzz.outcomes, strict=True):
        last = m.note.split(".")[-1]
        free = m.note.split(".")[0] in ("config", "parts", "streaming") and "." in m.note
        if m.kind == "missing" and not last.isdigit() and not free:
            assert o == "refused", (m.base, m.note, o)
            checked += 1
    assert checked >= 50


# --------------------------------------------------------------------------------------------
# Through a real worker


def first_frame_outcome(data: bytes) -> str:
    """How the worker's read of ``data`` goes: only its first frame matters to the worker."""
    try:
        message = MessageReader(io.BytesIO(data), types=BLENDER_TO_WORKER).read()
        if message is None or message.type != "start":
            return "refused"
        decode_start(message)
    except ProtocolError:
        return "refused"
    except ValueError as error:
        return "object" if str(error).startswith("object '") else "error"
    return "ok"


def worker_cases(fuzz: FuzzRun) -> list[Mutation]:
    """``WORKER_RUNS`` start mutations that the decode refuses, spread over the kinds (a
    mutation that still decoded would start a real run)."""
    by_kind: dict[str, list[Mutation]] = {}
    for mutation in fuzz.mutations:
        if mutation.base == "start" and mutation.data and mutation.kind != "extra":
            if first_frame_outcome(mutation.data) in ("refused", "object"):
                by_kind.setdefault(mutation.kind, []).append(mutation)
    rng = np.random.default_rng(SEED)
    picked: list[Mutation] = []
    kinds = sorted(by_kind)
    while len(picked) < WORKER_RUNS:
        kind = kinds[len(picked) % len(kinds)]
        pool = by_kind[kind]
        picked.append(pool.pop(int(rng.integers(len(pool)))) if pool else by_kind["flip"].pop())
    return picked


def run_worker(data: bytes) -> tuple[int, list[Message], str]:
    """(exit code, frames without log and heartbeat, stderr) of a worker fed ``data``."""
    result = subprocess.run(
        [sys.executable, "-m", "clipmesh.worker"],
        input=data,
        capture_output=True,
        cwd=ROOT,
        env=ENV,
        timeout=WORKER_TIMEOUT_S,
    )
    frames = list(iter_messages(io.BytesIO(result.stdout), types=WORKER_TO_BLENDER))
    frames = [f for f in frames if f.type not in ("log", "heartbeat")]
    return result.returncode, frames, result.stderr.decode(errors="replace")


def assert_input_error(code: int, frames: list[Message], stderr: str, what: str) -> None:
    assert [f.type for f in frames] == ["error"], (what, frames, stderr[-2000:])
    assert frames[0].fields["kind"] == "input", (what, frames[0].fields)
    assert code == 2, (what, code, stderr[-2000:])
    assert "Traceback" not in stderr, (what, stderr[-2000:])


def test_fifty_mutations_through_a_real_worker_end_in_one_input_error(fuzz):
    cases = worker_cases(fuzz)
    assert len(cases) == WORKER_RUNS and len({c.kind for c in cases}) >= 8
    # Two at a time: each is a short-lived process that mostly waits on its imports.
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda c: run_worker(c.data), cases))
    for case, (code, frames, stderr) in zip(cases, results, strict=True):
        assert_input_error(code, frames, stderr, f"{case.kind}: {case.note[:100]}")


def spliced_start(**raw: str) -> bytes:
    """A good start frame with raw JSON text in place of fields (``"objects.0.level"``)."""
    _, fields, arrays = base_messages()["start"]
    fields = copy.deepcopy(fields)
    for key, _ in raw.items():
        target, last = at(fields, tuple(int(p) if p.isdigit() else p for p in key.split(".")))
        target[last] = f"SPLICE-{key}"
    header, payload = split(encode("start", fields, arrays))
    text = json.dumps(header).encode()
    for key, value in raw.items():
        text = text.replace(f'"SPLICE-{key}"'.encode(), value.encode())
    return join(text, payload)


ISSUE_FRAMES = {
    "repro": join(
        b'{"v":3,"type":"start","objects":[{"trainable":5}],"prompt":"x","arrays":[]}'
    ),
    "5000-digits": spliced_start(**{"objects.0.level": "9" * 5000}),
    "shape-2**63": join(
        {"v": 3, "type": "start", "arrays": [
            {"name": "0.faces", "dtype": "int32", "shape": [2**63, 0], "nbytes": 0}
        ]}
    ),
    "trainable-5": spliced_start(**{"objects.0.trainable": "5"}),
    "matrix-{}": spliced_start(**{"objects.1.transform.2.1": "{}"}),
    "matrix-400-digits": spliced_start(**{"objects.0.transform.0.0": "9" * 400}),
    "streaming-x": spliced_start(**{"streaming.every": '"x"'}),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(ISSUE_FRAMES))
def test_the_issues_malformed_starts_get_an_input_error_not_a_traceback(name, tmp_path):
    """Finding 3: these made the worker die with a traceback and no ``error`` frame."""
    assert first_frame_outcome(ISSUE_FRAMES[name]) == "refused"
    assert_input_error(*run_worker(ISSUE_FRAMES[name]), name)
