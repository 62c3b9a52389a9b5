"""ROS bags as logs: a ROS 2 bag (a folder with metadata.yaml, or one .mcap file) or a ROS 1
.bag, read with `rosbags` (no ROS installation needed) through a topic map
(docs/interfaces.md, ROS bags).

A topic map is a JSON object {COLUMN: {"topic": T, "field": F, "joint": J, "scale": S}}:
the column's samples are field F (a dotted path into the message: `angular_velocity.y`,
`pose.pose.position.x`, `data`) of topic T's messages, times S (default 1: a sign or unit
change, say the gyro's y axis pointing left where the model's pitch lifts the nose); for a
sensor_msgs/JointState, F is `position`, `velocity` or `effort` of the joint named J. Each
sample is stamped with its message's header stamp when it has one, else with the time the bag
received it.

The log's rows are every stamp of every mapped topic from the first time all inputs have a
message to the last measured sample, on a 0.1 ms grid (samples closer than that share a
row). An input column holds its last message's value (zero-order hold, changing exactly at
its own stamps); a measured column has its samples at their own stamps and is empty
elsewhere (a sample not taken).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .extras import MissingExtra
from .logs import INPUT_COLUMNS, Log, LogError, read_log, read_sidecar, validate_columns

# Stamps are placed on this grid [s]; samples that fall on the same point share a row.
STAMP_RESOLUTION = 1e-4

# The common case: wheel and arm joints in one JointState topic, a chassis IMU (x forward,
# y left, z up: the model's pitch rate is minus the rate about y), odometry, and the struts
# as Float64 topics. Entries whose topic the bag lacks are left out.
DEFAULT_TOPICS = {
    "torque_f": {"topic": "/joint_states", "field": "effort", "joint": "front_wheel"},
    "torque_r": {"topic": "/joint_states", "field": "effort", "joint": "rear_wheel"},
    "torque_arm": {"topic": "/joint_states", "field": "effort", "joint": "arm"},
    "omega_f": {"topic": "/joint_states", "field": "velocity", "joint": "front_wheel"},
    "omega_r": {"topic": "/joint_states", "field": "velocity", "joint": "rear_wheel"},
    "arm": {"topic": "/joint_states", "field": "position", "joint": "arm"},
    "pitch_rate": {"topic": "/imu", "field": "angular_velocity.y", "scale": -1.0},
    "acc_x": {"topic": "/imu", "field": "linear_acceleration.x"},
    "acc_z": {"topic": "/imu", "field": "linear_acceleration.z"},
    "x": {"topic": "/odom", "field": "pose.pose.position.x"},
    "susp_f": {"topic": "/suspension/front", "field": "data"},
    "susp_r": {"topic": "/suspension/rear", "field": "data"},
}
_KEYS = ("topic", "field", "joint", "scale")


def is_bag(path) -> bool:
    """Whether `path` names a bag: a .mcap or .bag file, or a folder with metadata.yaml."""
    p = Path(path)
    return p.suffix.lower() in (".mcap", ".bag") or (p.is_dir() and (p / "metadata.yaml").is_file())


def load_topics(path: str | None) -> tuple[dict, bool]:
    """(map, given): the topic map in `path` (checked), or the default map (given False)."""
    if path is None:
        return DEFAULT_TOPICS, False
    try:
        with open(path, encoding="utf-8") as fh:
            raw = json.load(fh)
    except OSError as e:
        raise LogError(path, f"cannot read the topic map ({e.strerror})") from None
    except ValueError as e:
        raise LogError(path, f"topic map is not valid JSON ({e})") from None
    if not isinstance(raw, dict) or not raw:
        raise LogError(path, "topic map must be a JSON object {COLUMN: {topic, field, ...}}")
    for c, entry in raw.items():
        if not isinstance(entry, dict) or "topic" not in entry or "field" not in entry:
            raise LogError(path, "needs an object with 'topic' and 'field'", column=c)
        bad = [k for k in entry if k not in _KEYS]
        if bad:
            raise LogError(path, f"unknown key '{bad[0]}' (known: {', '.join(_KEYS)})", column=c)
        if "scale" in entry and not isinstance(entry["scale"], (int, float)):
            raise LogError(path, "'scale' must be a number", column=c)
    return raw, True


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise MissingExtra("ros", "a ROS bag") from None
    return AnyReader, Stores, get_typestore


def _field(msg, dotted: str):
    for part in dotted.split("."):
        msg = getattr(msg, part)
    return msg


def _stamp(msg, received_ns: int) -> float:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is not None and (stamp.sec or stamp.nanosec):
        return stamp.sec + 1e-9 * stamp.nanosec
    return 1e-9 * received_ns


def read_bag(path, topics: str | None = None, rover: str = "planar") -> Log:
    """A bag as a `Log` (see the module docstring); `topics` the map's file (None: the
    default map). LogError (one line) for a bag that cannot be read, a map that names a topic,
    field or joint the bag lacks, a topic without messages, or no input at all."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogError(path, "no such file or folder")
    mapping, given = load_topics(topics)
    where = topics if given else path
    AnyReader, Stores, get_typestore = _rosbags()
    try:
        reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags' own errors for a bad bag vary
        raise LogError(path, f"not a readable ROS bag ({type(e).__name__}: {e})") from None
    try:
        available = {c.topic: c for c in reader.connections}
        if not given:
            mapping = {c: e for c, e in mapping.items() if e["topic"] in available}
        for c, e in mapping.items():
            if e["topic"] not in available:
                raise LogError(where, f"topic '{e['topic']}' is not in the bag (its topics: "
                                      f"{', '.join(sorted(available)) or 'none'})", column=c)
        samples = {c: ([], []) for c in mapping}
        by_topic: dict = {}
        for c, e in mapping.items():
            by_topic.setdefault(e["topic"], []).append(c)
        conns = [available[t] for t in by_topic]
        for conn, received, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            t = _stamp(msg, received)
            for c in by_topic[conn.topic]:
                e = mapping[c]
                samples[c][0].append(t)
                samples[c][1].append(_value(where, c, e, msg, conn.msgtype))
    finally:
        reader.close()
    empty = [c for c, (ts, _) in samples.items() if not ts]
    if empty:
        raise LogError(where, f"topic '{mapping[empty[0]]['topic']}' has no messages",
                       column=empty[0])
    # Metadata (noise levels, terrain) beside the bag as BAG.meta.json, as for a table.
    return Log(columns=_table(path, samples, rover), meta=read_sidecar(path.rstrip(os.sep)),
               path=path, rover=rover)


def read(path, topics: str | None = None, rover: str = "planar") -> Log:
    """A log from a table (`rover_jax.logs.read_log`) or a bag (`read_bag`, through the
    topic map in the file `topics`)."""
    if is_bag(path):
        return read_bag(path, topics, rover)
    if topics is not None:
        raise LogError(topics, f"a topic map is for ROS bags; {os.fspath(path)} is a table")
    return read_log(path, rover)


def _value(where, column, entry, msg, msgtype) -> float:
    field, scale = entry["field"], float(entry.get("scale", 1.0))
    names = list(getattr(msg, "name", ())) if "joint" in entry else None
    if names is not None and entry["joint"] not in names:
        raise LogError(where, f"joint '{entry['joint']}' is not in {msgtype} (its joints: "
                              f"{', '.join(names) or 'none'})", column=column)
    try:
        value = _field(msg, field)
        if names is not None:  # a JointState's array, by joint name (empty: not sampled)
            value = value[names.index(entry["joint"])] if len(value) else np.nan
        return scale * float(value)
    except (AttributeError, TypeError, ValueError, IndexError):
        raise LogError(where, f"{msgtype} has no numeric field '{field}'", column=column) from None


def _table(path, samples: dict, rover: str) -> dict:
    inputs = [c for c in samples if c in INPUT_COLUMNS]
    measured = [c for c in samples if c not in INPUT_COLUMNS]
    if not inputs:
        raise LogError(path, "the topic map gives no input column (the wheel torques)")
    if not measured:
        raise LogError(path, "the topic map gives no measured column")
    tick = {c: np.round(np.asarray(ts) / STAMP_RESOLUTION).astype(np.int64)
            for c, (ts, _) in samples.items()}
    start = max(int(tick[c].min()) for c in inputs)
    stop = max(int(tick[c].max()) for c in measured)
    grid = np.unique(np.concatenate(list(tick.values())))
    grid = grid[(grid >= start) & (grid <= stop)]
    if grid.size < 2:
        raise LogError(path, "no measured sample after the first message of every input")
    columns = {"t": (grid - grid[0]) * STAMP_RESOLUTION}
    for c in inputs:
        order = np.argsort(tick[c], kind="stable")
        k, v = tick[c][order], np.asarray(samples[c][1])[order]
        # Zero-order hold: the last message at or before each row.
        columns[c] = v[np.searchsorted(k, grid, side="right") - 1]
    for c in measured:
        col = np.full(grid.size, np.nan)
        k = tick[c]
        keep = (k >= start) & (k <= stop)
        col[np.searchsorted(grid, k[keep])] = np.asarray(samples[c][1])[keep]
        columns[c] = col
    validate_columns(path, columns, {}, rover)
    return columns
