"""Dynamixel Protocol 2.0 codec and the XM430-W350 control table: pure functions, no I/O.

Packet layout (protocols.md b.1): ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H``; a
status packet has INST 0x55 followed by an error byte. LEN counts the bytes after itself, stuffed. The
CRC-16 (polynomial 0x8005, CRC-16/BUYPASS) covers the whole stuffed packet up to the last parameter.
Byte stuffing inserts an ``FD`` after every ``FF FF FD`` inside instruction+parameters, so the header
never appears in the body.

Everything here is shared by the driver (addresses, units, error decoding) and the servo-bus emulator
(framing, encoding, decoding). Conversions take the servo's numbers (counts per revolution, current
unit) as arguments: the robot description holds them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

from drivers.errors import ParseError

HEADER = b"\xff\xff\xfd\x00"
_HEADER3 = b"\xff\xff\xfd"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
STATUS_INSTRUCTION = 0x55
# Largest LEN accepted: the SDK's packet buffers are 1024 bytes; nothing on this bus needs more.
MAX_LENGTH_FIELD = 1024
_PREFIX_SIZE = 7  # header (4) + ID + LEN (2)
_CRC_SIZE = 2


class Instruction(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ErrorCode(IntEnum):
    """Bits 6-0 of a status packet's error byte (protocols.md b.5)."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


ALERT_BIT = 0x80


# --- errors ---------------------------------------------------------------------------------------


class DynamixelParseError(ParseError):
    """Bytes do not form a valid Protocol 2.0 packet."""


class BadHeaderError(DynamixelParseError):
    """The packet does not start with FF FF FD 00."""


class TruncatedPacketError(DynamixelParseError):
    """The packet ends before the length field says it should."""


class BadLengthError(DynamixelParseError):
    """The length field is impossible, or bytes follow the end of the packet."""


class BadCrcError(DynamixelParseError):
    """The CRC does not match the packet."""


class BadStuffingError(DynamixelParseError):
    """FF FF FD inside the body is not followed by the stuffing byte FD."""


class BadIdError(DynamixelParseError):
    """The ID is not a device ID (0-252), or broadcast where broadcast is not allowed."""


class NotStatusError(DynamixelParseError):
    """A status packet was expected but the instruction byte is not 0x55."""


# --- CRC and stuffing -----------------------------------------------------------------------------


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16 of Protocol 2.0 (poly 0x8005, init 0, no reflection, no final XOR), continuing from `crc`."""
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def stuff(body: bytes) -> bytes:
    """Insert FD after every FF FF FD in an instruction+parameters body."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if out[-3:] == _HEADER3:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes, *, strict: bool = True) -> bytes:
    """Remove the stuffing byte after every FF FF FD. Where it is missing, `strict` raises
    `BadStuffingError`; otherwise the bytes are kept as they are (what a servo does, and what the SDK's
    own unstuffing does)."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if out[-3:] == _HEADER3:
            if i + 1 < len(body) and body[i + 1] == 0xFD:
                i += 1  # skip the stuffing byte
            elif strict:
                raise BadStuffingError(f"FF FF FD at body offset {i - 2} is not followed by FD")
        i += 1
    return bytes(out)


# --- packets --------------------------------------------------------------------------------------


def encode_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete packet: header, ID, LEN, stuffed instruction+parameters, CRC."""
    if not 0 <= servo_id <= 0xFE:
        raise ValueError(f"servo id {servo_id} outside 0-254")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + _CRC_SIZE
    if length > MAX_LENGTH_FIELD:
        raise ValueError(f"packet body of {length} bytes exceeds {MAX_LENGTH_FIELD}")
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def _split_frame(frame: bytes | bytearray, min_length: int, strict_stuffing: bool = True) -> tuple[int, bytes]:
    """Validate framing and CRC of one complete packet; return (id, unstuffed body)."""
    frame = bytes(frame)
    if len(frame) < len(HEADER):
        if HEADER.startswith(frame):
            raise TruncatedPacketError(f"{len(frame)} bytes end inside the header")
        raise BadHeaderError(f"expected header FF FF FD 00, got {frame.hex(' ')}")
    if frame[:4] != HEADER:
        raise BadHeaderError(f"expected header FF FF FD 00, got {frame[:4].hex(' ')}")
    if len(frame) < _PREFIX_SIZE:
        raise TruncatedPacketError(f"{len(frame)} bytes end before the length field")
    length = frame[5] | (frame[6] << 8)
    if not min_length <= length <= MAX_LENGTH_FIELD:
        raise BadLengthError(f"length field {length} outside {min_length}-{MAX_LENGTH_FIELD}")
    total = _PREFIX_SIZE + length
    if len(frame) < total:
        raise TruncatedPacketError(f"{len(frame)} bytes, the length field needs {total}")
    if len(frame) > total:
        raise BadLengthError(f"{len(frame) - total} bytes after the end of the packet")
    crc = frame[-2] | (frame[-1] << 8)
    expected = crc16(frame[:-2])
    if crc != expected:
        raise BadCrcError(f"CRC {crc:#06x}, computed {expected:#06x}")
    return frame[4], unstuff(frame[_PREFIX_SIZE:-2], strict=strict_stuffing)


@dataclass(frozen=True)
class InstructionPacket:
    """One instruction from the host."""

    servo_id: int
    """Addressed device, or `BROADCAST_ID`."""
    instruction: int
    """Instruction code (`Instruction` for the known ones)."""
    params: bytes
    """Parameters, unstuffed."""

    def to_bytes(self) -> bytes:
        return encode_packet(self.servo_id, self.instruction, self.params)


def parse_instruction(frame: bytes | bytearray, *, strict_stuffing: bool = True) -> InstructionPacket:
    """Parse exactly one instruction packet (header to CRC). Raises a `DynamixelParseError` subclass.

    dynamixel-sdk 4.1.0 sends instruction packets unstuffed (`txPacket` drops the stuffed copy that
    `addStuffing` returns), so a receiver that must accept the real SDK passes `strict_stuffing=False`.
    """
    servo_id, body = _split_frame(frame, min_length=3, strict_stuffing=strict_stuffing)
    if servo_id > MAX_ID and servo_id != BROADCAST_ID:
        raise BadIdError(f"instruction for id {servo_id}")
    return InstructionPacket(servo_id=servo_id, instruction=body[0], params=body[1:])


@dataclass(frozen=True)
class StatusError:
    """The error byte of a status packet, decoded."""

    alert: bool
    """Bit 7: the device has a hardware error (read Hardware Error Status, address 70)."""
    code: int
    """Bits 6-0: the error number; `ErrorCode` for the documented ones (0 = no error)."""

    @classmethod
    def from_byte(cls, byte: int) -> StatusError:
        return cls(alert=bool(byte & ALERT_BIT), code=byte & 0x7F)

    def to_byte(self) -> int:
        return (ALERT_BIT if self.alert else 0) | (self.code & 0x7F)

    @property
    def kind(self) -> ErrorCode | None:
        """The documented meaning of `code`, or None for an undocumented number."""
        try:
            return ErrorCode(self.code)
        except ValueError:
            return None

    @property
    def ok(self) -> bool:
        """The instruction was processed (the alert bit alone does not make it fail)."""
        return self.code == ErrorCode.NONE

    def __str__(self) -> str:
        name = self.kind.name if self.kind is not None else f"undocumented {self.code}"
        return f"{name}{' +ALERT' if self.alert else ''}"


NO_ERROR = StatusError(alert=False, code=ErrorCode.NONE)


@dataclass(frozen=True)
class StatusPacket:
    """One status packet from a device."""

    servo_id: int
    """Answering device (0-252)."""
    error: StatusError
    """Decoded error byte."""
    params: bytes
    """Parameters, unstuffed (for READ: the data; for PING: model number LE + firmware version)."""

    def to_bytes(self) -> bytes:
        return encode_status(self.servo_id, self.error.to_byte(), self.params)


def encode_status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet from device `servo_id` with raw error byte `error`."""
    if not 0 <= servo_id <= MAX_ID:
        raise ValueError(f"status from id {servo_id}: devices are 0-252")
    return encode_packet(servo_id, STATUS_INSTRUCTION, bytes([error & 0xFF]) + bytes(params))


def parse_status(frame: bytes | bytearray) -> StatusPacket:
    """Parse exactly one status packet (header to CRC). Raises a `DynamixelParseError` subclass."""
    servo_id, body = _split_frame(frame, min_length=4)
    if servo_id > MAX_ID:
        raise BadIdError(f"status packet from id {servo_id}")
    if body[0] != STATUS_INSTRUCTION:
        raise NotStatusError(f"instruction byte {body[0]:#04x}, a status packet has 0x55")
    if len(body) < 2:
        raise BadLengthError("status packet without an error byte")
    return StatusPacket(servo_id=servo_id, error=StatusError.from_byte(body[1]), params=body[2:])


def encode_ping(servo_id: int) -> bytes:
    return encode_packet(servo_id, Instruction.PING)


def encode_read(servo_id: int, address: int, length: int) -> bytes:
    return encode_packet(servo_id, Instruction.READ, _u16(address) + _u16(length))


def encode_write(servo_id: int, address: int, data: bytes) -> bytes:
    return encode_packet(servo_id, Instruction.WRITE, _u16(address) + bytes(data))


def encode_sync_read(address: int, length: int, servo_ids: Sequence[int]) -> bytes:
    return encode_packet(BROADCAST_ID, Instruction.SYNC_READ, _u16(address) + _u16(length) + bytes(servo_ids))


def encode_sync_write(address: int, length: int, data_by_id: Mapping[int, bytes]) -> bytes:
    """SYNC WRITE of `length` bytes at `address`, one block per device (in mapping order)."""
    params = bytearray(_u16(address) + _u16(length))
    for servo_id, data in data_by_id.items():
        if len(data) != length:
            raise ValueError(f"sync write to id {servo_id}: {len(data)} bytes, expected {length}")
        params.append(servo_id)
        params.extend(data)
    return encode_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def encode_bulk_read(requests: Iterable[tuple[int, int, int]]) -> bytes:
    """BULK READ of (servo_id, address, length) triples."""
    params = bytearray()
    for servo_id, address, length in requests:
        params.append(servo_id)
        params.extend(_u16(address) + _u16(length))
    return encode_packet(BROADCAST_ID, Instruction.BULK_READ, bytes(params))


def encode_reboot(servo_id: int) -> bytes:
    return encode_packet(servo_id, Instruction.REBOOT)


def encode_factory_reset(servo_id: int, option: int) -> bytes:
    """option 0xFF resets everything, 0x01 all but the ID, 0x02 all but the ID and baud rate."""
    return encode_packet(servo_id, Instruction.FACTORY_RESET, bytes([option]))


def _u16(value: int) -> bytes:
    return int(value).to_bytes(2, "little")


class FrameReader:
    """Cuts a byte stream into packets whose header, length and CRC are valid.

    Garbage between packets is skipped; a candidate whose length or CRC is wrong loses only its first
    byte, so a real packet starting inside it is still found. Frames come out still stuffed; pass them
    to `parse_instruction` or `parse_status`.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.dropped_bytes = 0
        """Bytes discarded while resynchronising (garbage, bad CRC, impossible length)."""

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buffer)

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes from the stream; return the complete packets now available, in order."""
        self._buffer.extend(data)
        frames: list[bytes] = []
        while (frame := self._next_frame()) is not None:
            frames.append(frame)
        return frames

    def resync(self) -> list[bytes]:
        """Give up on the partial packet at the front (its rest never came) and rescan what follows."""
        if self._buffer:
            self._drop(1)
        return self.feed(b"")

    def _drop(self, count: int) -> None:
        del self._buffer[:count]
        self.dropped_bytes += count

    def _next_frame(self) -> bytes | None:
        buf = self._buffer
        while True:
            start = buf.find(_HEADER3)
            if start < 0:
                # Keep a trailing FF or FF FF: it may be the start of the next header.
                keep = 2 if buf.endswith(b"\xff\xff") else 1 if buf.endswith(b"\xff") else 0
                self._drop(len(buf) - keep)
                return None
            self._drop(start)
            if len(buf) < _PREFIX_SIZE:
                return None
            length = buf[5] | (buf[6] << 8)
            if buf[3] != 0x00 or not 3 <= length <= MAX_LENGTH_FIELD:
                self._drop(1)
                continue
            total = _PREFIX_SIZE + length
            if len(buf) < total:
                return None
            if crc16(buf[: total - 2]) != buf[total - 2] | (buf[total - 1] << 8):
                self._drop(1)
                continue
            frame = bytes(buf[:total])
            del buf[:total]
            return frame


# --- XM430-W350 control table (protocols.md b.6, e-Manual xm430-w350) -----------------------------

CONTROL_TABLE_SIZE = 662
EEPROM_END = 64
"""Addresses below this are EEPROM: writable only while Torque Enable is 0."""


@dataclass(frozen=True)
class Register:
    """One control-table item."""

    name: str
    address: int
    size: int
    """Bytes (1, 2 or 4)."""
    default: int = 0
    """Value after a factory reset (EEPROM) or a power-up/reboot (RAM)."""
    signed: bool = False
    writable: bool = True
    min_value: int | None = None
    max_value: int | None = None

    @property
    def eeprom(self) -> bool:
        return self.address < EEPROM_END

    @property
    def end(self) -> int:
        return self.address + self.size

    def encode(self, value: int) -> bytes:
        return int(value).to_bytes(self.size, "little", signed=self.signed)

    def decode(self, data: bytes | bytearray) -> int:
        """Value of this register from `size` bytes (little-endian)."""
        return int.from_bytes(bytes(data[: self.size]), "little", signed=self.signed)

    def decode_at(self, data: bytes | bytearray, start_address: int) -> int:
        """Value of this register inside a block read from `start_address`."""
        offset = self.address - start_address
        if offset < 0 or offset + self.size > len(data):
            raise ValueError(f"{self.name} ({self.address}, {self.size}) is not inside the block at {start_address}")
        return self.decode(data[offset : offset + self.size])


def _ro(name: str, address: int, size: int, default: int = 0, signed: bool = False) -> Register:
    return Register(name, address, size, default, signed=signed, writable=False)


MODEL_NUMBER = _ro("model_number", 0, 2, 1020)
MODEL_INFORMATION = _ro("model_information", 2, 4)
FIRMWARE_VERSION = _ro("firmware_version", 6, 1, 48)
ID = Register("id", 7, 1, 1, max_value=MAX_ID)
BAUD_RATE = Register("baud_rate", 8, 1, 1, max_value=7)
RETURN_DELAY_TIME = Register("return_delay_time", 9, 1, 250, max_value=254)
DRIVE_MODE = Register("drive_mode", 10, 1, 0, max_value=0x0D)
OPERATING_MODE = Register("operating_mode", 11, 1, 3)
SECONDARY_ID = Register("secondary_id", 12, 1, 255)
PROTOCOL_TYPE = Register("protocol_type", 13, 1, 2, min_value=1, max_value=2)
HOMING_OFFSET = Register("homing_offset", 20, 4, 0, signed=True, min_value=-1_044_479, max_value=1_044_479)
MOVING_THRESHOLD = Register("moving_threshold", 24, 4, 10, max_value=1023)
TEMPERATURE_LIMIT = Register("temperature_limit", 31, 1, 80, max_value=100)
MAX_VOLTAGE_LIMIT = Register("max_voltage_limit", 32, 2, 160, min_value=95, max_value=160)
MIN_VOLTAGE_LIMIT = Register("min_voltage_limit", 34, 2, 95, min_value=95, max_value=160)
PWM_LIMIT = Register("pwm_limit", 36, 2, 885, max_value=885)
CURRENT_LIMIT = Register("current_limit", 38, 2, 1193, max_value=1193)
ACCELERATION_LIMIT = Register("acceleration_limit", 40, 4, 32767, max_value=32767)
VELOCITY_LIMIT = Register("velocity_limit", 44, 4, 350, max_value=1023)
MAX_POSITION_LIMIT = Register("max_position_limit", 48, 4, 4095, max_value=4095)
MIN_POSITION_LIMIT = Register("min_position_limit", 52, 4, 0, max_value=4095)
SHUTDOWN = Register("shutdown", 63, 1, 0x34)
TORQUE_ENABLE = Register("torque_enable", 64, 1, 0, max_value=1)
LED = Register("led", 65, 1, 0, max_value=1)
STATUS_RETURN_LEVEL = Register("status_return_level", 68, 1, 2, max_value=2)
REGISTERED_INSTRUCTION = _ro("registered_instruction", 69, 1)
HARDWARE_ERROR_STATUS = _ro("hardware_error_status", 70, 1)
VELOCITY_I_GAIN = Register("velocity_i_gain", 76, 2, 1920, max_value=16383)
VELOCITY_P_GAIN = Register("velocity_p_gain", 78, 2, 100, max_value=16383)
POSITION_D_GAIN = Register("position_d_gain", 80, 2, 0, max_value=16383)
POSITION_I_GAIN = Register("position_i_gain", 82, 2, 0, max_value=16383)
POSITION_P_GAIN = Register("position_p_gain", 84, 2, 800, max_value=16383)
FEEDFORWARD_2ND_GAIN = Register("feedforward_2nd_gain", 88, 2, 0, max_value=16383)
FEEDFORWARD_1ST_GAIN = Register("feedforward_1st_gain", 90, 2, 0, max_value=16383)
BUS_WATCHDOG = Register("bus_watchdog", 98, 1, 0, signed=True, min_value=0, max_value=127)
"""Units of 20 ms; 0 off (and clears a watchdog error); -1 when it has fired."""
GOAL_PWM = Register("goal_pwm", 100, 2, 885, signed=True)
GOAL_CURRENT = Register("goal_current", 102, 2, 1193, signed=True)
"""Reset to Current Limit by a mode change or reboot: write 0 before enabling torque."""
GOAL_VELOCITY = Register("goal_velocity", 104, 4, 0, signed=True)
PROFILE_ACCELERATION = Register("profile_acceleration", 108, 4, 0, max_value=32767)
PROFILE_VELOCITY = Register("profile_velocity", 112, 4, 0, max_value=32767)
GOAL_POSITION = Register("goal_position", 116, 4, 0, signed=True, min_value=-1_048_575, max_value=1_048_575)
REALTIME_TICK = _ro("realtime_tick", 120, 2)
MOVING = _ro("moving", 122, 1)
MOVING_STATUS = _ro("moving_status", 123, 1)
PRESENT_PWM = _ro("present_pwm", 124, 2, signed=True)
PRESENT_CURRENT = _ro("present_current", 126, 2, signed=True)
PRESENT_VELOCITY = _ro("present_velocity", 128, 4, signed=True)
PRESENT_POSITION = _ro("present_position", 132, 4, signed=True)
VELOCITY_TRAJECTORY = _ro("velocity_trajectory", 136, 4, signed=True)
POSITION_TRAJECTORY = _ro("position_trajectory", 140, 4, signed=True)
PRESENT_INPUT_VOLTAGE = _ro("present_input_voltage", 144, 2)
PRESENT_TEMPERATURE = _ro("present_temperature", 146, 1)

XM430_W350_REGISTERS: tuple[Register, ...] = (
    MODEL_NUMBER, MODEL_INFORMATION, FIRMWARE_VERSION, ID, BAUD_RATE, RETURN_DELAY_TIME, DRIVE_MODE,
    OPERATING_MODE, SECONDARY_ID, PROTOCOL_TYPE, HOMING_OFFSET, MOVING_THRESHOLD, TEMPERATURE_LIMIT,
    MAX_VOLTAGE_LIMIT, MIN_VOLTAGE_LIMIT, PWM_LIMIT, CURRENT_LIMIT, ACCELERATION_LIMIT, VELOCITY_LIMIT,
    MAX_POSITION_LIMIT, MIN_POSITION_LIMIT, SHUTDOWN, TORQUE_ENABLE, LED, STATUS_RETURN_LEVEL,
    REGISTERED_INSTRUCTION, HARDWARE_ERROR_STATUS, VELOCITY_I_GAIN, VELOCITY_P_GAIN, POSITION_D_GAIN,
    POSITION_I_GAIN, POSITION_P_GAIN, FEEDFORWARD_2ND_GAIN, FEEDFORWARD_1ST_GAIN, BUS_WATCHDOG, GOAL_PWM,
    GOAL_CURRENT, GOAL_VELOCITY, PROFILE_ACCELERATION, PROFILE_VELOCITY, GOAL_POSITION, REALTIME_TICK, MOVING,
    MOVING_STATUS, PRESENT_PWM, PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION, VELOCITY_TRAJECTORY,
    POSITION_TRAJECTORY, PRESENT_INPUT_VOLTAGE, PRESENT_TEMPERATURE,
)  # fmt: skip

# Present Current, Velocity and Position are contiguous: one 10-byte read gets all three.
PRESENT_BLOCK_ADDRESS = PRESENT_CURRENT.address
PRESENT_BLOCK_SIZE = PRESENT_POSITION.end - PRESENT_CURRENT.address


class OperatingMode(IntEnum):
    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16


# Baud Rate (8) register value -> bits per second.
BAUD_RATE_BPS: dict[int, int] = {
    0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000,
}  # fmt: skip

RETURN_DELAY_UNIT_S = 2e-6
BUS_WATCHDOG_UNIT_S = 0.020
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit


# --- hardware error status (address 70; the same bits as Shutdown, address 63) --------------------

HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_MOTOR_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20


@dataclass(frozen=True)
class HardwareErrorStatus:
    """Hardware Error Status (address 70) of one servo, decoded."""

    input_voltage: bool
    """Bit 0: supply voltage outside the voltage limits."""
    overheating: bool
    """Bit 2: internal temperature above Temperature Limit (31)."""
    motor_encoder: bool
    """Bit 3: encoder malfunction."""
    electrical_shock: bool
    """Bit 4: electrical shock on the circuit, or insufficient power to drive the motor."""
    overload: bool
    """Bit 5: persistent load above the maximum output."""
    raw: int
    """The register byte as read (bits 1, 6 and 7 are undocumented)."""

    @classmethod
    def from_byte(cls, value: int) -> HardwareErrorStatus:
        if not 0 <= value <= 0xFF:
            raise ValueError(f"hardware error status {value} is not a byte")
        return cls(
            input_voltage=bool(value & HW_INPUT_VOLTAGE),
            overheating=bool(value & HW_OVERHEATING),
            motor_encoder=bool(value & HW_MOTOR_ENCODER),
            electrical_shock=bool(value & HW_ELECTRICAL_SHOCK),
            overload=bool(value & HW_OVERLOAD),
            raw=value,
        )

    @property
    def any(self) -> bool:
        return self.raw != 0


# --- units ------------------------------------------------------------------------------------------

VELOCITY_UNIT_RPM = 0.229
"""One Present/Goal Velocity count (rev/min)."""
_VELOCITY_UNIT_RADPS = VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0


def pulses_to_rad(pulses: int, counts_per_rev: int) -> float:
    return pulses * 2.0 * math.pi / counts_per_rev


def rad_to_pulses(position_rad: float, counts_per_rev: int) -> int:
    return round(position_rad * counts_per_rev / (2.0 * math.pi))


def velocity_units_to_radps(units: int) -> float:
    return units * _VELOCITY_UNIT_RADPS


def radps_to_velocity_units(velocity_radps: float) -> int:
    return round(velocity_radps / _VELOCITY_UNIT_RADPS)


def current_units_to_a(units: int, current_unit_a: float) -> float:
    return units * current_unit_a


def a_to_current_units(current_a: float, current_unit_a: float) -> int:
    return round(current_a / current_unit_a)
