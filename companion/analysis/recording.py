"""Recordings of runs: named channels of time-stamped rows, with named columns.

Vector signals are stored as one column per component, `name.x`/`name.y`/`name.z` (or `name.0`..),
so a channel reads back as a table and a vector as an (N, k) array. A recording is saved as one
compressed `.npz` file; the same reader serves lockstep runs, SITL runs and flights.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

AXES = ("x", "y", "z")


def vector_columns(name: str, size: int = 3) -> list[str]:
    """Column names of a vector signal: `name.x..z` for 3-vectors, `name.0..` otherwise."""
    if size == 3:
        return [f"{name}.{a}" for a in AXES]
    return [f"{name}.{i}" for i in range(size)]


class Recorder:
    """Collects rows during a run. A row is a time and a flat array of the declared columns."""

    def __init__(self) -> None:
        self._rows: dict[str, list[np.ndarray]] = {}
        self._columns: dict[str, list[str]] = {}

    def declare(self, channel: str, columns: Sequence[str]) -> None:
        """Name the columns of a channel; the first column is always time, `t_s`."""
        self._columns[channel] = ["t_s", *columns]
        self._rows[channel] = []

    def add(self, channel: str, t_s: float, values: np.ndarray) -> None:
        """Append one row; `values` holds every declared column but time, in order."""
        row = np.empty(len(self._columns[channel]))
        row[0] = t_s
        row[1:] = values  # raises on a size mismatch
        self._rows[channel].append(row)

    def add_values(self, channel: str, t_s: float, *values: Iterable[float] | float) -> None:
        """Append one row given as a mix of scalars and arrays (convenient, slower than `add`)."""
        self.add(channel, t_s, np.concatenate([np.atleast_1d(np.asarray(v, dtype=float)).ravel() for v in values]))

    def recording(self, meta: dict[str, str] | None = None) -> Recording:
        arrays = {
            name: np.vstack(rows) if rows else np.zeros((0, len(self._columns[name])))
            for name, rows in self._rows.items()
        }
        return Recording(arrays, {k: list(v) for k, v in self._columns.items()}, dict(meta or {}))


@dataclass
class Recording:
    """The signals of one run."""

    arrays: dict[str, np.ndarray]
    columns: dict[str, list[str]]
    meta: dict[str, str]

    def has(self, channel: str) -> bool:
        return channel in self.arrays and self.arrays[channel].shape[0] > 0

    def time(self, channel: str) -> np.ndarray:
        return self.arrays[channel][:, 0]

    def column(self, channel: str, name: str) -> np.ndarray:
        try:
            return self.arrays[channel][:, self.columns[channel].index(name)]
        except (KeyError, ValueError):
            raise KeyError(f"recording has no column {name!r} in channel {channel!r}") from None

    def vector(self, channel: str, name: str) -> np.ndarray:
        """(N, k) array of the vector signal `name` in `channel`."""
        prefix = name + "."
        idx = [i for i, c in enumerate(self.columns.get(channel, [])) if c.startswith(prefix)]
        if not idx:
            raise KeyError(f"recording has no vector {name!r} in channel {channel!r}")
        return self.arrays[channel][:, idx]

    def save(self, path: Path) -> None:
        data: dict[str, np.ndarray] = dict(self.arrays)
        data.update({f"{name}__columns": np.asarray(cols) for name, cols in self.columns.items()})
        data["__meta_keys"] = np.asarray(list(self.meta.keys()), dtype=str)
        data["__meta_values"] = np.asarray(list(self.meta.values()), dtype=str)
        np.savez_compressed(path, **data)  # type: ignore[arg-type]

    @staticmethod
    def load(path: Path) -> Recording:
        with np.load(path) as npz:
            files = set(npz.files)
            arrays = {k: npz[k] for k in files if not k.startswith("__") and not k.endswith("__columns")}
            columns = {k[: -len("__columns")]: [str(c) for c in npz[k]] for k in files if k.endswith("__columns")}
            meta = dict(zip((str(k) for k in npz["__meta_keys"]), (str(v) for v in npz["__meta_values"]), strict=True))
        return Recording(arrays, columns, meta)
