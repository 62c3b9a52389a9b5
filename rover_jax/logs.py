"""Logs: tables of time samples in CSV, NPZ or Parquet (docs/interfaces.md, Logs).

`read_log` validates everything a fit relies on and raises `LogError` with one line naming
the file, the column and/or row and the problem; the command line prints that line and exits
with status 2. `write_log` writes atomically (temporary file in the same directory, then
`os.replace`), so a failed or interrupted write never leaves a complete-looking file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from typing import Any

import numpy as np

from .errors import InputError
from .extras import MissingExtra
from .files import make_ordinary

__all__ = [
    "LogError",
    "Log",
    "read_log",
    "write_log",
    "sidecar_path",
    "find_sidecar",
    "read_sidecar",
    "si_unit",
    "PLANAR_INPUTS",
    "PLANAR_OUTPUTS",
    "PLANAR_SENSORS",
    "FOUR_WHEEL_INPUTS",
    "FOUR_WHEEL_OUTPUTS",
    "ANGLE_COLUMNS",
    "INPUT_COLUMNS",
    "SI_UNITS",
    "validate_columns",
    "current_of",
    "LOG_FORMATS",
]

WHEELS = ("fl", "fr", "rl", "rr")
LOG_FORMATS = (".csv", ".npz", ".parquet")

PLANAR_INPUTS = ("torque_f", "torque_r", "torque_arm")
PLANAR_OUTPUTS = (
    "x", "z", "pitch", "arm", "vx", "vz", "pitch_rate", "arm_rate",
    "omega_f", "omega_r", "susp_f", "susp_r", "fx_f", "fx_r", "fz_f", "fz_r",
)
# Sensor channels the planar model predicts beside its states (docs/interfaces.md, Sensor
# channels): the chassis accelerometer. `simulate` writes them only when asked
# (`--sensors`), so a log of the default channels is fitted as before.
PLANAR_SENSORS = ("acc_x", "acc_z")


def _per_wheel(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}_{w}" for w in WHEELS)


FOUR_WHEEL_INPUTS = _per_wheel("torque") + _per_wheel("steer")
# z, pitch, roll and the struts only exist with a suspension corner per wheel (docs/model.md 9).
FOUR_WHEEL_OUTPUTS = (
    ("x", "y", "z", "yaw", "pitch", "roll", "vx", "vy", "vz", "yaw_rate", "pitch_rate",
     "roll_rate")
    + _per_wheel("omega") + _per_wheel("susp") + _per_wheel("fx") + _per_wheel("fy")
    + _per_wheel("fz")
)

ANGLE_COLUMNS = frozenset(
    ("pitch", "arm", "arm_ref", "yaw", "roll", "pitch_rate", "arm_rate", "yaw_rate", "roll_rate",
     "omega_f", "omega_r") + _per_wheel("omega") + _per_wheel("steer")
)

# Columns that must be complete (no missing sample): what a fit replays as the held command.
INPUT_COLUMNS = frozenset(PLANAR_INPUTS + FOUR_WHEEL_INPUTS + ("current_f", "current_r"))

# A planar wheel's motor current stands in for its torque (torque = k_t * current).
CURRENT_OF = {"torque_f": "current_f", "torque_r": "current_r"}


def example_log_path() -> str:
    """The example log shipped inside the package (a `rover-jax simulate` run)."""
    from importlib import resources

    return str(resources.files("rover_jax") / "data" / "example_log.csv")


def current_of(torque_column: str) -> str | None:
    """The current column that may replace a torque input column, None where none may."""
    return CURRENT_OF.get(torque_column)


_ROVERS = {
    "planar": (PLANAR_INPUTS, PLANAR_OUTPUTS + PLANAR_SENSORS),
    "four_wheel": (FOUR_WHEEL_INPUTS, FOUR_WHEEL_OUTPUTS),
}
# What an input schedule (`rover-jax simulate --inputs`) must have: the wheel torques. The
# planar arm torque may be absent (the arm servo then holds psi0), as may the four-wheel
# steering (then straight ahead); measured columns are not needed at all.
_SCHEDULE_INPUTS = {
    "planar": ("torque_f", "torque_r"),
    "four_wheel": _per_wheel("torque"),
}


def si_unit(column: str) -> str | None:
    """The SI unit of a known column, None for an unknown one."""
    if column == "t":
        return "s"
    if column in ANGLE_COLUMNS:
        return "rad/s" if (column.endswith("_rate") or column.startswith("omega_")) else "rad"
    if column.startswith("torque_"):
        return "N m"
    if column.startswith(("fx_", "fy_", "fz_")):
        return "N"
    if column in ("x", "y", "z") or column.startswith("susp_"):
        return "m"
    if column in ("vx", "vy", "vz"):
        return "m/s"
    if column in ("acc_x", "acc_y", "acc_z"):
        return "m/s^2"
    if column.startswith("current_"):
        return "A"
    return None


SI_UNITS = ("m", "m/s", "m/s^2", "N", "N m", "s", "rad", "rad/s", "A", "1")
# Spellings that mean the same SI unit.
_ALIASES = {"nm": "N m", "n m": "N m", "n*m": "N m", "n.m": "N m", "n·m": "N m", "newton": "N",
            "n": "N", "rad s^-1": "rad/s", "m s^-1": "m/s",
            "m s^-2": "m/s^2", "m/s2": "m/s^2", "m/s**2": "m/s^2", "a": "A", "ampere": "A", "": "1", "-": "1"}
_NOT_SI = ("deg", "degree", "degrees", "deg/s", "degree/s", "degrees/s", "dps", "rpm", "mm",
           "cm", "km", "mm/s", "cm/s", "km/h", "kph", "mph", "kn", "knm", "kn m", "ms", "min",
           "h", "ft", "in", "lbf", "g")


def _normalise_unit(unit: str) -> str:
    u = " ".join(str(unit).strip().split())
    return _ALIASES.get(u.lower(), u)


class LogError(InputError):
    """Bad log input. str() is one line: `FILE: column 'C' row R: problem`."""

    def __init__(self, path, problem: str, column: str | None = None, row: int | None = None):
        self.path, self.problem, self.column, self.row = path, problem, column, row
        where = [str(path) if path is not None else "log"]
        loc = []
        if column is not None:
            loc.append(f"column {column!r}")
        if row is not None:
            loc.append(f"row {row}")
        text = ": ".join(where + ([" ".join(loc)] if loc else []) + [problem])
        super().__init__(" ".join(text.split()))  # always one line


@dataclasses.dataclass
class Log:
    """A validated log: `columns` name -> (T,) float64 in SI units, `meta` from the sidecar
    or Parquet metadata ({} if none), `path` it was read from."""

    columns: dict[str, np.ndarray]
    meta: dict = dataclasses.field(default_factory=dict)
    path: str | None = None
    rover: str = "planar"

    @property
    def t(self) -> np.ndarray:
        """(T,) sample times [s], strictly increasing."""
        return self.columns["t"]

    @property
    def inputs(self) -> dict[str, np.ndarray]:
        """Input columns present, in the canonical order of the rover kind."""
        return {c: self.columns[c] for c in _ROVERS[self.rover][0] if c in self.columns}

    @property
    def outputs(self) -> dict[str, np.ndarray]:
        """Measured output columns present, in the canonical order of the rover kind."""
        return {c: self.columns[c] for c in _ROVERS[self.rover][1] if c in self.columns}

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def __getitem__(self, column: str) -> np.ndarray:
        return self.columns[column]


def sidecar_path(path: str) -> str:
    """`run1.csv` -> `run1.csv.meta.json` in the same directory: named after the whole file
    name, so that `run1.csv` and `run1.npz` side by side each keep their own metadata."""
    return os.fspath(path) + ".meta.json"


def _legacy_sidecar_path(path: str) -> str:
    """The name sidecars had before: `run1.csv` -> `run1.meta.json`, shared by every format
    of the same stem."""
    return os.path.splitext(os.fspath(path))[0] + ".meta.json"


def find_sidecar(path: str) -> str | None:
    """The sidecar that `read_log(path)` reads: `sidecar_path(path)`, else a sidecar of the
    old name (`run1.meta.json`, as logs written before had), else None."""
    for side in (sidecar_path(path), _legacy_sidecar_path(path)):
        if os.path.exists(side):
            return side
    return None


def _extension(path: str) -> str:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in LOG_FORMATS:
        raise LogError(path, f"unknown log format {ext or '(none)'!r}; use .csv, .npz or .parquet")
    return ext


# ---------------------------------------------------------------------------------------------
# Reading


def _read_csv(path: str) -> dict[str, np.ndarray]:
    with open(path, encoding="utf-8-sig") as fh:
        lines = fh.read().splitlines()
    body = [(i, ln) for i, ln in enumerate(lines, 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise LogError(path, "empty file (no header row)")
    header = [c.strip().strip('"').strip() for c in body[0][1].split(",")]
    for c in header:
        if not c:
            raise LogError(path, f"empty column name in header {body[0][1]!r}")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise LogError(path, "duplicate column in header", column=dup[0])
    rows = body[1:]
    if not rows:
        raise LogError(path, "no data rows")
    cells = []
    for r, (_, ln) in enumerate(rows, 1):
        parts = ln.split(",")
        if len(parts) != len(header):
            raise LogError(path, f"{len(parts)} values, header has {len(header)}", row=r)
        # An empty cell is a sample not taken (docs/interfaces.md, Missing samples).
        cells.append([v if v.strip() else "nan" for v in parts])
    try:
        data = np.array(cells, dtype=np.float64)
    except ValueError:
        # Slow path only to name the offending cell.
        for r, parts in enumerate(cells, 1):
            for c, v in zip(header, parts):
                try:
                    float(v)
                except ValueError:
                    raise LogError(path, f"cannot parse {v.strip()!r} as a number",
                                   column=c, row=r) from None
        raise
    return {c: data[:, j].copy() for j, c in enumerate(header)}


def _as_columns(path: str, named: dict[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for c, a in named.items():
        a = np.asarray(a)
        if a.ndim != 1:
            raise LogError(path, f"has shape {a.shape}; columns must be 1-D", column=c)
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise LogError(path, f"has non-numeric type {a.dtype}", column=c)
        out[c] = a.astype(np.float64)
    return out


def _read_npz(path: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            named = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any failure here is a bad file
        raise LogError(path, f"not a readable NPZ file ({type(e).__name__})") from None
    return _as_columns(path, named)


def _import_pyarrow(path):
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise LogError(path, str(MissingExtra("parquet", "a Parquet log"))) from None
    return pa, pq


def _read_parquet(path: str) -> tuple[dict[str, np.ndarray], dict]:
    _, pq = _import_pyarrow(path)
    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001
        raise LogError(path, f"not a readable Parquet file ({type(e).__name__})") from None
    named = {}
    for name in table.column_names:
        col = table.column(name)
        try:
            # Nulls become NaN: a measured sample not taken, a gap in time or an input.
            named[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
        except (TypeError, ValueError):
            raise LogError(path, f"has non-numeric type {col.type}", column=name) from None
    meta = {}
    kv = table.schema.metadata or {}
    if b"rover_jax" in kv:
        try:
            meta = json.loads(kv[b"rover_jax"].decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise LogError(path, "Parquet metadata 'rover_jax' is not valid JSON") from None
        if not isinstance(meta, dict):
            raise LogError(path, "Parquet metadata 'rover_jax' is not a JSON object")
    return _as_columns(path, named), meta


def read_sidecar(path: str) -> dict:
    """The metadata beside `path` (`find_sidecar`), {} if there is none; LogError if it is
    not a JSON object."""
    side = find_sidecar(path)
    if side is None:
        return {}
    try:
        with open(side, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, ValueError) as e:
        raise LogError(side, f"metadata is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise LogError(side, "metadata must be a JSON object")
    return meta


def _check_units(path: str, meta: dict, columns: dict) -> None:
    units = meta.get("units")
    if units is None:
        return
    if not isinstance(units, dict):
        raise LogError(path, "metadata 'units' must map column names to unit strings")
    for c, unit in units.items():
        if c not in columns:
            continue
        u = _normalise_unit(unit)
        want = si_unit(c)
        if want is None:  # an unknown extra column: ignored, but not silently non-SI
            if u.lower() in _NOT_SI:
                raise LogError(path, f"is in {unit}; rover-jax logs are SI", column=c)
            continue
        if u != want:
            raise LogError(path, f"is in {unit}; rover-jax logs are SI ({want})", column=c)


def validate_columns(path: str, columns: dict[str, np.ndarray], meta: dict, rover: str,
                     schedule: bool = False) -> None:
    """LogError (one line) unless `columns` are a log a fit can use (the checks of
    `read_log`); rover "planar" or "four_wheel"."""
    lengths = {c: a.shape[0] for c, a in columns.items()}
    if not columns:
        raise LogError(path, "no columns")
    if len(set(lengths.values())) != 1:
        c = next(c for c in columns if lengths[c] != lengths[next(iter(columns))])
        raise LogError(path, f"has {lengths[c]} rows, other columns {lengths[next(iter(columns))]}",
                       column=c)
    n_rows = next(iter(lengths.values()))
    if n_rows == 0:
        raise LogError(path, "no data rows")
    if "t" not in columns:
        raise LogError(path, "required time column is missing", column="t")
    # Time and inputs must be complete; a measured column may miss samples (NaN: not taken)
    # but not hold an infinity, and must have at least one. The earliest bad row is named,
    # with its first bad column.
    first = None
    for c, a in columns.items():
        complete = c == "t" or c in INPUT_COLUMNS
        bad = np.flatnonzero(~np.isfinite(a) if complete else np.isinf(a))
        if bad.size and (first is None or bad[0] < first[1]):
            first = (c, bad[0])
    if first is not None:
        c, r = first
        v = columns[c][r]
        what = "NaN (time and inputs may not miss samples)" if np.isnan(v) else f"{float(v)} (not finite)"
        raise LogError(path, what, column=c, row=int(r) + 1)
    for c, a in columns.items():
        if not np.any(np.isfinite(a)):
            raise LogError(path, "has no sample (every cell empty or NaN)", column=c)
    t = columns["t"]
    dec = np.flatnonzero(np.diff(t) <= 0)
    if dec.size:
        r = int(dec[0]) + 1
        raise LogError(path, f"time {float(t[r])!r} is not after the previous row's "
                             f"{float(t[r - 1])!r} (t must be strictly increasing)",
                       column="t", row=r + 1)
    _check_units(path, meta, columns)
    inputs, outputs = _ROVERS[rover]
    if schedule:
        for c in _SCHEDULE_INPUTS[rover]:
            if c not in columns:
                raise LogError(path, "required input column is missing", column=c)
        return
    required = [c for c in inputs if not (c == "torque_arm" and meta.get("arm_locked"))]
    for c in required:
        if c not in columns and current_of(c) not in columns:
            hint = " (or set \"arm_locked\": true in the metadata)" if c == "torque_arm" else ""
            raise LogError(path, f"required input column is missing{hint}", column=c)
    if not any(c in columns for c in outputs):
        raise LogError(path, "no measured output column; need at least one of "
                             + ", ".join(outputs))


def read_log(path, rover: str = "planar", *, schedule: bool = False) -> Log:
    """Read and validate a log (.csv, .npz, .parquet) with its metadata; raises LogError.

    rover: "planar" or "four_wheel" (which input columns are required).
    schedule: read an input schedule to replay rather than a log to fit: only `t` and the
    wheel torques are required (no arm torque, steering or measured column).
    Metadata: `FILE.meta.json` beside the file (`run1.csv.meta.json`; the older
    `run1.meta.json` if there is no such file); for Parquet also the key-value metadata key
    `rover_jax` (the sidecar, if present, wins key by key).
    """
    if rover not in _ROVERS:
        raise ValueError(f"rover must be one of {sorted(_ROVERS)}, got {rover!r}")
    path = os.fspath(path)
    ext = _extension(path)
    if not os.path.isfile(path):
        raise LogError(path, "no such file")
    if os.path.getsize(path) == 0:
        raise LogError(path, "empty file")
    meta: dict = {}
    if ext == ".csv":
        columns = _read_csv(path)
    elif ext == ".npz":
        columns = _read_npz(path)
    else:
        columns, meta = _read_parquet(path)
    meta = {**meta, **read_sidecar(path)}
    validate_columns(path, columns, meta, rover, schedule)
    return Log(columns=columns, meta=meta, path=path, rover=rover)


# ---------------------------------------------------------------------------------------------
# Writing


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__array__"):  # jax arrays
        return np.asarray(o).tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _write_csv_body(fh, data: np.ndarray) -> None:
    """Rows of `data` (T, C) at full float64 precision (%.17g round-trips exactly); a NaN (a
    sample not taken) is an empty cell."""
    if not np.isnan(data).any():
        np.savetxt(fh, data, fmt="%.17g", delimiter=",")
        return
    for row in data:
        fh.write(",".join("" if v != v else "%.17g" % v for v in row.tolist()) + "\n")


def _atomic_write(final: str, write, mode: str) -> str:
    """Write via `write(fh)` to a temporary file in final's directory; return its path."""
    d = os.path.dirname(os.path.abspath(final))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(final) + ".", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        make_ordinary(tmp)
    except BaseException:
        os.unlink(tmp)
        raise
    return tmp


def write_log(path, columns: dict, meta: dict | None = None) -> None:
    """Write `columns` (name -> 1-D array, equal lengths, `t` required and written first;
    time and inputs finite, measured columns finite or NaN where not sampled) to `path` as CSV, NPZ or Parquet by extension, with `meta` as `FILE.meta.json`
    (`sidecar_path`; for Parquet also key-value metadata `rover_jax`). meta None removes a
    stale sidecar. Atomic; raises LogError on bad columns, leaving nothing behind. Files get
    the mode open() would give them (files.ordinary_mode)."""
    path = os.fspath(path)
    ext = _extension(path)
    if not columns:
        raise LogError(path, "no columns to write")
    if "t" not in columns:
        raise LogError(path, "required time column is missing", column="t")
    names = ["t"] + [c for c in columns if c != "t"]
    arrays = {}
    for c in names:
        if not isinstance(c, str) or not c or any(ch in c for ch in ',\n\r"#'):
            raise LogError(path, "column names must be non-empty strings without , \" # or newlines",
                           column=str(c))
        try:
            a = np.asarray(columns[c], dtype=np.float64)
        except (TypeError, ValueError):
            raise LogError(path, "is not numeric", column=c) from None
        if a.ndim != 1:
            raise LogError(path, f"has shape {a.shape}; columns must be 1-D", column=c)
        arrays[c] = a
    n_rows = arrays["t"].shape[0]
    for c, a in arrays.items():
        if a.shape[0] != n_rows:
            raise LogError(path, f"has {a.shape[0]} rows, column 't' has {n_rows}", column=c)
        # NaN is a sample not taken, which a measured column may have; time and inputs not.
        complete = c == "t" or c in INPUT_COLUMNS
        bad = np.flatnonzero(~np.isfinite(a) if complete else np.isinf(a))
        if bad.size:
            raise LogError(path, f"{float(a[bad[0]])} is not finite; refusing to write", column=c,
                           row=int(bad[0]) + 1)
    if n_rows == 0:
        raise LogError(path, "no rows to write")
    meta_text = None
    if meta is not None:
        try:
            meta_text = json.dumps(meta, indent=2, sort_keys=True, default=_json_default,
                                   allow_nan=False)
        except (TypeError, ValueError) as e:
            raise LogError(path, f"metadata is not JSON-serialisable ({e})") from None

    if ext == ".csv":
        data = np.column_stack([arrays[c] for c in names])

        def write(fh):
            fh.write(",".join(names) + "\n")
            _write_csv_body(fh, data)

        mode = "w"
    elif ext == ".npz":
        def write(fh):
            np.savez(fh, **arrays)

        mode = "wb"
    else:
        pa, pq = _import_pyarrow(path)
        # NaN is written as a null, the Parquet form of a sample not taken.
        table = pa.table({c: pa.array(arrays[c], from_pandas=True) for c in names})
        if meta_text is not None:
            table = table.replace_schema_metadata({b"rover_jax": meta_text.encode("utf-8")})

        def write(fh):
            pq.write_table(table, fh)

        mode = "wb"

    side = sidecar_path(path)
    tmp_side = None
    tmp = None
    try:
        if meta_text is not None:
            tmp_side = _atomic_write(side, lambda fh: fh.write(meta_text + "\n"), "w")
        tmp = _atomic_write(path, write, mode)
        # Sidecar first: the table appearing is what makes the log look complete.
        if tmp_side is not None:
            os.replace(tmp_side, side)
            tmp_side = None
        elif os.path.exists(side):
            os.unlink(side)  # stale metadata of a log we are replacing
        os.replace(tmp, path)
        tmp = None
        _drop_legacy_sidecar(path)
    finally:
        for leftover in (tmp_side, tmp):
            if leftover is not None and os.path.exists(leftover):
                os.unlink(leftover)


def _drop_legacy_sidecar(path: str) -> None:
    """Remove an old-style sidecar (`run1.meta.json`) that only this log can own: it would
    otherwise be read as this log's metadata whenever the new one is absent. One that
    another format of the same stem may own (`run1.npz` beside `run1.csv`) is left alone."""
    legacy = _legacy_sidecar_path(path)
    stem = os.path.splitext(os.fspath(path))[0]
    siblings = [stem + ext for ext in LOG_FORMATS if stem + ext != os.fspath(path)]
    if os.path.exists(legacy) and not any(os.path.exists(p) for p in siblings):
        os.unlink(legacy)
