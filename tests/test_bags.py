"""ROS bags as logs: a bag written here with `rosbags` (JointState, Imu, Odometry and Float64
topics; ROS 2 sqlite3 and MCAP, ROS 1) from a simulated field log reads back as that log, `convert` writes the same table,
a fit of the bag gives the CSV's estimates, and bad bags and maps exit 2 with one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rover_jax.cli import main
from rover_jax.logs import read_log

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from rover_jax.bags import read_bag  # noqa: E402

T0 = 1_700_000_000  # the bag's clock [s]: stamps are absolute, the log starts at 0
FIELD_CHANNELS = ("omega_f", "omega_r", "pitch_rate", "acc_x", "acc_z", "susp_f", "susp_r",
                  "arm", "x")


@pytest.fixture(scope="module")
def field_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("bag") / "field.csv"
    assert main(["simulate", "--excite", "--duration", "3", "--terrain", "iso8608:C,5",
                 "--set", "K_F=33000,C_x=18000,mu=0.75", "--sensors", "field", "--seed", "2",
                 "--out", str(path), "--quiet"]) == 0
    return read_log(str(path))


def _write_bag(log, path, storage=StoragePlugin.SQLITE3, skip_topics=(), ros1=False):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    cols = log.columns
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def stamp(t):
        ns = int(round((T0 + t) * 1e9))
        return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), ns

    def header(t):
        extra = {"seq": 0} if ros1 else {}  # a ROS 1 header counts its messages
        return T["std_msgs/msg/Header"](stamp=stamp(t)[0], frame_id="base_link", **extra)

    vec = T["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    writer = Writer1(path) if ros1 else Writer(path, version=9, storage_plugin=storage)
    with writer as w:
        conns = {name: w.add_connection(name, kind, typestore=ts) for name, kind in (
            ("/joint_states", "sensor_msgs/msg/JointState"), ("/imu", "sensor_msgs/msg/Imu"),
            ("/odom", "nav_msgs/msg/Odometry"), ("/suspension/front", "std_msgs/msg/Float64"),
            ("/suspension/rear", "std_msgs/msg/Float64")) if name not in skip_topics}

        def put(topic, kind, msg, t):
            if topic in conns:
                w.write(conns[topic], stamp(t)[1], serialize(msg, kind))

        for k, t in enumerate(log.t):
            js = T["sensor_msgs/msg/JointState"](
                header=header(t), name=["front_wheel", "rear_wheel", "arm"],
                position=np.array([0.0, 0.0, cols["arm"][k]]),
                velocity=np.array([cols["omega_f"][k], cols["omega_r"][k], 0.0]),
                effort=np.array([cols["torque_f"][k], cols["torque_r"][k], cols["torque_arm"][k]]))
            put("/joint_states", "sensor_msgs/msg/JointState", js, t)
            if np.isfinite(cols["pitch_rate"][k]):
                imu = T["sensor_msgs/msg/Imu"](
                    header=header(t),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=cov,
                    # x forward, y left, z up: a nose-up pitch rate is negative about y.
                    angular_velocity=vec(x=0.0, y=-cols["pitch_rate"][k], z=0.0),
                    angular_velocity_covariance=cov,
                    linear_acceleration=vec(x=cols["acc_x"][k], y=0.0, z=cols["acc_z"][k]),
                    linear_acceleration_covariance=cov)
                put("/imu", "sensor_msgs/msg/Imu", imu, t)
            if np.isfinite(cols["x"][k]):
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=cols["x"][k], y=0.0, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
                twist = T["geometry_msgs/msg/Twist"](linear=vec(x=0.0, y=0.0, z=0.0),
                                                     angular=vec(x=0.0, y=0.0, z=0.0))
                odom = T["nav_msgs/msg/Odometry"](
                    header=header(t), child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                                     covariance=np.zeros(36)))
                put("/odom", "nav_msgs/msg/Odometry", odom, t)
            for w_, c in (("front", "susp_f"), ("rear", "susp_r")):
                if np.isfinite(cols[c][k]):  # no header: stamped when the bag received it
                    put(f"/suspension/{w_}", "std_msgs/msg/Float64",
                        T["std_msgs/msg/Float64"](data=cols[c][k]), t)
    return path


@pytest.fixture(scope="module")
def bag(field_csv, tmp_path_factory):
    return _write_bag(field_csv, tmp_path_factory.mktemp("bags") / "run")


def _assert_same_table(log, ref):
    np.testing.assert_allclose(log.t, ref.t - ref.t[0], rtol=0, atol=1e-9)
    for c in ("torque_f", "torque_r", "torque_arm") + FIELD_CHANNELS:
        a, b = log.columns[c], ref.columns[c]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=c)
        np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=1e-12, atol=0,
                                   err_msg=c)


def test_a_bag_reads_back_as_the_log_it_was_written_from(bag, field_csv):
    _assert_same_table(read_bag(bag), field_csv)


def test_an_mcap_bag_reads_the_same(field_csv, tmp_path):
    path = _write_bag(field_csv, tmp_path / "mcap", storage=StoragePlugin.MCAP)
    mcap = next(path.glob("*.mcap"))
    _assert_same_table(read_bag(mcap), field_csv)


def test_a_ros1_bag_reads_the_same(field_csv, tmp_path):
    _assert_same_table(read_bag(_write_bag(field_csv, tmp_path / "run.bag", ros1=True)),
                       field_csv)


def test_convert_writes_the_table_and_it_round_trips(bag, field_csv, tmp_path):
    out = tmp_path / "run.parquet"
    pytest.importorskip("pyarrow")
    assert main(["convert", str(bag), "--out", str(out), "--quiet"]) == 0
    _assert_same_table(read_log(str(out)), field_csv)


def test_a_topic_map_picks_topics_fields_and_joints(bag, tmp_path, field_csv):
    topics = tmp_path / "map.json"
    topics.write_text(json.dumps({
        "torque_f": {"topic": "/joint_states", "field": "effort", "joint": "front_wheel"},
        "torque_r": {"topic": "/joint_states", "field": "effort", "joint": "rear_wheel"},
        "torque_arm": {"topic": "/joint_states", "field": "effort", "joint": "arm"},
        "pitch_rate": {"topic": "/imu", "field": "angular_velocity.y", "scale": -1},
    }))
    log = read_bag(bag, str(topics))
    assert set(log.columns) == {"t", "torque_f", "torque_r", "torque_arm", "pitch_rate"}
    a, b = log.columns["pitch_rate"], field_csv.columns["pitch_rate"]
    np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=1e-12)


@pytest.mark.parametrize("entry, fragment", [
    ({"topic": "/wheels", "field": "data"}, "topic '/wheels' is not in the bag"),
    ({"topic": "/imu", "field": "angular_velocity.w"}, "has no numeric field 'angular_velocity.w'"),
    ({"topic": "/joint_states", "field": "velocity", "joint": "middle_wheel"},
     "joint 'middle_wheel' is not in"),
    ({"topic": "/imu"}, "needs an object with 'topic' and 'field'"),
])
def test_bad_maps_exit_2_with_one_line(bag, tmp_path, capsys, entry, fragment):
    topics = tmp_path / "map.json"
    mapping = {"torque_f": {"topic": "/joint_states", "field": "effort", "joint": "front_wheel"},
               "torque_r": {"topic": "/joint_states", "field": "effort", "joint": "rear_wheel"},
               "torque_arm": {"topic": "/joint_states", "field": "effort", "joint": "arm"},
               "pitch_rate": entry}
    topics.write_text(json.dumps(mapping))
    out = tmp_path / "out.csv"
    assert main(["convert", str(bag), "--topics", str(topics), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not out.exists()


def test_bad_bags_exit_2_with_one_line(tmp_path, capsys, field_csv):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    empty = _write_bag(field_csv.__class__(columns={k: v[:0] for k, v in field_csv.columns.items()},
                                           meta={}), tmp_path / "empty")
    for path, fragment in ((junk, "not a readable ROS bag"), (empty, "has no messages"),
                           (tmp_path / "nope.mcap", "no such file")):
        out = tmp_path / "out.csv"
        assert main(["convert", str(path), "--out", str(out)]) == 2, path
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0], err
        assert not out.exists()


@pytest.mark.slow
def test_a_bag_is_fitted_to_the_estimates_of_its_csv(bag, field_csv, tmp_path):
    # The bag's sidecar carries the CSV's metadata (noise levels, terrain), as a user's would.
    (bag.parent / f"{bag.name}.meta.json").write_text(json.dumps(field_csv.meta))
    fits = {}
    for name, path in (("bag", str(bag)), ("csv", field_csv.path)):
        out = tmp_path / f"{name}.json"
        # No holdout: the log's one wheel burst (2.5 s) is what determines mu.
        assert main(["identify", path, "--terrain", "iso8608:C,5", "--fit", "K_F,C_x,mu",
                     "--holdout", "0", "--json", str(out), "--no-plots", "--quiet"]) == 0
        fits[name] = json.loads(out.read_text())["parameters"]
    # The bag's times are its stamps (nanoseconds on a 0.1 ms grid), the CSV's the simulator's
    # floats: equal to 1e-9 s, so the two fits stop at the same point up to the optimiser's
    # tolerance, a small fraction of each estimate's std.
    for n in ("K_F", "C_x", "mu"):
        a, b = fits["bag"][n], fits["csv"][n]
        assert a["identifiable"] and b["identifiable"], (n, a, b)
        assert abs(a["value"] - b["value"]) < 0.05 * b["std"], (n, a, b)
