"""NatNet wire codec (OptiTrack Motive streaming), bitstreams 3.0 to 4.x, as pure functions.

Layouts follow `reference/protocols.md` (a.3-a.8): little-endian, a 4-byte header (uint16 message id, uint16
payload length) and a payload. `parse_*` functions take bytes and raise `NatNetParseError` (a
`drivers.errors.ParseError`) naming what was being read and at which payload offset; `encode_*` functions
return payload bytes, and `encode_message` adds the header. Wire values stay in Motive's frame (Y up,
quaternion x, y, z, w) in the `Motive*` types; `pose_from_motive` and the `*_from_motive` / `*_to_motive`
functions convert to and from the project frame (x forward, y left, z up; quaternion w, x, y, z).

Version gates (a.5, a.8; the C PacketClient's, where the vendor samples disagree):
* 3.0+: 38-byte rigid bodies with no marker list, 26-byte labeled markers, three hi-res stamps.
* 4.0+: marker names in rigid-body descriptions.
* 4.1+: every frame collection and every MODELDEF description carries its byte size; assets; PTP stamps.
* 4.2+: rigid-body descriptions may carry an orientation after their offset (PyPI natnet 0.3.0 reads one;
  not in the vendor tables we have). Both layouts are tried against the description's declared size.
Bitstreams before 3.0 and from 5.0 on are refused with `UnsupportedVersionError`.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from drivers.errors import DriverError, ParseError

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
T = TypeVar("T")


class MessageId(enum.IntEnum):
    """NatNet message ids (a.2)."""

    NAT_CONNECT = 0
    NAT_SERVERINFO = 1
    NAT_REQUEST = 2
    NAT_RESPONSE = 3
    NAT_REQUEST_MODELDEF = 4
    NAT_MODELDEF = 5
    NAT_REQUEST_FRAMEOFDATA = 6
    NAT_FRAMEOFDATA = 7
    NAT_MESSAGESTRING = 8
    NAT_DISCONNECT = 9
    NAT_KEEPALIVE = 10
    NAT_DISCONNECTBYTIMEOUT = 11
    NAT_ECHOREQUEST = 12
    NAT_ECHORESPONSE = 13
    NAT_DISCOVERY = 14
    NAT_UNRECOGNIZED_REQUEST = 100


class NatNetParseError(ParseError):
    """Bytes that do not form the NatNet message they were read as."""

    def __init__(self, what: str, offset: int, detail: str = "") -> None:
        self.what = what
        self.offset = offset
        super().__init__(f"NatNet {what} at byte {offset}" + (f": {detail}" if detail else ""))


class NatNetTruncatedError(NatNetParseError):
    """The message ended before the field being read (or a count promises more than the bytes left)."""


class UnsupportedVersionError(DriverError, ValueError):
    """A bitstream version this codec does not decode (before 3.0, or 5.0 and later)."""


@dataclass(frozen=True, order=True)
class NatNetVersion:
    """A NatNet or application version, four bytes on the wire."""

    major: int
    minor: int
    revision: int = 0
    build: int = 0

    @classmethod
    def parse(cls, text: str) -> NatNetVersion:
        """'4.1' or '4.1.0.0'."""
        try:
            parts = [int(p) for p in text.strip().split(".")]
        except ValueError:
            raise ValueError(f"not a NatNet version: {text!r}") from None
        if not 2 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
            raise ValueError(f"not a NatNet version: {text!r}")
        return cls(*parts)

    def short(self) -> str:
        return f"{self.major}.{self.minor}"

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.revision}.{self.build}"


V3_0 = NatNetVersion(3, 0)
V4_0 = NatNetVersion(4, 0)
V4_1 = NatNetVersion(4, 1)
V4_2 = NatNetVersion(4, 2)
NULL_VERSION = NatNetVersion(0, 0)


def check_version(version: NatNetVersion) -> None:
    if not V3_0 <= version < NatNetVersion(5, 0):
        raise UnsupportedVersionError(f"NatNet bitstream {version.short()} is not supported (3.0 to 4.x are)")


# --- little-endian primitives -------------------------------------------------------------------------------

_I32 = struct.Struct("<i")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_VEC3 = struct.Struct("<3f")
_VEC4 = struct.Struct("<4f")
_HEADER = struct.Struct("<HH")
_RIGID_BODY = struct.Struct("<i3f4ffH")  # 38 B (a.5)
_MARKER = struct.Struct("<i3ffHf")  # 26 B: labeled marker and asset marker
_SUFFIX_3 = struct.Struct("<IIdQQQ")  # 40 B, then params int16: 42 B
_PRECISION = struct.Struct("<II")  # 4.1+
_VERSION = struct.Struct("<4B")
MAX_PAYLOAD = 0xFFFF


class _Reader:
    """Cursor over a payload; every read names its field so an error says what was missing."""

    __slots__ = ("data", "offset")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.offset = 0

    def remaining(self) -> int:
        return len(self.data) - self.offset

    def unpack(self, fmt: struct.Struct, what: str) -> tuple[object, ...]:
        if fmt.size > self.remaining():
            raise NatNetTruncatedError(what, self.offset, f"needs {fmt.size} bytes, {self.remaining()} left")
        values = fmt.unpack_from(self.data, self.offset)
        self.offset += fmt.size
        return values

    def int32(self, what: str) -> int:
        return int(self.unpack(_I32, what)[0])  # type: ignore[call-overload]

    def floats(self, fmt: struct.Struct, what: str) -> tuple[float, ...]:
        return tuple(float(v) for v in self.unpack(fmt, what))  # type: ignore[arg-type]

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise NatNetTruncatedError(what, self.offset, "string has no terminating NUL")
        text = self.data[self.offset : end].decode("utf-8", errors="replace")  # a name is not worth a frame
        self.offset = end + 1
        return text

    def count(self, what: str, min_item_bytes: int) -> int:
        """A non-negative int32 count whose items could fit in the bytes left (guards against huge loops)."""
        at = self.offset
        n = self.int32(what)
        if n < 0:
            raise NatNetParseError(what, at, f"negative count {n}")
        if n * min_item_bytes > self.remaining():
            raise NatNetTruncatedError(what, at, f"count {n} needs {n * min_item_bytes} bytes, {self.remaining()} left")
        return n

    def take(self, n: int, what: str) -> bytes:
        if n > self.remaining():
            raise NatNetTruncatedError(what, self.offset, f"needs {n} bytes, {self.remaining()} left")
        chunk = self.data[self.offset : self.offset + n]
        self.offset += n
        return chunk


def _cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise ValueError(f"NatNet strings cannot contain NUL: {text!r}")
    return raw + b"\0"


def _i32(value: int) -> bytes:
    return _I32.pack(value)


# --- header ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Message:
    """One datagram: its id (int, as unknown ids must be answered too) and its payload."""

    message_id: int
    payload: bytes


def parse_message(datagram: bytes) -> Message:
    """Split a datagram into header and payload; the payload length must match the header exactly."""
    data = bytes(datagram)
    if len(data) < _HEADER.size:
        raise NatNetTruncatedError("message header", 0, f"datagram has {len(data)} bytes")
    message_id, length = _HEADER.unpack_from(data)
    if len(data) - _HEADER.size != length:
        error = NatNetTruncatedError if len(data) - _HEADER.size < length else NatNetParseError
        raise error("payload length", 2, f"header says {length} bytes, datagram carries {len(data) - 4}")
    return Message(message_id, data[_HEADER.size :])


def encode_message(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return _HEADER.pack(message_id, len(payload)) + payload


# --- handshake: NAT_CONNECT, NAT_SERVERINFO, requests, responses, echo -----------------------------------------


@dataclass(frozen=True)
class ConnectRequest:
    """NAT_CONNECT payload: `sSender` plus `sConnectionOptions` (a.4); short variants leave fields None."""

    client_name: str = "Ping"
    app_version: NatNetVersion | None = None
    natnet_version: NatNetVersion | None = None
    subscribed_data_only: bool = False
    bitstream_version: NatNetVersion | None = None
    """Bitstream the client asks for; None or 0.0.0.0 means the server's default."""


def _version_bytes(version: NatNetVersion | None) -> bytes:
    v = version or NULL_VERSION
    return _VERSION.pack(v.major, v.minor, v.revision, v.build)


def _name_field(name: str) -> bytes:
    raw = name.encode("utf-8")[:255]
    return raw + b"\0" * (256 - len(raw))


def encode_connect(request: ConnectRequest) -> bytes:
    """The 271-byte form of the OptiTrack 4.1 sample: sSender, options, one pad byte, trailing NUL."""
    return (
        _name_field(request.client_name)
        + _version_bytes(request.app_version)
        + _version_bytes(request.natnet_version)
        + bytes([1 if request.subscribed_data_only else 0])
        + _version_bytes(request.bitstream_version)
        + b"\0\0"
    )


def _read_version(r: _Reader, what: str) -> NatNetVersion:
    return NatNetVersion(*r.unpack(_VERSION, what))  # type: ignore[arg-type]


def parse_connect(payload: bytes) -> ConnectRequest:
    """Any length is accepted (servers must answer 0- to 271-byte connects); missing fields are None."""
    data = bytes(payload)
    name = data[:256].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    if len(data) < 264:
        return ConnectRequest(client_name=name)
    r = _Reader(data)
    r.offset = 256
    app, natnet = _read_version(r, "app version"), _read_version(r, "NatNet version")
    if len(data) < 269:
        return ConnectRequest(name, app, natnet)
    subscribed = data[264] != 0
    r.offset = 265
    bitstream = _read_version(r, "bitstream version")
    return ConnectRequest(name, app, natnet, subscribed, None if bitstream == NULL_VERSION else bitstream)


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO: `sSender` (264 B) or `sSender_Server` (279 B, all fields set)."""

    application_name: str
    application_version: NatNetVersion
    natnet_version: NatNetVersion
    """Bitstream version the server streams by default."""
    high_res_clock_frequency_hz: int | None = None
    """Ticks per second of the frames' hi-res stamps."""
    data_port: int | None = None
    is_multicast: bool | None = None
    multicast_group: str | None = None


def encode_server_info(info: ServerInfo) -> bytes:
    head = _name_field(info.application_name) + _version_bytes(info.application_version)
    head += _version_bytes(info.natnet_version)
    if info.high_res_clock_frequency_hz is None:
        return head
    group = bytes(int(p) for p in (info.multicast_group or "0.0.0.0").split("."))
    if len(group) != 4:
        raise ValueError(f"not an IPv4 address: {info.multicast_group!r}")
    return (
        head
        + struct.pack("<QH?", info.high_res_clock_frequency_hz, info.data_port or 0, bool(info.is_multicast))
        + group
    )


def parse_server_info(payload: bytes) -> ServerInfo:
    data = bytes(payload)
    if len(data) < 264:
        raise NatNetTruncatedError("server info", len(data), f"{len(data)} bytes, sSender needs 264")
    r = _Reader(data)
    name = data[:256].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    r.offset = 256
    app, natnet = _read_version(r, "app version"), _read_version(r, "NatNet version")
    if len(data) == 264:
        return ServerInfo(name, app, natnet)
    frequency, port, multicast = r.unpack(struct.Struct("<QH?"), "server clock and data port")
    group = ".".join(str(b) for b in r.take(4, "multicast group"))
    return ServerInfo(name, app, natnet, int(frequency), int(port), bool(multicast), group)  # type: ignore[call-overload]


def encode_request(command: str) -> bytes:
    """NAT_REQUEST payload: an ASCII command string with its NUL."""
    return _cstr(command)


def parse_request(payload: bytes) -> str:
    """The command string (a missing NUL is tolerated: some clients omit it)."""
    return bytes(payload).split(b"\0", 1)[0].decode("utf-8", errors="replace")


@dataclass(frozen=True)
class Response:
    """NAT_RESPONSE: a 4-byte payload is a result (int32 code, or float32 for FrameRate-like queries),
    anything else a string (natnetsdk `__process_message`)."""

    payload: bytes

    @property
    def code(self) -> int | None:
        return int(_I32.unpack(self.payload)[0]) if len(self.payload) == 4 else None

    @property
    def value_float32(self) -> float | None:
        return float(_F32.unpack(self.payload)[0]) if len(self.payload) == 4 else None

    @property
    def text(self) -> str | None:
        return None if len(self.payload) == 4 else parse_request(self.payload)


def encode_response_code(code: int) -> bytes:
    return _i32(code)


def encode_response_float(value: float) -> bytes:
    return _F32.pack(value)


def encode_response_text(text: str) -> bytes:
    payload = _cstr(text)
    if len(payload) == 4:  # would read as a result code: pad so it stays a string
        payload += b"\0"
    return payload


def parse_response(payload: bytes) -> Response:
    return Response(bytes(payload))


def encode_echo_response(client_stamp: int, server_ticks: int) -> bytes:
    """NAT_ECHORESPONSE (believed layout, a.2): echoed uint64 client stamp, uint64 server hi-res ticks."""
    return _U64.pack(client_stamp & 0xFFFFFFFFFFFFFFFF) + _U64.pack(server_ticks & 0xFFFFFFFFFFFFFFFF)


def parse_echo_request(payload: bytes) -> int:
    """The client's uint64 stamp (shorter payloads are zero-padded)."""
    return int(_U64.unpack((bytes(payload)[:8]).ljust(8, b"\0"))[0])


# --- NAT_FRAMEOFDATA ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotiveRigidBody:
    """One rigid body of a frame, in Motive's frame (Y up)."""

    body_id: int
    """Streaming id set in Motive."""
    position_m: Vec3
    """Motive world frame (m, Motive's default units)."""
    orientation_xyzw: Vec4
    """Body-to-Motive-world rotation, vector part first as on the wire."""
    mean_error_m: float = 0.0
    """Mean marker residual (m)."""
    params: int = 1
    """Bit 0: tracking valid (tracked this frame)."""

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & 0x01)


@dataclass(frozen=True)
class MarkerSetData:
    name: str
    positions_m: tuple[Vec3, ...]
    """Marker positions, Motive world frame (m)."""


@dataclass(frozen=True)
class LabeledMarker:
    """A labeled marker (also the layout of an asset's markers)."""

    marker_id: int
    """Motive encodes model id << 16 | marker index."""
    position_m: Vec3
    size_m: float
    params: int
    """Bit 0 occluded, 1 point-cloud solved, 2 model solved, 3 has model, 4 unlabeled, 5 active."""
    residual: float
    """Marker error residual (m per ray; the vendor sample multiplies by 1000 for mm)."""

    @property
    def model_id(self) -> int:
        return (self.marker_id & 0xFFFFFFFF) >> 16


@dataclass(frozen=True)
class SkeletonData:
    skeleton_id: int
    rigid_bodies: tuple[MotiveRigidBody, ...]


@dataclass(frozen=True)
class AssetData:
    asset_id: int
    rigid_bodies: tuple[MotiveRigidBody, ...]
    markers: tuple[LabeledMarker, ...]


@dataclass(frozen=True)
class AnalogData:
    """A force plate or a device: per channel, the samples taken during this frame."""

    device_id: int
    channels: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class MocapFrame:
    """NAT_FRAMEOFDATA, decoded. Stamps are the server's; convert them with its clock frequency."""

    frame_number: int
    rigid_bodies: tuple[MotiveRigidBody, ...] = ()
    marker_sets: tuple[MarkerSetData, ...] = ()
    unlabeled_markers_m: tuple[Vec3, ...] = ()
    """Legacy 'other' markers, Motive world frame (m)."""
    skeletons: tuple[SkeletonData, ...] = ()
    assets: tuple[AssetData, ...] = ()
    """4.1+ only (always empty below)."""
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    timecode: int = 0
    """SMPTE timecode, packed."""
    timecode_subframe: int = 0
    timestamp_s: float = 0.0
    """Motive's software time of the frame (s)."""
    mid_exposure_ticks: int = 0
    """Camera mid-exposure instant, server hi-res ticks."""
    data_received_ticks: int = 0
    """Camera data received by Motive, server hi-res ticks."""
    transmit_ticks: int = 0
    """Frame transmitted, server hi-res ticks."""
    precision_timestamp_s: int = 0
    """PTP seconds (4.1+; 0 without PTP)."""
    precision_timestamp_fraction: int = 0
    params: int = 0
    """Bit 0: Motive is recording; bit 1: tracked-model list changed (re-request MODELDEF)."""

    @property
    def models_changed(self) -> bool:
        return bool(self.params & 0x02)

    def latency_s(self, clock_frequency_hz: float) -> float:
        """Mid-exposure to transmit, inside the server (s)."""
        return (self.transmit_ticks - self.mid_exposure_ticks) / clock_frequency_hz

    def system_latency_s(self, clock_frequency_hz: float) -> float:
        """Mid-exposure to camera data received by Motive (s)."""
        return (self.data_received_ticks - self.mid_exposure_ticks) / clock_frequency_hz

    def rigid_body(self, body_id: int) -> MotiveRigidBody | None:
        return next((b for b in self.rigid_bodies if b.body_id == body_id), None)


def _read_section(r: _Reader, sized: bool, what: str, min_item: int, read: Callable[[_Reader], T]) -> tuple[T, ...]:
    n = r.count(f"{what} count", min_item)
    if not sized:
        return tuple(read(r) for _ in range(n))
    at = r.offset
    size = r.int32(f"{what} byte size")
    if not 0 <= size <= r.remaining():
        raise NatNetParseError(f"{what} byte size", at, f"{size} with {r.remaining()} bytes left")
    start = r.offset
    items = tuple(read(r) for _ in range(n))
    if r.offset - start != size:
        raise NatNetParseError(f"{what} byte size", at, f"declared {size}, items take {r.offset - start}")
    return items


def _encode_section(items: Sequence[T], sized: bool, encode: Callable[[T], bytes]) -> bytes:
    body = b"".join(encode(item) for item in items)
    return _i32(len(items)) + (_i32(len(body)) if sized else b"") + body


def _read_rigid_body(r: _Reader) -> MotiveRigidBody:
    body_id, x, y, z, qx, qy, qz, qw, error, params = r.unpack(_RIGID_BODY, "rigid body")
    return MotiveRigidBody(body_id, (x, y, z), (qx, qy, qz, qw), error, params)  # type: ignore[arg-type]


def _encode_rigid_body(b: MotiveRigidBody) -> bytes:
    return _RIGID_BODY.pack(b.body_id, *b.position_m, *b.orientation_xyzw, b.mean_error_m, b.params)


def _read_marker(r: _Reader) -> LabeledMarker:
    marker_id, x, y, z, size, params, residual = r.unpack(_MARKER, "marker")
    return LabeledMarker(marker_id, (x, y, z), size, params, residual)  # type: ignore[arg-type]


def _encode_marker(m: LabeledMarker) -> bytes:
    return _MARKER.pack(m.marker_id, *m.position_m, m.size_m, m.params, m.residual)


def _read_vec3(r: _Reader) -> Vec3:
    return r.floats(_VEC3, "marker position")  # type: ignore[return-value]


def _read_marker_set(r: _Reader) -> MarkerSetData:
    name = r.cstring("marker set name")
    return MarkerSetData(name, tuple(_read_vec3(r) for _ in range(r.count("marker set size", 12))))


def _encode_marker_set(m: MarkerSetData) -> bytes:
    return _cstr(m.name) + _i32(len(m.positions_m)) + b"".join(_VEC3.pack(*p) for p in m.positions_m)


def _read_skeleton(r: _Reader) -> SkeletonData:
    skeleton_id = r.int32("skeleton id")
    return SkeletonData(skeleton_id, tuple(_read_rigid_body(r) for _ in range(r.count("skeleton bodies", 38))))


def _encode_skeleton(s: SkeletonData) -> bytes:
    return _i32(s.skeleton_id) + _i32(len(s.rigid_bodies)) + b"".join(map(_encode_rigid_body, s.rigid_bodies))


def _read_asset(r: _Reader) -> AssetData:
    asset_id = r.int32("asset id")
    bodies = tuple(_read_rigid_body(r) for _ in range(r.count("asset bodies", 38)))
    return AssetData(asset_id, bodies, tuple(_read_marker(r) for _ in range(r.count("asset markers", 26))))


def _encode_asset(a: AssetData) -> bytes:
    bodies = _i32(len(a.rigid_bodies)) + b"".join(map(_encode_rigid_body, a.rigid_bodies))
    return _i32(a.asset_id) + bodies + _i32(len(a.markers)) + b"".join(map(_encode_marker, a.markers))


def _read_analog(r: _Reader) -> AnalogData:
    device_id = r.int32("analog device id")
    channels = []
    for _ in range(r.count("analog channels", 4)):
        n = r.count("analog samples", 4)
        channels.append(r.floats(struct.Struct(f"<{n}f"), "analog samples"))
    return AnalogData(device_id, tuple(channels))


def _encode_analog(a: AnalogData) -> bytes:
    return (
        _i32(a.device_id)
        + _i32(len(a.channels))
        + b"".join(_i32(len(c)) + struct.pack(f"<{len(c)}f", *c) for c in a.channels)
    )


def parse_frame(payload: bytes, version: NatNetVersion) -> MocapFrame:
    """Decode a NAT_FRAMEOFDATA payload streamed in `version`; the 4-byte end tag must end it exactly."""
    check_version(version)
    r, sized = _Reader(bytes(payload)), version >= V4_1
    frame_number = r.int32("frame number")
    marker_sets = _read_section(r, sized, "marker sets", 5, _read_marker_set)
    unlabeled = _read_section(r, sized, "unlabeled markers", 12, _read_vec3)
    bodies = _read_section(r, sized, "rigid bodies", 38, _read_rigid_body)
    skeletons = _read_section(r, sized, "skeletons", 8, _read_skeleton)
    assets = _read_section(r, sized, "assets", 12, _read_asset) if sized else ()
    labeled = _read_section(r, sized, "labeled markers", 26, _read_marker)
    plates = _read_section(r, sized, "force plates", 8, _read_analog)
    devices = _read_section(r, sized, "devices", 8, _read_analog)
    timecode, subframe, timestamp, mid, received, transmit = r.unpack(_SUFFIX_3, "frame suffix")
    secs, fraction = r.unpack(_PRECISION, "precision timestamp") if sized else (0, 0)
    params = r.unpack(_U16, "frame params")[0]
    if r.remaining() != 4:
        raise NatNetParseError("end-of-data tag", r.offset, f"expected 4 bytes, {r.remaining()} left")
    return MocapFrame(
        frame_number, bodies, marker_sets, unlabeled, skeletons, assets, labeled, plates, devices,
        timecode, subframe, timestamp, mid, received, transmit, secs, fraction, params,  # type: ignore[arg-type]
    )  # fmt: skip


def encode_frame(frame: MocapFrame, version: NatNetVersion) -> bytes:
    """Encode a NAT_FRAMEOFDATA payload in `version`'s layout, end tag included (assets dropped below 4.1)."""
    check_version(version)
    sized = version >= V4_1
    parts = [
        _i32(frame.frame_number),
        _encode_section(frame.marker_sets, sized, _encode_marker_set),
        _encode_section(frame.unlabeled_markers_m, sized, lambda p: _VEC3.pack(*p)),
        _encode_section(frame.rigid_bodies, sized, _encode_rigid_body),
        _encode_section(frame.skeletons, sized, _encode_skeleton),
        _encode_section(frame.assets, sized, _encode_asset) if sized else b"",
        _encode_section(frame.labeled_markers, sized, _encode_marker),
        _encode_section(frame.force_plates, sized, _encode_analog),
        _encode_section(frame.devices, sized, _encode_analog),
        _SUFFIX_3.pack(
            frame.timecode,
            frame.timecode_subframe,
            frame.timestamp_s,
            frame.mid_exposure_ticks,
            frame.data_received_ticks,
            frame.transmit_ticks,
        ),
        _PRECISION.pack(frame.precision_timestamp_s, frame.precision_timestamp_fraction) if sized else b"",
        _U16.pack(frame.params),
        _i32(0),  # end-of-data tag: libNatNet drops frames whose unpacked size misses it
    ]
    return b"".join(parts)


# --- NAT_MODELDEF ---------------------------------------------------------------------------------------------


class DescriptionType(enum.IntEnum):
    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


@dataclass(frozen=True)
class RigidBodyMarkerDescription:
    offset_m: Vec3
    """Marker position in the rigid body's frame (Motive axes, m)."""
    active_label: int = 0
    name: str | None = None
    """4.0+ only."""


@dataclass(frozen=True)
class RigidBodyDescription:
    name: str
    body_id: int
    parent_id: int = -1
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    """Offset from the parent (Motive axes, m)."""
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    orientation_xyzw: Vec4 | None = None
    """Only in 4.2+ layouts that carry it."""


@dataclass(frozen=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class SkeletonDescription:
    name: str
    skeleton_id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True)
class CameraDescription:
    name: str
    position_m: Vec3
    orientation_xyzw: Vec4


@dataclass(frozen=True)
class OpaqueDescription:
    """A description kept as bytes (force plates, devices, assets, unknown types)."""

    type_code: int
    body: bytes


Description = MarkerSetDescription | RigidBodyDescription | SkeletonDescription | CameraDescription | OpaqueDescription


@dataclass(frozen=True)
class ModelDefinitions:
    """NAT_MODELDEF: the data descriptions, in wire order."""

    descriptions: tuple[Description, ...] = ()

    @property
    def rigid_bodies(self) -> tuple[RigidBodyDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, RigidBodyDescription))

    def rigid_body_ids(self) -> dict[str, int]:
        """Rigid-body name -> streaming id (top-level rigid bodies only)."""
        return {d.name: d.body_id for d in self.rigid_bodies}


def _read_rb_description(r: _Reader, version: NatNetVersion, with_orientation: bool) -> RigidBodyDescription:
    name = r.cstring("rigid body name")
    body_id, parent_id = r.unpack(struct.Struct("<ii"), "rigid body ids")
    offset = r.floats(_VEC3, "rigid body offset")
    orientation = r.floats(_VEC4, "rigid body orientation") if with_orientation else None
    n = r.count("rigid body markers", 16)
    offsets = [r.floats(_VEC3, "marker offset") for _ in range(n)]
    labels = [r.int32("marker active label") for _ in range(n)]
    names = [r.cstring("marker name") for _ in range(n)] if version >= V4_0 else [None] * n
    markers = tuple(RigidBodyMarkerDescription(o, lab, nm) for o, lab, nm in zip(offsets, labels, names, strict=True))  # type: ignore[arg-type]
    return RigidBodyDescription(name, body_id, parent_id, offset, markers, orientation)  # type: ignore[arg-type]


def _encode_rb_description(d: RigidBodyDescription, version: NatNetVersion) -> bytes:
    out = _cstr(d.name) + struct.pack("<ii", d.body_id, d.parent_id) + _VEC3.pack(*d.offset_m)
    if version >= V4_2:
        out += _VEC4.pack(*(d.orientation_xyzw or (0.0, 0.0, 0.0, 1.0)))
    out += _i32(len(d.markers)) + b"".join(_VEC3.pack(*m.offset_m) for m in d.markers)
    out += b"".join(_i32(m.active_label) for m in d.markers)
    if version >= V4_0:
        out += b"".join(_cstr(m.name or "") for m in d.markers)
    return out


def _read_skeleton_description(r: _Reader, version: NatNetVersion, with_orientation: bool) -> SkeletonDescription:
    name = r.cstring("skeleton name")
    skeleton_id = r.int32("skeleton id")
    n = r.count("skeleton bodies", 25)
    return SkeletonDescription(
        name, skeleton_id, tuple(_read_rb_description(r, version, with_orientation) for _ in range(n))
    )


def _skip_force_plate(r: _Reader) -> None:
    """Pre-4.1 descriptions carry no size: walk the vendor sample's layout (corners as 4 x 3 floats)."""
    r.int32("force plate id")
    r.cstring("force plate serial")
    r.take(4 * (2 + 3 + 144 + 12) + 8, "force plate geometry")
    for _ in range(r.count("force plate channels", 1)):
        r.cstring("force plate channel name")


def _skip_device(r: _Reader) -> None:
    r.int32("device id")
    r.cstring("device name")
    r.cstring("device serial")
    r.take(8, "device types")
    for _ in range(r.count("device channels", 1)):
        r.cstring("device channel name")


def _read_description(r: _Reader, type_code: int, version: NatNetVersion, end: int | None) -> Description:
    start = r.offset
    if type_code == DescriptionType.MARKER_SET:
        name = r.cstring("marker set name")
        return MarkerSetDescription(name, tuple(r.cstring("marker name") for _ in range(r.count("marker names", 1))))
    if type_code == DescriptionType.CAMERA:
        name = r.cstring("camera name")
        return CameraDescription(name, r.floats(_VEC3, "camera position"), r.floats(_VEC4, "camera orientation"))  # type: ignore[arg-type]
    if type_code in (DescriptionType.RIGID_BODY, DescriptionType.SKELETON):
        read = _read_rb_description if type_code == DescriptionType.RIGID_BODY else _read_skeleton_description
        if version < V4_2 or end is None:
            return read(r, version, False)
        for with_orientation in (True, False):  # 4.2+: which layout fits the declared size
            r.offset = start
            try:
                description = read(r, version, with_orientation)
            except NatNetParseError:
                continue
            if r.offset == end:
                return description
        raise NatNetParseError("rigid body description", start, "fits its declared size in no known layout")
    if end is not None:
        return OpaqueDescription(type_code, r.take(end - start, "description body"))
    if type_code == DescriptionType.FORCE_PLATE:
        _skip_force_plate(r)
    elif type_code == DescriptionType.DEVICE:
        _skip_device(r)
    else:
        raise NatNetParseError("description type", start - 4, f"unknown type {type_code} without a size")
    return OpaqueDescription(type_code, r.data[start : r.offset])


def parse_modeldef(payload: bytes, version: NatNetVersion) -> ModelDefinitions:
    check_version(version)
    r, sized = _Reader(bytes(payload)), version >= V4_1
    descriptions = []
    for _ in range(r.count("description count", 8)):
        type_code = r.int32("description type")
        end = None
        if sized:
            at = r.offset
            size = r.int32("description size")
            if not 0 <= size <= r.remaining():
                raise NatNetParseError("description size", at, f"{size} with {r.remaining()} bytes left")
            end = r.offset + size
        descriptions.append(_read_description(r, type_code, version, end))
        if end is not None and r.offset != end:
            raise NatNetParseError("description size", end, f"description ended at byte {r.offset}")
    if r.remaining():
        raise NatNetParseError("model definitions", r.offset, f"{r.remaining()} bytes after the last description")
    return ModelDefinitions(tuple(descriptions))


def _encode_description(d: Description, version: NatNetVersion) -> tuple[int, bytes]:
    if isinstance(d, RigidBodyDescription):
        return DescriptionType.RIGID_BODY, _encode_rb_description(d, version)
    if isinstance(d, MarkerSetDescription):
        return DescriptionType.MARKER_SET, _cstr(d.name) + _i32(len(d.marker_names)) + b"".join(
            map(_cstr, d.marker_names)
        )
    if isinstance(d, SkeletonDescription):
        bodies = b"".join(_encode_rb_description(b, version) for b in d.rigid_bodies)
        return DescriptionType.SKELETON, _cstr(d.name) + _i32(d.skeleton_id) + _i32(len(d.rigid_bodies)) + bodies
    if isinstance(d, CameraDescription):
        return DescriptionType.CAMERA, _cstr(d.name) + _VEC3.pack(*d.position_m) + _VEC4.pack(*d.orientation_xyzw)
    return d.type_code, d.body


def encode_modeldef(definitions: ModelDefinitions, version: NatNetVersion) -> bytes:
    check_version(version)
    out = [_i32(len(definitions.descriptions))]
    for d in definitions.descriptions:
        type_code, body = _encode_description(d, version)
        out.append(_i32(type_code) + (_i32(len(body)) if version >= V4_1 else b"") + body)
    return b"".join(out)


# --- Motive Y-up <-> project frame --------------------------------------------------------------------------


@dataclass(frozen=True)
class MotiveAxes:
    """Where Motive's world axes point in the project world frame: `p_project = R @ p_motive`.

    The rigid body's own axes are assumed to follow the same convention (Motive creates a body with its axes
    aligned to the world), so orientations convert as `R_body = R @ R_body_motive @ R.T`, i.e. the quaternion's
    vector part is rotated by R and w is kept. If a body was defined with other axes, compose a fixed body
    rotation after this conversion.
    """

    rotation: tuple[Vec3, Vec3, Vec3]
    """Rows of R (project from Motive); must be a proper rotation."""

    def __post_init__(self) -> None:
        m = np.array(self.rotation, dtype=float)
        if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-9) or np.linalg.det(m) < 0.0:
            raise ValueError(f"MotiveAxes.rotation must be a proper 3x3 rotation, got {self.rotation!r}")

    @property
    def matrix(self) -> np.ndarray:
        return np.array(self.rotation, dtype=float)


MOTIVE_Y_UP = MotiveAxes(((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)))
"""Default: Motive's Y-up streaming with the calibration square laid so that Motive +x points forward
(towards the wall, project +x) and Motive +z to the right; then project (x, y, z) = (x_m, -z_m, y_m) and
q = (w, qx, -qz, qy) (a.9, PX4's documented OptiTrack mapping expressed in x-forward, y-left, z-up)."""


def position_from_motive(position_m: npt.ArrayLike, axes: MotiveAxes = MOTIVE_Y_UP) -> np.ndarray:
    return axes.matrix @ np.asarray(position_m, dtype=float)


def position_to_motive(position_m: npt.ArrayLike, axes: MotiveAxes = MOTIVE_Y_UP) -> np.ndarray:
    return axes.matrix.T @ np.asarray(position_m, dtype=float)


def quaternion_from_motive(orientation_xyzw: npt.ArrayLike, axes: MotiveAxes = MOTIVE_Y_UP) -> np.ndarray:
    """Motive (x, y, z, w) -> project (w, x, y, z)."""
    qx, qy, qz, qw = np.asarray(orientation_xyzw, dtype=float).tolist()
    return np.concatenate(([qw], axes.matrix @ np.array([qx, qy, qz])))


def quaternion_to_motive(quaternion_wxyz: npt.ArrayLike, axes: MotiveAxes = MOTIVE_Y_UP) -> np.ndarray:
    """Project (w, x, y, z) -> Motive (x, y, z, w)."""
    q = np.asarray(quaternion_wxyz, dtype=float)
    return np.concatenate((axes.matrix.T @ q[1:4], [q[0]]))


@dataclass(frozen=True)
class RigidBodyPose:
    """A rigid body's pose in the project frame, stamped on the client's monotonic clock."""

    body_id: int
    frame_number: int
    capture_time_s: float
    """Estimated camera mid-exposure instant, client monotonic clock (s)."""
    receive_time_s: float
    """When the datagram was received, client monotonic clock (s)."""
    position_m: np.ndarray
    """Body origin, project world frame (x forward, y left, z up) (m)."""
    quaternion_wxyz: np.ndarray
    """Unit quaternion rotating body vectors into the project world frame."""
    tracking_valid: bool
    mean_error_m: float
    reacquired: bool = False
    """On a track the client took up after a jump persisted (`RigidBodyTracker`): continuous since, but not
    with the track before it, so nothing says whose body it is (a refit or another asset under our label
    looks the same). Never forwarded to the autopilot as vision while it flies."""


def pose_from_motive(
    body: MotiveRigidBody,
    frame_number: int,
    capture_time_s: float,
    receive_time_s: float,
    axes: MotiveAxes = MOTIVE_Y_UP,
) -> RigidBodyPose:
    """Convert one wire rigid body to the project frame (quaternion normalised)."""
    q = quaternion_from_motive(body.orientation_xyzw, axes)
    norm = float(np.linalg.norm(q))
    return RigidBodyPose(
        body.body_id, frame_number, capture_time_s, receive_time_s, position_from_motive(body.position_m, axes),
        q / norm if norm > 0.0 else q, body.tracking_valid, body.mean_error_m,
    )  # fmt: skip
