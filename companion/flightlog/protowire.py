"""Decode protobuf messages with the FileDescriptorSet an MCAP schema record carries.

Why by hand: the `protobuf` package is not a dependency of the project (the foxglove SDK encodes in
Rust and ships no Python decoder), and the reader must not depend on the writer's library. The wire
format is small (varints, fixed 32/64-bit values, length-delimited fields) and the log itself carries
the message definitions, so no field number is hard-coded here except those of descriptor.proto.

Decoded messages are dicts keyed by field name; absent scalar fields take their proto3 default, an
absent sub-message is None, repeated fields are lists, enums their integer values.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

# descriptor.proto field numbers (FileDescriptorSet, FileDescriptorProto, DescriptorProto,
# FieldDescriptorProto).
_SET_FILE = 1
_FILE_PACKAGE, _FILE_MESSAGE = 2, 4
_MSG_NAME, _MSG_FIELD, _MSG_NESTED = 1, 2, 3
_FIELD_NAME, _FIELD_NUMBER, _FIELD_LABEL, _FIELD_TYPE, _FIELD_TYPE_NAME = 1, 3, 4, 5, 6
_LABEL_REPEATED = 3

# FieldDescriptorProto.Type
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _FIXED64, _FIXED32, _BOOL, _STRING = 1, 2, 3, 4, 5, 6, 7, 8, 9
_GROUP, _MESSAGE, _BYTES, _UINT32, _ENUM, _SFIXED32, _SFIXED64, _SINT32, _SINT64 = 10, 11, 12, 13, 14, 15, 16, 17, 18
_VARINT_TYPES = {_INT64, _UINT64, _INT32, _BOOL, _UINT32, _ENUM, _SINT32, _SINT64}
_FIXED_FORMATS = {_DOUBLE: "<d", _FLOAT: "<f", _FIXED64: "<Q", _FIXED32: "<I", _SFIXED32: "<i", _SFIXED64: "<q"}
_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


class ProtobufError(ValueError):
    """Malformed protobuf bytes or descriptor."""


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    result, shift = 0, 0
    while True:
        if pos >= len(data):
            raise ProtobufError("truncated varint")
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ProtobufError("varint longer than 10 bytes")


def fields(data: bytes) -> Iterator[tuple[int, int, int | bytes]]:
    """(field number, wire type, value) of each field on the wire: an int, or bytes for fixed and
    length-delimited values."""
    pos = 0
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise ProtobufError("field number 0")
        value: int | bytes
        if wire == _WIRE_VARINT:
            value, pos = _varint(data, pos)
        elif wire in (_WIRE_I64, _WIRE_I32):
            size = 8 if wire == _WIRE_I64 else 4
            value, pos = data[pos : pos + size], pos + size
        elif wire == _WIRE_LEN:
            size, pos = _varint(data, pos)
            value, pos = data[pos : pos + size], pos + size
        else:
            raise ProtobufError(f"unsupported wire type {wire}")
        if pos > len(data):
            raise ProtobufError("truncated field")
        yield number, wire, value


@dataclass(frozen=True)
class Field:
    name: str
    number: int
    type: int
    repeated: bool
    type_name: str
    """Fully qualified message type (".foxglove.Vector3") for message fields."""


def _field(data: bytes) -> Field:
    name, number, label, kind, type_name = "", 0, 1, 0, ""
    for num, _, value in fields(data):
        if num == _FIELD_NAME and isinstance(value, bytes):
            name = value.decode("utf-8")
        elif num == _FIELD_NUMBER and isinstance(value, int):
            number = value
        elif num == _FIELD_LABEL and isinstance(value, int):
            label = value
        elif num == _FIELD_TYPE and isinstance(value, int):
            kind = value
        elif num == _FIELD_TYPE_NAME and isinstance(value, bytes):
            type_name = value.decode("utf-8")
    if kind == _GROUP or kind == 0 or number == 0:
        raise ProtobufError(f"unsupported field {name!r} (type {kind}, number {number})")
    return Field(name, number, kind, label == _LABEL_REPEATED, type_name)


class Descriptors:
    """The message types of one FileDescriptorSet, by fully qualified name."""

    def __init__(self, file_descriptor_set: bytes) -> None:
        self.messages: dict[str, dict[int, Field]] = {}
        for num, _, file in fields(file_descriptor_set):
            if num == _SET_FILE and isinstance(file, bytes):
                self._file(file)

    def _file(self, data: bytes) -> None:
        package = ""
        messages = []
        for num, _, value in fields(data):
            if num == _FILE_PACKAGE and isinstance(value, bytes):
                package = value.decode("utf-8")
            elif num == _FILE_MESSAGE and isinstance(value, bytes):
                messages.append(value)
        for message in messages:
            self._message(f".{package}" if package else "", message)

    def _message(self, scope: str, data: bytes) -> None:
        name, message_fields, nested = "", {}, []
        for num, _, value in fields(data):
            if not isinstance(value, bytes):
                continue
            if num == _MSG_NAME:
                name = value.decode("utf-8")
            elif num == _MSG_FIELD:
                f = _field(value)
                message_fields[f.number] = f
            elif num == _MSG_NESTED:
                nested.append(value)
        full = f"{scope}.{name}"
        self.messages[full] = message_fields
        for child in nested:
            self._message(full, child)

    def decode(self, type_name: str, data: bytes) -> dict[str, Any]:
        """Decode `data` as the message `type_name` ("foxglove.Log" or ".foxglove.Log")."""
        full = type_name if type_name.startswith(".") else f".{type_name}"
        try:
            message_fields = self.messages[full]
        except KeyError:
            raise ProtobufError(f"schema has no message {type_name!r}") from None
        out: dict[str, Any] = {f.name: [] if f.repeated else _default(f) for f in message_fields.values()}
        for number, wire, value in fields(data):
            f = message_fields.get(number)
            if f is None:
                continue  # unknown fields are skipped, as protobuf does
            values = self._values(f, wire, value)
            if f.repeated:
                out[f.name].extend(values)
            elif values:
                out[f.name] = values[-1]  # the last one wins, as protobuf does
        return out

    def _values(self, f: Field, wire: int, value: int | bytes) -> list[Any]:
        if f.type == _MESSAGE:
            if wire != _WIRE_LEN or not isinstance(value, bytes):
                raise ProtobufError(f"field {f.name!r}: a message needs a length-delimited value")
            return [self.decode(f.type_name, value)]
        if f.type in (_STRING, _BYTES):
            if wire != _WIRE_LEN or not isinstance(value, bytes):
                raise ProtobufError(f"field {f.name!r}: expected a length-delimited value")
            return [value.decode("utf-8") if f.type == _STRING else bytes(value)]
        if wire == _WIRE_LEN and isinstance(value, bytes):  # a packed repeated scalar
            return _packed(f, value)
        return [_scalar(f, wire, value)]


def _default(f: Field) -> Any:
    if f.type == _MESSAGE:
        return None
    if f.type == _STRING:
        return ""
    if f.type == _BYTES:
        return b""
    if f.type == _BOOL:
        return False
    return 0.0 if f.type in (_DOUBLE, _FLOAT) else 0


def _scalar(f: Field, wire: int, value: int | bytes) -> Any:
    if f.type in _VARINT_TYPES:
        if wire != _WIRE_VARINT or not isinstance(value, int):
            raise ProtobufError(f"field {f.name!r}: expected a varint")
        return _from_varint(f.type, value)
    fmt = _FIXED_FORMATS.get(f.type)
    if fmt is None or not isinstance(value, bytes) or len(value) != struct.calcsize(fmt):
        raise ProtobufError(f"field {f.name!r}: wire type {wire} does not fit type {f.type}")
    return struct.unpack(fmt, value)[0]


def _from_varint(kind: int, value: int) -> Any:
    if kind == _BOOL:
        return value != 0
    if kind in (_SINT32, _SINT64):
        return (value >> 1) ^ -(value & 1)  # zigzag
    if kind in (_INT64, _INT32, _ENUM) and value >= 1 << 63:
        return value - (1 << 64)  # negative numbers are sign-extended to 64 bits
    if kind == _UINT32:
        return value & 0xFFFFFFFF
    return value


def _packed(f: Field, data: bytes) -> list[Any]:
    if f.type in _VARINT_TYPES:
        out, pos = [], 0
        while pos < len(data):
            value, pos = _varint(data, pos)
            out.append(_from_varint(f.type, value))
        return out
    fmt = _FIXED_FORMATS.get(f.type)
    if fmt is None:
        raise ProtobufError(f"field {f.name!r}: type {f.type} cannot be packed")
    size = struct.calcsize(fmt)
    if len(data) % size:
        raise ProtobufError(f"field {f.name!r}: packed length {len(data)} is not a multiple of {size}")
    return [v[0] for v in struct.iter_unpack(fmt, data)]
