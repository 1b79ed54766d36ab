"""Property tests: damaged logs never get past the reader unnoticed, the protobuf decoder agrees with
the foxglove SDK's encoder, and the message layout maps rows to JSON and back."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from foxglove.messages import FrameTransform, FrameTransforms, Log, LogLevel, Quaternion, Timestamp, Vector3
from hypothesis import given
from hypothesis import strategies as st

from companion.analysis.recording import vector_columns
from companion.flightlog.protowire import Descriptors
from companion.flightlog.reader import read_flight_log_bytes
from companion.flightlog.schemas import Columns, FlightLogError, columns_of, encode_json, nest
from companion.flightlog.writer import FlightLogWriter


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A small but complete log: JSON and protobuf channels, metadata, summary."""
    path = tmp_path_factory.mktemp("tiny") / "log.mcap"
    with FlightLogWriter(path, {"source": "flight", "scenario": "tiny"}) as log:
        log.write_mode(0.0, mode="OFFBOARD", previous="POSCTL", armed=True)
        log.write_event(0.0, "Mode POSCTL -> OFFBOARD")
        for k in range(3):
            t = 0.01 * k
            log.write_mocap_pose(t, np.array([0.1 * k, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
            log.write_sim_truth(
                t, ["ee_position_m.x", "ee_position_m.y", "ee_position_m.z", "d"], [k, 1.0, 2.0, math.nan]
            )
            log.write_vehicle_state(t, armed=True, mode="OFFBOARD", position_m=np.zeros(3), velocity_mps=np.ones(3),
                                    rpy_rad=np.array([0.0, 0.0, k]))  # fmt: skip
        log.write_wrench(0.02, normal_force_n=1.5, true_penetration_m=0.001)
    return path.read_bytes()


def _read(data: bytes) -> Any:
    return read_flight_log_bytes(data, "tiny")


def _same_result(a: Any, b: Any) -> bool:
    (rec_a, events_a, meta_a), (rec_b, events_b, meta_b) = a, b
    return (
        rec_a.columns == rec_b.columns
        and all(np.array_equal(rec_a.arrays[k], rec_b.arrays[k], equal_nan=True) for k in rec_a.arrays)
        and events_a == events_b
        and meta_a == meta_b
    )


def test_tiny_log_reads(tiny_log: bytes) -> None:
    recording, events, metadata = _read(tiny_log)
    assert recording.columns["truth"] == ["t_s", "ee_position_m.x", "ee_position_m.y", "ee_position_m.z", "d"]
    np.testing.assert_array_equal(recording.column("truth", "ee_position_m.x"), [0.0, 1.0, 2.0])
    assert np.isnan(recording.column("truth", "d")).all()
    assert recording.arrays["estimate"].shape == (3, 10) and recording.arrays["contact"].shape == (1, 3)
    assert events == [(0.0, "Mode POSCTL -> OFFBOARD")] and metadata["scenario"] == "tiny"
    assert len(tiny_log) < 8000  # small enough for thousands of reads


@given(data=st.data())
def test_any_changed_byte_is_rejected_or_harmless(tiny_log: bytes, data: st.DataObject) -> None:
    position = data.draw(st.integers(0, len(tiny_log) - 1))
    value = data.draw(st.integers(0, 255).filter(lambda v: v != tiny_log[position]))
    damaged = bytearray(tiny_log)
    damaged[position] = value
    try:
        result = _read(bytes(damaged))
    except FlightLogError as exc:
        message = str(exc)
    else:  # only a byte that no CRC covers and nothing reads (none is known) may change silently
        assert _same_result(result, _read(tiny_log))
        return
    assert message.startswith("tiny: ")


@given(data=st.data())
def test_every_truncated_log_is_rejected(tiny_log: bytes, data: st.DataObject) -> None:
    length = data.draw(st.integers(0, len(tiny_log) - 1))
    with pytest.raises(FlightLogError, match=r"^tiny: "):
        _read(tiny_log[:length])


# --- the protobuf decoder against the SDK's encoder --------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=True, width=64)
frame_ids = st.text(max_size=10)
stamps = st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 999_999_999))


@st.composite
def frame_transforms(draw: st.DrawFn) -> list[dict[str, Any]]:
    return draw(
        st.lists(
            st.fixed_dictionaries(
                {
                    "timestamp": stamps,
                    "parent": frame_ids,
                    "child": frame_ids,
                    "translation": st.tuples(finite, finite, finite),
                    "rotation": st.tuples(finite, finite, finite, finite),
                }
            ),
            max_size=3,
        )
    )


FRAME_TRANSFORMS = Descriptors(FrameTransforms.get_schema().data)
LOG = Descriptors(Log.get_schema().data)
# The SDK's enums are Rust classes, not Python Enums: they cannot be iterated.
LOG_LEVELS = [LogLevel.Unknown, LogLevel.Debug, LogLevel.Info, LogLevel.Warning, LogLevel.Error, LogLevel.Fatal]


@given(transforms=frame_transforms())
def test_frame_transforms_decode_as_the_sdk_encoded_them(transforms: list[dict[str, Any]]) -> None:
    message = FrameTransforms(
        transforms=[
            FrameTransform(
                timestamp=Timestamp(*tf["timestamp"]),
                parent_frame_id=tf["parent"],
                child_frame_id=tf["child"],
                translation=Vector3(x=tf["translation"][0], y=tf["translation"][1], z=tf["translation"][2]),
                rotation=Quaternion(x=tf["rotation"][0], y=tf["rotation"][1], z=tf["rotation"][2], w=tf["rotation"][3]),
            )
            for tf in transforms
        ]
    )
    decoded = FRAME_TRANSFORMS.decode("foxglove.FrameTransforms", message.encode())
    assert len(decoded["transforms"]) == len(transforms)
    for got, want in zip(decoded["transforms"], transforms, strict=True):
        assert (got["timestamp"]["seconds"], got["timestamp"]["nanos"]) == want["timestamp"]
        assert (got["parent_frame_id"], got["child_frame_id"]) == (want["parent"], want["child"])
        assert tuple(got["translation"][a] for a in "xyz") == want["translation"]
        assert tuple(got["rotation"][a] for a in "xyzw") == want["rotation"]


@given(
    stamp=stamps,
    level=st.sampled_from(LOG_LEVELS),
    text=st.text(),
    name=st.text(max_size=30),
    file=st.text(max_size=30),
    line=st.integers(0, 2**32 - 1),
)
def test_log_messages_decode_as_the_sdk_encoded_them(
    stamp: tuple[int, int], level: LogLevel, text: str, name: str, file: str, line: int
) -> None:
    encoded = Log(timestamp=Timestamp(*stamp), level=level, message=text, name=name, file=file, line=line).encode()
    decoded = LOG.decode("foxglove.Log", encoded)
    assert (decoded["timestamp"]["seconds"], decoded["timestamp"]["nanos"]) == stamp
    assert (decoded["level"], decoded["message"], decoded["name"], decoded["file"], decoded["line"]) == (
        level.value, text, name, file, line,
    )  # fmt: skip


# --- rows <-> JSON messages --------------------------------------------------------------------------


FIELD_NAMES = ["t", "position_m", "q_rad", "rate", "a_b", "x", "in_contact", "force_n", "rotor_speed_radps"]


@st.composite
def layouts(draw: st.DrawFn) -> list[str]:
    """Column layouts like the Recording's: scalars, 3-vectors (.x/.y/.z) and indexed vectors (.0..)."""
    names = draw(st.lists(st.sampled_from(FIELD_NAMES), min_size=1, max_size=6, unique=True))
    columns: list[str] = []
    for name in names:
        size = draw(st.sampled_from([1, 2, 3, 4, 8]))
        columns.extend([name] if size == 1 else vector_columns(name, size))
    return columns


@given(data=st.data())
def test_nest_and_columns_round_trip_a_row(data: st.DataObject) -> None:
    columns = data.draw(layouts())
    row = data.draw(st.lists(st.floats(width=64), min_size=len(columns), max_size=len(columns)))
    message = json.loads(encode_json({"t_s": 0.5, **nest(columns, row)}))
    assert columns_of(message) == columns
    back = Columns(columns).row(message)
    expected = [v if math.isfinite(v) else math.nan for v in row]  # JSON has no NaN or infinity: null
    np.testing.assert_array_equal(back, expected)
