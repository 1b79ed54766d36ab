"""Frames of the ATI Net CANOEM force/torque board, and the maths from strain-gauge counts to a wrench.

Pure functions, no I/O (reference: shared/reference/protocols.md section c.2-c.3). Classic CAN 2.0A:
the 11-bit identifier is `(base_id << 4) | opcode`, requests and responses share the identifier space,
every multi-byte value is big-endian. Requests are built by `encode_*` as `can.Message`; responses are
read by `parse_*`, which raise a `NetCanParseError` subclass (one per failure mode) and nothing else on
any input. `encode_*_response` build the board's answers (used by tests; the SITL emulator packs its
frames on its own so that it stays an independent peer).

The board sends raw strain-gauge counts; the host applies the 6x6 calibration matrix, divides by the
counts per unit and removes its own bias (tare): `counts = M (sg - bias)`, `F = counts[0:3] / cpf`,
`T = counts[3:6] / cpt`, in the units of opcode 0x8, converted here to N and N m.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, fields

import can
import numpy as np

from drivers.errors import ParseError

MAX_BASE_ID = 0x7F
N_CALIBRATIONS = 16
N_GAUGES = 6
GAUGE_MIN = -32768
GAUGE_MAX = 32767


class Opcode(enum.IntEnum):
    """Low 4 bits of the identifier. SG_DATA_2 and MATRIX_ROW_2/3 only ever appear in responses."""

    SG_DATA = 0x0
    SG_DATA_2 = 0x1
    MATRIX_ROW = 0x2
    MATRIX_ROW_2 = 0x3
    MATRIX_ROW_3 = 0x4
    SERIAL_NUMBER = 0x5
    SET_CALIBRATION = 0x6
    COUNTS_PER_UNIT = 0x7
    UNIT_CODES = 0x8
    DIAGNOSTIC_ADC = 0x9
    RESET = 0xC
    SET_BASE_ID = 0xD
    SET_BIT_RATE = 0xE
    FIRMWARE_VERSION = 0xF


# Payload length of each request (opcodes a host may send).
REQUEST_DLC: dict[Opcode, int] = {
    Opcode.SG_DATA: 0,
    Opcode.MATRIX_ROW: 1,
    Opcode.SERIAL_NUMBER: 0,
    Opcode.SET_CALIBRATION: 1,
    Opcode.COUNTS_PER_UNIT: 0,
    Opcode.UNIT_CODES: 0,
    Opcode.DIAGNOSTIC_ADC: 1,
    Opcode.RESET: 0,
    Opcode.SET_BASE_ID: 1,
    Opcode.SET_BIT_RATE: 1,
    Opcode.FIRMWARE_VERSION: 0,
}


class DiagnosticChannel(enum.IntEnum):
    """Argument of the diagnostic ADC request (0x9)."""

    MID_VSG = 0
    THERMISTOR = 2
    POWER = 3
    DAC = 4
    GROUND = 5


class ForceUnit(enum.IntEnum):
    LBF = 1
    N = 2
    KLBF = 3
    KN = 4
    KGF = 5
    GF = 6


class TorqueUnit(enum.IntEnum):
    LBF_IN = 1
    LBF_FT = 2
    N_M = 3
    N_MM = 4
    KGF_CM = 5
    KN_M = 6


_LBF_N = 4.4482216152605  # 0.45359237 kg x 9.80665 m/s^2 (exact by definition)
_KGF_N = 9.80665
NEWTON_PER_FORCE_UNIT: dict[ForceUnit, float] = {
    ForceUnit.LBF: _LBF_N,
    ForceUnit.N: 1.0,
    ForceUnit.KLBF: 1000.0 * _LBF_N,
    ForceUnit.KN: 1000.0,
    ForceUnit.KGF: _KGF_N,
    ForceUnit.GF: _KGF_N / 1000.0,
}
NEWTON_METRE_PER_TORQUE_UNIT: dict[TorqueUnit, float] = {
    TorqueUnit.LBF_IN: _LBF_N * 0.0254,
    TorqueUnit.LBF_FT: _LBF_N * 0.3048,
    TorqueUnit.N_M: 1.0,
    TorqueUnit.N_MM: 0.001,
    TorqueUnit.KGF_CM: _KGF_N * 0.01,
    TorqueUnit.KN_M: 1000.0,
}


class StatusBit(enum.IntFlag):
    """Bits of the status word at the head of every strain-gauge answer (9, 10 and 13 are reserved)."""

    WATCHDOG_RESET = 1 << 0
    ADC_CHECK_TOO_HIGH = 1 << 1
    ADC_CHECK_TOO_LOW = 1 << 2
    ANALOG_GROUND_OUT_OF_RANGE = 1 << 3
    SUPPLY_TOO_HIGH = 1 << 4
    SUPPLY_TOO_LOW = 1 << 5
    BAD_ACTIVE_CALIBRATION = 1 << 6
    EEPROM_FAILURE = 1 << 7
    CONFIGURATION_INVALID = 1 << 8
    TEMPERATURE_TOO_HIGH = 1 << 11
    TEMPERATURE_TOO_LOW = 1 << 12
    CAN_BUS_ERROR = 1 << 14
    ANY_ERROR = 1 << 15


# --- errors: one per failure mode -------------------------------------------------------------------


class NetCanParseError(ParseError):
    """A frame does not form a valid Net CANOEM message (base of the specific errors below)."""


class WrongIdError(NetCanParseError):
    """The identifier is not the one expected (other base, other opcode, extended, remote, error frame)."""


class UnknownOpcodeError(NetCanParseError):
    """The identifier carries an opcode the protocol does not define for this direction."""


class WrongLengthError(NetCanParseError):
    """The frame has the wrong DLC for its opcode."""


class InconsistentPairError(NetCanParseError):
    """The two strain-gauge frames (or three matrix-row frames) do not form one answer."""


class InvalidValueError(NetCanParseError):
    """The payload has the right size but a value outside the protocol's range (NaN, bad index...)."""


class UnknownUnitError(InvalidValueError):
    """A unit code outside the tables of opcode 0x8."""


# --- values -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoardStatus:
    """The status word of a strain-gauge answer, one named flag per bit."""

    watchdog_reset: bool
    adc_check_too_high: bool
    adc_check_too_low: bool
    analog_ground_out_of_range: bool
    supply_too_high: bool
    supply_too_low: bool
    bad_active_calibration: bool
    eeprom_failure: bool
    configuration_invalid: bool
    temperature_too_high: bool
    temperature_too_low: bool
    can_bus_error: bool
    any_error: bool
    """Bit 15: the board reports some error."""
    word: int
    """The raw 16-bit word, reserved bits included."""

    @staticmethod
    def from_word(word: int) -> BoardStatus:
        if not 0 <= word <= 0xFFFF:
            raise ValueError(f"status word {word:#x} is not 16 bits")
        return BoardStatus(**{name: bool(word & bit) for name, bit in _STATUS_FLAGS}, word=word)

    def to_word(self) -> int:
        return self.word

    def active_flags(self) -> tuple[str, ...]:
        """Names of the flags that are set, for logs."""
        return tuple(name for name, _ in _STATUS_FLAGS if getattr(self, name))


_STATUS_FLAGS: tuple[tuple[str, StatusBit], ...] = tuple(
    (f.name, StatusBit[f.name.upper()]) for f in fields(BoardStatus) if f.name != "word"
)


@dataclass(frozen=True)
class StrainGaugeFrame:
    """One strain-gauge answer (opcode 0x0): the two frames joined."""

    status: BoardStatus
    gauges: tuple[int, int, int, int, int, int]
    """sg0..sg5 in gauge order (raw int16 counts)."""


@dataclass(frozen=True)
class CountsPerUnit:
    force: int
    """Counts per force unit (opcode 0x8's force unit)."""
    torque: int
    """Counts per torque unit."""


@dataclass(frozen=True)
class UnitCodes:
    force: ForceUnit
    torque: TorqueUnit


@dataclass(frozen=True)
class FirmwareVersion:
    major: int
    minor: int
    build: int


@dataclass(frozen=True)
class Request:
    """A request as a board sees it."""

    opcode: Opcode
    argument: int | None
    """The one-byte argument of the opcodes that take one, else None."""


# --- identifiers ------------------------------------------------------------------------------------


def can_id(base_id: int, opcode: int) -> int:
    """The 11-bit identifier `(base_id << 4) | opcode`."""
    if not 0 <= base_id <= MAX_BASE_ID:
        raise ValueError(f"base id {base_id:#x} outside 0x00-0x7F")
    if not 0 <= opcode <= 0xF:
        raise ValueError(f"opcode {opcode:#x} is not 4 bits")
    return (base_id << 4) | opcode


def _message(base_id: int, opcode: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id(base_id, opcode), is_extended_id=False, data=data)


def _check_frame(base_id: int, msg: can.Message, opcode: int, dlc: int | None, what: str) -> bytes:
    """The payload of `msg` if it is a standard data frame at (base_id, opcode) with `dlc` bytes."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        raise WrongIdError(f"{what}: not a standard data frame (id {msg.arbitration_id:#x})")
    expected = can_id(base_id, opcode)
    if msg.arbitration_id != expected:
        raise WrongIdError(f"{what}: id {msg.arbitration_id:#05x}, expected {expected:#05x}")
    data = bytes(msg.data)
    if dlc is not None and len(data) != dlc:
        raise WrongLengthError(f"{what}: DLC {len(data)} at id {expected:#05x}, expected {dlc}")
    return data


def _byte_argument(value: int, valid: range | set[int], what: str) -> bytes:
    if value not in valid:
        raise ValueError(f"{what} {value!r} out of range")
    return bytes([value])


# --- requests (host -> board) -----------------------------------------------------------------------


def encode_sg_request(base_id: int) -> can.Message:
    return _message(base_id, Opcode.SG_DATA)


def encode_matrix_row_request(base_id: int, row: int) -> can.Message:
    """Row 0..5 = Fx, Fy, Fz, Tx, Ty, Tz."""
    return _message(base_id, Opcode.MATRIX_ROW, _byte_argument(row, range(N_GAUGES), "matrix row"))


def encode_serial_number_request(base_id: int) -> can.Message:
    return _message(base_id, Opcode.SERIAL_NUMBER)


def encode_set_calibration(base_id: int, index: int) -> can.Message:
    return _message(base_id, Opcode.SET_CALIBRATION, _byte_argument(index, range(N_CALIBRATIONS), "calibration"))


def encode_counts_per_unit_request(base_id: int) -> can.Message:
    return _message(base_id, Opcode.COUNTS_PER_UNIT)


def encode_unit_codes_request(base_id: int) -> can.Message:
    return _message(base_id, Opcode.UNIT_CODES)


def encode_diagnostic_request(base_id: int, channel: DiagnosticChannel) -> can.Message:
    valid = {int(c) for c in DiagnosticChannel}
    return _message(base_id, Opcode.DIAGNOSTIC_ADC, _byte_argument(int(channel), valid, "diagnostic channel"))


def encode_reset(base_id: int) -> can.Message:
    return _message(base_id, Opcode.RESET)


def encode_set_base_id(base_id: int, new_base_id: int) -> can.Message:
    return _message(base_id, Opcode.SET_BASE_ID, _byte_argument(new_base_id, range(MAX_BASE_ID + 1), "base id"))


def encode_set_bit_rate(base_id: int, divisor: int) -> can.Message:
    """Bit rate 2 Mbit/s / (divisor + 1): 1 -> 1 Mbit/s, 3 -> 500 kbit/s, 7 -> 250 kbit/s."""
    return _message(base_id, Opcode.SET_BIT_RATE, _byte_argument(divisor, range(256), "bit-rate divisor"))


def encode_firmware_request(base_id: int) -> can.Message:
    return _message(base_id, Opcode.FIRMWARE_VERSION)


def parse_request(base_id: int, msg: can.Message) -> Request:
    """A request addressed to the board at `base_id` (the board's side of the protocol)."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        raise WrongIdError(f"request: not a standard data frame (id {msg.arbitration_id:#x})")
    if msg.arbitration_id >> 4 != base_id:
        raise WrongIdError(f"request: id {msg.arbitration_id:#05x} is not for base {base_id:#04x}")
    code = msg.arbitration_id & 0xF
    try:
        opcode = Opcode(code)
        dlc = REQUEST_DLC[opcode]
    except (ValueError, KeyError):
        raise UnknownOpcodeError(f"request: opcode {code:#x} is not a request") from None
    data = _check_frame(base_id, msg, opcode, dlc, f"request {opcode.name}")
    return Request(opcode, data[0] if data else None)


# --- responses (board -> host) ----------------------------------------------------------------------


def encode_sg_response(base_id: int, status: int, gauges: Sequence[int]) -> tuple[can.Message, can.Message]:
    """The two frames of a strain-gauge answer: (status, sg0, sg2, sg4) then (sg1, sg3, sg5)."""
    g = list(gauges)
    if len(g) != N_GAUGES:
        raise ValueError(f"expected {N_GAUGES} gauges, got {len(g)}")
    first = struct.pack(">Hhhh", status, g[0], g[2], g[4])
    second = struct.pack(">hhh", g[1], g[3], g[5])
    return _message(base_id, Opcode.SG_DATA, first), _message(base_id, Opcode.SG_DATA_2, second)


def parse_sg_first(base_id: int, msg: can.Message) -> tuple[int, int, int, int]:
    """(status word, sg0, sg2, sg4) from the first frame (id B+0, DLC 8)."""
    data = _check_frame(base_id, msg, Opcode.SG_DATA, 8, "strain gauges, first frame")
    status, sg0, sg2, sg4 = struct.unpack(">Hhhh", data)
    return status, sg0, sg2, sg4


def parse_sg_second(base_id: int, msg: can.Message) -> tuple[int, int, int]:
    """(sg1, sg3, sg5) from the second frame (id B+1, DLC 6)."""
    data = _check_frame(base_id, msg, Opcode.SG_DATA_2, 6, "strain gauges, second frame")
    sg1, sg3, sg5 = struct.unpack(">hhh", data)
    return sg1, sg3, sg5


def parse_sg_pair(base_id: int, first: can.Message, second: can.Message) -> StrainGaugeFrame:
    """Join the two frames of one strain-gauge answer; a swapped or mismatched pair is inconsistent."""
    if first.arbitration_id == can_id(base_id, Opcode.SG_DATA_2) or second.arbitration_id == can_id(
        base_id, Opcode.SG_DATA
    ):
        raise InconsistentPairError("strain gauges: frames out of order (second frame before the first)")
    status, sg0, sg2, sg4 = parse_sg_first(base_id, first)
    sg1, sg3, sg5 = parse_sg_second(base_id, second)
    return StrainGaugeFrame(BoardStatus.from_word(status), (sg0, sg1, sg2, sg3, sg4, sg5))


_ROW_OPCODES = (Opcode.MATRIX_ROW, Opcode.MATRIX_ROW_2, Opcode.MATRIX_ROW_3)


def encode_matrix_row_response(base_id: int, row: Sequence[float]) -> tuple[can.Message, can.Message, can.Message]:
    values = list(row)
    if len(values) != N_GAUGES:
        raise ValueError(f"expected {N_GAUGES} matrix entries, got {len(values)}")
    frames = [
        _message(base_id, op, struct.pack(">ff", *values[2 * i : 2 * i + 2])) for i, op in enumerate(_ROW_OPCODES)
    ]
    return frames[0], frames[1], frames[2]


def parse_matrix_row(base_id: int, frames: Sequence[can.Message]) -> tuple[float, ...]:
    """Six float32 entries of one calibration-matrix row from its three frames (ids B+2, B+3, B+4)."""
    if len(frames) != 3:
        raise InconsistentPairError(f"matrix row: {len(frames)} frames, expected 3")
    values: list[float] = []
    for i, (msg, op) in enumerate(zip(frames, _ROW_OPCODES, strict=True)):
        data = _check_frame(base_id, msg, op, 8, f"matrix row, frame {i + 1} of 3")
        values.extend(struct.unpack(">ff", data))
    if not all(math.isfinite(v) for v in values):
        raise InvalidValueError(f"matrix row: non-finite entry in {values}")
    return tuple(values)


def encode_serial_number_response(base_id: int, serial: str) -> can.Message:
    raw = serial.encode("ascii")
    if len(raw) > 8:
        raise ValueError(f"serial number {serial!r} longer than 8 characters")
    return _message(base_id, Opcode.SERIAL_NUMBER, raw.ljust(8, b"\x00"))


def parse_serial_number(base_id: int, msg: can.Message) -> str:
    """Eight ASCII characters; trailing NUL or space padding is removed."""
    data = _check_frame(base_id, msg, Opcode.SERIAL_NUMBER, 8, "serial number").rstrip(b"\x00 ")
    if not all(0x20 <= b < 0x7F for b in data):
        raise InvalidValueError(f"serial number: non-printable bytes {data!r}")
    return data.decode("ascii")


def parse_calibration_echo(base_id: int, msg: can.Message) -> int:
    index = _check_frame(base_id, msg, Opcode.SET_CALIBRATION, 1, "active calibration echo")[0]
    if index >= N_CALIBRATIONS:
        raise InvalidValueError(f"active calibration echo: index {index} outside 0-15")
    return index


def encode_counts_per_unit_response(base_id: int, counts: CountsPerUnit) -> can.Message:
    return _message(base_id, Opcode.COUNTS_PER_UNIT, struct.pack(">II", counts.force, counts.torque))


def parse_counts_per_unit(base_id: int, msg: can.Message) -> CountsPerUnit:
    force, torque = struct.unpack(">II", _check_frame(base_id, msg, Opcode.COUNTS_PER_UNIT, 8, "counts per unit"))
    if force == 0 or torque == 0:
        raise InvalidValueError(f"counts per unit: zero divisor (force {force}, torque {torque})")
    return CountsPerUnit(force, torque)


def encode_unit_codes_response(base_id: int, units: UnitCodes) -> can.Message:
    return _message(base_id, Opcode.UNIT_CODES, bytes([units.force, units.torque]))


def parse_unit_codes(base_id: int, msg: can.Message) -> UnitCodes:
    force, torque = _check_frame(base_id, msg, Opcode.UNIT_CODES, 2, "unit codes")
    try:
        return UnitCodes(ForceUnit(force), TorqueUnit(torque))
    except ValueError:
        raise UnknownUnitError(f"unit codes: force {force}, torque {torque} not in the tables of 0x8") from None


def parse_diagnostic(base_id: int, msg: can.Message) -> int:
    """The raw u16 reading of the diagnostic ADC channel asked for."""
    (value,) = struct.unpack(">H", _check_frame(base_id, msg, Opcode.DIAGNOSTIC_ADC, 2, "diagnostic ADC"))
    return int(value)


def encode_firmware_response(base_id: int, version: FirmwareVersion) -> can.Message:
    return _message(base_id, Opcode.FIRMWARE_VERSION, struct.pack(">BBH", version.major, version.minor, version.build))


def parse_firmware_version(base_id: int, msg: can.Message) -> FirmwareVersion:
    major, minor, build = struct.unpack(">BBH", _check_frame(base_id, msg, Opcode.FIRMWARE_VERSION, 4, "firmware"))
    return FirmwareVersion(major, minor, build)


def parse_ack(base_id: int, msg: can.Message, opcode: Opcode) -> bytes:
    """The acknowledgement of SET_BASE_ID / SET_BIT_RATE: its payload is not documented, so any DLC."""
    if opcode not in (Opcode.SET_BASE_ID, Opcode.SET_BIT_RATE):
        raise ValueError(f"{opcode.name} has no acknowledgement frame")
    return _check_frame(base_id, msg, opcode, None, f"{opcode.name} acknowledgement")


# --- pairing of the two strain-gauge frames ----------------------------------------------------------


class SgPairAssembler:
    """Joins the two frames of each strain-gauge answer as they arrive.

    `feed` returns the joined frame with the arrival time of its first frame, None while waiting for the
    second, or raises a `NetCanParseError`; after raising it has already resynchronised (a fresh first
    frame is kept, anything else dropped), so the caller counts the error and feeds on.
    """

    def __init__(self, base_id: int, max_gap_s: float = 0.05) -> None:
        self._base_id = base_id
        self._max_gap_s = max_gap_s
        """Longest wait for the second frame: back to back on the wire, so a longer gap means a lost frame."""
        self._first: tuple[can.Message, float] | None = None

    def feed(self, msg: can.Message, received_s: float) -> tuple[StrainGaugeFrame, float] | None:
        first_id = can_id(self._base_id, Opcode.SG_DATA)
        pending, self._first = self._first, None
        if msg.arbitration_id == first_id and not msg.is_extended_id:
            parse_sg_first(self._base_id, msg)  # reject a bad first frame now, not when its partner comes
            self._first = (msg, received_s)
            if pending is not None:
                raise InconsistentPairError("strain gauges: first frame again, the previous answer lost its second")
            return None
        if pending is None:
            parse_sg_second(self._base_id, msg)  # a wrong id or DLC is reported as such
            raise InconsistentPairError("strain gauges: second frame without a first")
        first_msg, first_s = pending
        if received_s - first_s > self._max_gap_s:
            raise InconsistentPairError(f"strain gauges: second frame {received_s - first_s:.3f} s after the first")
        return parse_sg_pair(self._base_id, first_msg, msg), first_s

    def reset(self) -> None:
        self._first = None


# --- counts to wrench -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    """What the host reads from the board at bring-up to turn gauge counts into a wrench."""

    matrix: np.ndarray
    """6x6 float32, rows Fx, Fy, Fz, Tx, Ty, Tz; columns sg0..sg5 (counts of each unit per gauge count)."""
    counts_per_unit: CountsPerUnit
    units: UnitCodes

    def __post_init__(self) -> None:
        matrix = np.array(self.matrix, dtype=np.float32)
        if matrix.shape != (N_GAUGES, N_GAUGES):
            raise ValueError(f"calibration matrix must be 6x6, got shape {matrix.shape}")
        matrix.setflags(write=False)
        object.__setattr__(self, "matrix", matrix)

    def to_wrench_si(self, gauges: np.ndarray, bias: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(force N, torque N m) in the sensor frame for gauge counts `gauges` minus `bias`."""
        force, torque = gauges_to_wrench(gauges, bias, self.matrix, self.counts_per_unit)
        return (
            force * NEWTON_PER_FORCE_UNIT[self.units.force],
            torque * NEWTON_METRE_PER_TORQUE_UNIT[self.units.torque],
        )


def gauges_to_wrench(
    gauges: np.ndarray, bias: np.ndarray | None, matrix: np.ndarray, counts_per_unit: CountsPerUnit
) -> tuple[np.ndarray, np.ndarray]:
    """c.3: counts = M (sg - bias); F = counts[0:3] / cpf, T = counts[3:6] / cpt (board units).

    Computed in float64 from the float32 matrix, so the only rounding is the board's own.
    """
    sg = np.asarray(gauges, dtype=np.float64)
    if sg.shape != (N_GAUGES,):
        raise ValueError(f"expected {N_GAUGES} gauge counts, got shape {sg.shape}")
    if bias is not None:
        sg = sg - np.asarray(bias, dtype=np.float64)
    counts = np.asarray(matrix, dtype=np.float64) @ sg
    return counts[0:3] / counts_per_unit.force, counts[3:6] / counts_per_unit.torque
