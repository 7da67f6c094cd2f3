"""Framing of the messages between Blender and the worker process (over stdin/stdout).

The Blender extension imports this module without torch, so it may use only the standard
library and numpy. Nothing here unpickles or opens sockets: a frame is plain JSON plus raw
array bytes, and everything a frame declares is checked against limits before it is read.

Wire format of one frame::

    uint32 little-endian   header length H (bytes)
    H bytes                UTF-8 JSON object:
                           {"v": 3, "type": "<message type>", ...fields...,
                            "arrays": [{"name": str, "dtype": str, "shape": [int, ...],
                                        "nbytes": int}, ...]}
    sum(nbytes) bytes      the raw bytes of each listed array, in the listed order,
                           C-contiguous, little-endian

A stream is a sequence of frames; the end of the stream exactly at a frame boundary is a clean
end (``read_message`` returns ``None``), anywhere else it is a ``ProtocolError``.

The reader treats every byte as hostile: whatever is wrong with a frame (its framing, its JSON,
a number too long to convert, a shape numpy cannot build, nesting too deep, text that is not
Unicode) comes out as a ``ProtocolError`` with a message that says what, never as another
exception type. Every length, count and size is bounded before anything is allocated (per
array, and per frame in total), and array data is read in chunks into a buffer that grows with
what actually arrived, so a frame that declares a gigabyte and then ends costs what it carried.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import numpy as np

__all__ = [
    "ARRAY_DTYPES",
    "BLENDER_TO_WORKER",
    "MAX_ARRAYS",
    "MAX_ARRAY_BYTES",
    "MAX_FRAME_BYTES",
    "MAX_HEADER_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_JSON_INT_DIGITS",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "WORKER_TO_BLENDER",
    "Message",
    "MessageReader",
    "ProtocolError",
    "encode",
    "iter_messages",
    "read_message",
    "write_message",
]

#: Bumped on any incompatible change to the frame or to a message's fields.
PROTOCOL_VERSION = 3

#: Default limits. A reader may pass its own; they exist so that a corrupt or hostile length
#: field cannot make the other side allocate gigabytes before anything is validated.
MAX_HEADER_BYTES = 1 << 20  # 1 MiB of JSON is far more than any real header needs.
MAX_ARRAY_BYTES = 1 << 30  # 1 GiB per array: a 8k x 8k RGBA float32 map is 1 GiB exactly.
MAX_ARRAYS = 64
#: All the arrays of one frame together. Two 8k x 8k RGBA float32 maps (a ``done`` of one
#: object at the largest map that fits MAX_ARRAY_BYTES) and its mesh fit; 64 x 1 GiB does not.
MAX_FRAME_BYTES = 4 << 30
#: Digits (sign included) of an integer in a header. Python refuses to convert more than 4300
#: with a bare ValueError, and converting is quadratic in the length below that; no real field
#: (a seed, a size) needs more than 20.
MAX_JSON_INT_DIGITS = 40
#: Nesting of arrays and objects in a header: real headers nest about 5 deep (the start
#: message's transforms); deeper ones only make recursive code downstream fail.
MAX_JSON_DEPTH = 32

BLENDER_TO_WORKER = frozenset({"start", "stop"})
WORKER_TO_BLENDER = frozenset(
    {"topology", "progress", "update", "done", "error", "log", "heartbeat"}
)
MESSAGE_TYPES = BLENDER_TO_WORKER | WORKER_TO_BLENDER

#: Whitelisted dtypes by their wire name, as little-endian numpy dtypes.
ARRAY_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("uint8", "int32", "int64", "float16", "float32", "float64")
}

# Header keys the frame itself owns; message fields may not use them.
_RESERVED_KEYS = frozenset({"v", "type", "arrays"})
_ARRAY_ENTRY_KEYS = frozenset({"name", "dtype", "shape", "nbytes"})
_LENGTH = struct.Struct("<I")
# numpy 1.x refuses more than 32 dimensions; refusing them here keeps reshape from raising
# a bare ValueError on a hostile header.
_MAX_NDIM = 32
# Large payloads are read in chunks so that a pipe's partial reads are looped over cheaply.
_CHUNK = 1 << 20

# One lock for all writers in this process: frames written from several threads (log lines
# next to updates) must never interleave on the same stdout.
_WRITE_LOCK = threading.Lock()


class ProtocolError(ValueError):
    """A frame is malformed, truncated, over a limit, or from an incompatible version."""


@dataclass
class Message:
    """One decoded frame: its type, its JSON fields, and its arrays (native byte order)."""

    type: str
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Encoding


def _wire_array(name: str, value: Any, max_array: int) -> tuple[dict[str, Any], np.ndarray]:
    """Validate one array for sending; return its header entry and its little-endian C data."""
    if not isinstance(name, str) or not name:
        raise ProtocolError(f"array names must be non-empty strings, got {name!r}")
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"array {name!r} must be a numpy.ndarray, got {type(value).__name__}")
    wire_name = value.dtype.name  # "float32" for both '<f4' and '>f4'
    if wire_name not in ARRAY_DTYPES:
        raise ProtocolError(
            f"array {name!r} has dtype {value.dtype}, not one of {sorted(ARRAY_DTYPES)}"
        )
    # Byte-swap big-endian input to values-preserving little-endian, and lay it out C-order:
    # the reader only ever sees one layout.
    # (np.ascontiguousarray is avoided: numpy 1.x turns 0-d arrays into 1-d ones.)
    data = value.astype(ARRAY_DTYPES[wire_name], order="C", copy=False)
    if data.nbytes > max_array:
        raise ProtocolError(
            f"array {name!r} is {data.nbytes} bytes, over the limit of {max_array} bytes"
        )
    entry = {"name": name, "dtype": wire_name, "shape": list(data.shape), "nbytes": data.nbytes}
    return entry, data


def encode(
    message_type: str,
    fields: Mapping[str, Any] | None = None,
    arrays: Mapping[str, np.ndarray] | None = None,
    *,
    max_header: int = MAX_HEADER_BYTES,
    max_array: int = MAX_ARRAY_BYTES,
    max_arrays: int = MAX_ARRAYS,
    max_frame: int = MAX_FRAME_BYTES,
) -> bytes:
    """Encode one message as a complete frame.

    ``fields`` must be strict JSON (no NaN or infinity: other JSON readers reject them, so a NaN
    loss has to be sent as ``None`` or a string). The limits are checked here too, so a sender
    finds out about an oversized frame itself instead of the receiver refusing it later.
    """
    if message_type not in MESSAGE_TYPES:
        raise ProtocolError(
            f"unknown message type {message_type!r}; known: {sorted(MESSAGE_TYPES)}"
        )
    fields = dict(fields or {})
    for key in fields:
        if not isinstance(key, str):
            raise ProtocolError(f"field names must be strings, got {key!r}")
        if key in _RESERVED_KEYS:
            raise ProtocolError(f"field name {key!r} is reserved by the frame header")
    arrays = dict(arrays or {})
    if len(arrays) > max_arrays:
        raise ProtocolError(f"{len(arrays)} arrays in one frame, over the limit of {max_arrays}")

    entries: list[dict[str, Any]] = []
    payloads: list[np.ndarray] = []
    for name, value in arrays.items():
        entry, data = _wire_array(name, value, max_array)
        entries.append(entry)
        payloads.append(data)
    total = sum(entry["nbytes"] for entry in entries)
    if total > max_frame:
        raise ProtocolError(
            f"the arrays of {message_type!r} message are {total} bytes together, over the "
            f"limit of {max_frame} bytes per frame"
        )

    header = {"v": PROTOCOL_VERSION, "type": message_type, **fields, "arrays": entries}
    try:
        text = json.dumps(header, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
    except (TypeError, ValueError, RecursionError) as exc:
        raise ProtocolError(
            f"fields of {message_type!r} message are not JSON-serializable: {exc}"
        ) from exc
    try:
        header_bytes = text.encode("utf-8")
    except UnicodeEncodeError as exc:  # a lone surrogate, e.g. from a decoded "\ud800"
        raise ProtocolError(
            f"fields of {message_type!r} message hold text that is not valid Unicode: {exc}"
        ) from exc
    if len(header_bytes) > max_header:
        raise ProtocolError(
            f"header of {message_type!r} message is {len(header_bytes)} bytes, "
            f"over the limit of {max_header} bytes"
        )
    # tobytes() copies each array once (in C order); the frame is then one buffer, written
    # in one call.
    parts = [_LENGTH.pack(len(header_bytes)), header_bytes]
    parts.extend(a.tobytes(order="C") for a in payloads)
    return b"".join(parts)


def write_message(
    stream: BinaryIO,
    message_type: str,
    fields: Mapping[str, Any] | None = None,
    arrays: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Encode a message and write the whole frame to ``stream`` in one write, then flush."""
    frame = encode(message_type, fields, arrays)
    with _WRITE_LOCK:
        written = stream.write(frame)
        # A raw (unbuffered) stream may accept only part of the buffer; finish it, or the
        # reader would see a truncated frame followed by garbage.
        if isinstance(written, int) and written < len(frame):
            view = memoryview(frame)
            while written < len(frame):
                n = stream.write(view[written:])
                if not n:
                    raise OSError(f"stream accepted {written} of {len(frame)} bytes of a frame")
                written += n
        stream.flush()


# --------------------------------------------------------------------------------------------
# Decoding


def _read_into(stream: BinaryIO, buf: memoryview) -> int:
    """Fill ``buf`` from ``stream``, looping over short reads; return how many bytes arrived.

    Fewer than ``len(buf)`` means the stream ended. Pipes return whatever is available, so a
    single ``read`` is never trusted to return everything asked for.
    """
    readinto = getattr(stream, "readinto", None)
    got = 0
    total = len(buf)
    while got < total:
        want = min(total - got, _CHUNK)
        if readinto is not None:
            n = readinto(buf[got : got + want])
        else:
            chunk = stream.read(want)
            if chunk is not None:
                n = len(chunk)
                buf[got : got + n] = chunk
            else:
                n = None
        if n is None:
            # Only non-blocking streams return None; the protocol needs a blocking one.
            raise ProtocolError("stream is non-blocking (read returned None); use a blocking one")
        if n == 0:
            break
        got += n
    return got


def _read_exact(stream: BinaryIO, n: int, what: str) -> bytearray:
    """Exactly ``n`` bytes (``n`` is small: the length or the header, both bounded)."""
    buf = bytearray(n)
    got = _read_into(stream, memoryview(buf))
    if got != n:
        raise ProtocolError(f"truncated {what}: expected {n} bytes, got {got}")
    return buf


def _read_payload(stream: BinaryIO, nbytes: int, what: str) -> np.ndarray:
    """Exactly ``nbytes`` bytes as a fresh, writable uint8 array, grown as they arrive.

    The buffer starts at one chunk and grows by a quarter of what has arrived (at least a
    chunk) only once it is full, so a frame that declares a gigabyte and then ends has cost
    about what it carried, not what it declared. Growing is ``ndarray.resize``, a realloc:
    large blocks are remapped rather than copied, and even where realloc copies, growing by
    a quarter keeps the total copied a small multiple of the array.
    """
    buf = np.empty(min(nbytes, _CHUNK), dtype=np.uint8)
    got = 0
    while True:
        # The memoryview is a temporary: it is gone before the resize below, which would
        # otherwise leave it pointing at freed memory (resize cannot see buffer exports).
        got += _read_into(stream, memoryview(buf)[got:])
        if got < len(buf):
            raise ProtocolError(f"truncated {what}: expected {nbytes} bytes, got {got}")
        if got == nbytes:
            return buf
        buf.resize(min(nbytes, got + max(_CHUNK, got // 4)), refcheck=False)


def _is_int(value: Any) -> bool:
    # JSON true/false decode to bool, which is an int subclass; they are not sizes.
    return isinstance(value, int) and not isinstance(value, bool)


def _reject_constant(name: str) -> Any:
    raise ProtocolError(f"header is not strict JSON: it contains {name}")


def _parse_int(text: str) -> int:
    # Checked before int(): a 5000-digit literal would otherwise raise a bare ValueError, and
    # one just under Python's limit costs quadratic time to convert.
    if len(text) > MAX_JSON_INT_DIGITS:
        raise ProtocolError(
            f"header has an integer of {len(text)} digits, over the limit of "
            f"{MAX_JSON_INT_DIGITS}: {text[:20]}..."
        )
    return int(text)


def _parse_float(text: str) -> float:
    # json reads 1e999 as infinity without calling parse_constant; strict JSON has none.
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(f"header is not strict JSON: {text[:40]} is out of a double's range")
    return value


def _check_tree(header: dict[str, Any]) -> None:
    """Refuse nesting deeper than ``MAX_JSON_DEPTH`` and strings that are not Unicode.

    Iterative, so that the check itself cannot recurse too deeply. A lone surrogate
    (``"\\ud800"`` in the JSON) decodes to a ``str`` that cannot be encoded again: anything
    that echoes it (an error message naming an object, a log line) would fail far from here.
    """
    stack: list[tuple[Any, int]] = [(header, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, str):
            try:
                value.encode("utf-8")
            except UnicodeEncodeError:
                raise ProtocolError(
                    f"header holds a string that is not valid Unicode: {value[:40]!r}"
                ) from None
        elif isinstance(value, dict | list):
            if depth > MAX_JSON_DEPTH:
                raise ProtocolError(f"header JSON nests deeper than {MAX_JSON_DEPTH} levels")
            items = value.items() if isinstance(value, dict) else ((None, v) for v in value)
            for key, item in items:
                if key is not None:
                    stack.append((key, depth))
                stack.append((item, depth + 1))


def _short(value: Any) -> str:
    """``repr(value)``, cut short: a hostile header may hold a megabyte in one field."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _load_header(raw: bytes | bytearray) -> dict[str, Any]:
    """The header's JSON object; every way the text can be bad is a ``ProtocolError``."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"header is not valid UTF-8: {exc}") from exc
    try:
        header = json.loads(
            text,
            parse_constant=_reject_constant,
            parse_int=_parse_int,
            parse_float=_parse_float,
        )
    except RecursionError as exc:
        raise ProtocolError("header JSON is nested too deeply") from exc
    except ProtocolError:
        raise
    except ValueError as exc:  # JSONDecodeError, and whatever int()/float() may still raise
        raise ProtocolError(f"header is not valid JSON: {exc}") from exc
    if not isinstance(header, dict):
        raise ProtocolError(f"header must be a JSON object, got {type(header).__name__}")
    _check_tree(header)
    return header


def _array_spec(i: int, entry: Any, max_array: int) -> tuple[str, np.dtype, tuple[int, ...], int]:
    """(name, dtype, shape, nbytes) of header array entry ``i``, checked against the limits."""
    if not isinstance(entry, dict) or set(entry) != _ARRAY_ENTRY_KEYS:
        raise ProtocolError(
            f"array entry {i} must be an object with exactly the keys "
            f"{sorted(_ARRAY_ENTRY_KEYS)}, got {_short(entry)}"
        )
    name, dtype_name, shape, nbytes = (entry[k] for k in ("name", "dtype", "shape", "nbytes"))
    if not isinstance(name, str) or not name:
        raise ProtocolError(f"array entry {i} has no name string, got {_short(name)}")
    if not isinstance(dtype_name, str) or dtype_name not in ARRAY_DTYPES:
        raise ProtocolError(
            f"array {name!r} has dtype {_short(dtype_name)}, not one of {sorted(ARRAY_DTYPES)}"
        )
    dtype = ARRAY_DTYPES[dtype_name]
    if not isinstance(shape, list) or not all(_is_int(d) for d in shape):
        raise ProtocolError(f"array {name!r} shape must be a list of integers, got {_short(shape)}")
    if len(shape) > _MAX_NDIM:
        raise ProtocolError(
            f"array {name!r} has {len(shape)} dimensions, over the limit of {_MAX_NDIM}"
        )
    if any(d < 0 for d in shape):
        raise ProtocolError(f"array {name!r} has a negative dimension in shape {_short(shape)}")
    if not _is_int(nbytes) or nbytes < 0:
        raise ProtocolError(f"array {name!r} nbytes must be a non-negative integer")
    # Python ints: a hostile shape cannot overflow these products.
    expected = math.prod(shape) * dtype.itemsize
    if nbytes != expected:
        raise ProtocolError(
            f"array {name!r} declares nbytes {nbytes}, but shape {_short(shape)} of "
            f"{dtype_name} is {expected} bytes"
        )
    if nbytes > max_array:
        raise ProtocolError(
            f"array {name!r} is {nbytes} bytes, over the limit of {max_array} bytes"
        )
    # An empty array may still carry a shape numpy cannot build ([2**63, 0] overflows its
    # index type): its other dimensions must fit the limit as if the zeros were ones.
    if math.prod(max(d, 1) for d in shape) * dtype.itemsize > max_array:
        raise ProtocolError(
            f"array {name!r} has shape {_short(shape)}: empty, but its other dimensions are "
            f"over the limit of {max_array} bytes"
        )
    return name, dtype, tuple(shape), nbytes


def _parse_header(
    raw: bytes | bytearray,
    max_arrays: int,
    max_array: int,
    types: Collection[str],
    max_frame: int,
) -> tuple[str, dict[str, Any], list[tuple[str, np.dtype, tuple[int, ...], int]]]:
    """Validate a header completely; return its type, fields, and array specs."""
    header = _load_header(raw)
    if "v" not in header:
        raise ProtocolError(
            f"header has no protocol version ('v'); this side speaks {PROTOCOL_VERSION}"
        )
    version = header.pop("v")
    if not _is_int(version):
        raise ProtocolError(f"protocol version must be an integer, got {_short(version)}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version}, this side speaks {PROTOCOL_VERSION}: update the extension"
        )

    message_type = header.pop("type", None)
    if not isinstance(message_type, str):
        raise ProtocolError(
            f"header has no message type string ('type'), got {_short(message_type)}"
        )
    if message_type not in types:
        raise ProtocolError(f"unknown message type {_short(message_type)}; known: {sorted(types)}")

    entries = header.pop("arrays", None)
    if not isinstance(entries, list):
        raise ProtocolError(f"header 'arrays' must be a list, got {type(entries).__name__}")
    if len(entries) > max_arrays:
        raise ProtocolError(f"{len(entries)} arrays in one frame, over the limit of {max_arrays}")

    specs: list[tuple[str, np.dtype, tuple[int, ...], int]] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        spec = _array_spec(i, entry, max_array)
        if spec[0] in seen:
            raise ProtocolError(f"duplicate array name {spec[0]!r}")
        seen.add(spec[0])
        specs.append(spec)
    total = sum(spec[3] for spec in specs)
    if total > max_frame:
        raise ProtocolError(
            f"the arrays of one frame are {total} bytes together, over the limit of "
            f"{max_frame} bytes per frame"
        )
    return message_type, header, specs


def read_message(
    stream: BinaryIO,
    *,
    max_header: int = MAX_HEADER_BYTES,
    max_array: int = MAX_ARRAY_BYTES,
    max_arrays: int = MAX_ARRAYS,
    max_frame: int = MAX_FRAME_BYTES,
    types: Collection[str] = MESSAGE_TYPES,
) -> Message | None:
    """Read one frame from ``stream``.

    Returns ``None`` when the stream ends exactly at a frame boundary; raises ``ProtocolError``
    for anything else that is off (I/O errors of the stream itself stay ``OSError``). The
    header is validated in full, against the limits, before a single payload byte is read or
    allocated, and each array's buffer grows only as its bytes arrive. ``types`` narrows the
    accepted message types (e.g. ``WORKER_TO_BLENDER`` on the Blender side).
    """
    length_buf = bytearray(_LENGTH.size)
    got = _read_into(stream, memoryview(length_buf))
    if got == 0:
        return None
    if got != _LENGTH.size:
        raise ProtocolError(f"truncated header length: expected {_LENGTH.size} bytes, got {got}")
    (header_len,) = _LENGTH.unpack(length_buf)
    if header_len > max_header:
        raise ProtocolError(f"header is {header_len} bytes, over the limit of {max_header} bytes")
    raw = _read_exact(stream, header_len, "header")
    message_type, fields, specs = _parse_header(raw, max_arrays, max_array, types, max_frame)

    arrays: dict[str, np.ndarray] = {}
    for name, dtype, shape, nbytes in specs:
        # A fresh buffer per array: the result is writable and shares memory with nothing
        # else, without a second copy of a 1 GiB map. The specs bound shape and size, so the
        # view and reshape below cannot fail.
        buf = _read_payload(stream, nbytes, f"data of array {name!r}")
        array = buf.view(dtype).reshape(shape)
        # Little-endian on the wire; hand out native byte order (a no-op on x86 and ARM).
        arrays[name] = array.astype(dtype.newbyteorder("="), copy=False)
    return Message(type=message_type, fields=fields, arrays=arrays)


class MessageReader:
    """Reads frames from one stream, for a reader thread that feeds a queue.

    A lock makes ``read`` safe to call from several threads: frames are never split between
    callers. Iterating yields messages until the clean end of the stream.
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        max_header: int = MAX_HEADER_BYTES,
        max_array: int = MAX_ARRAY_BYTES,
        max_arrays: int = MAX_ARRAYS,
        max_frame: int = MAX_FRAME_BYTES,
        types: Collection[str] = MESSAGE_TYPES,
    ) -> None:
        self.stream = stream
        self._limits: dict[str, Any] = {
            "max_header": max_header,
            "max_array": max_array,
            "max_arrays": max_arrays,
            "max_frame": max_frame,
            "types": types,
        }
        self._lock = threading.Lock()
        self.closed = False  # True once the clean end of the stream was seen.

    def read(self) -> Message | None:
        """Read the next message, or ``None`` at the clean end of the stream."""
        with self._lock:
            if self.closed:
                return None
            message = read_message(self.stream, **self._limits)
            if message is None:
                self.closed = True
            return message

    def __iter__(self) -> Iterator[Message]:
        while (message := self.read()) is not None:
            yield message


def iter_messages(stream: BinaryIO, **limits: Any) -> Iterator[Message]:
    """Yield messages from ``stream`` until its clean end (``ProtocolError`` on anything else)."""
    yield from MessageReader(stream, **limits)
