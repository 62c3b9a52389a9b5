import json
import os

import numpy as np
import pytest

from rover_jax import logs as L


def _columns(n=50, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1e-3, 2e-3, n))  # non-uniform sampling is allowed
    cols = {"t": t}
    for c in L.PLANAR_INPUTS + ("x", "pitch", "omega_f", "fz_r"):
        cols[c] = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8)
    cols["battery_v"] = rng.normal(size=n)  # unknown extra column: kept
    return cols


META = {"preset": "paper", "terrain": "sine:0.05,2", "seed": 3, "noise": {"x": 0.01},
        "units": {"pitch": "rad", "x": "m", "torque_f": "N m"}}


@pytest.mark.parametrize("ext", [".csv", ".npz", ".parquet"])
def test_round_trip(tmp_path, ext):
    cols = _columns()
    path = tmp_path / f"run1{ext}"
    L.write_log(path, cols, META)
    assert (tmp_path / f"run1{ext}.meta.json").exists()
    log = L.read_log(path)
    assert log.meta == META and log.path == str(path) and len(log) == 50
    assert list(log.columns)[0] == "t" and set(log.columns) == set(cols)
    for c, a in cols.items():
        assert log.columns[c].dtype == np.float64
        if ext == ".csv":
            np.testing.assert_allclose(log.columns[c], a, rtol=1e-15, atol=0)
        else:
            np.testing.assert_array_equal(log.columns[c], a)
    assert list(log.inputs) == list(L.PLANAR_INPUTS)
    assert list(log.outputs) == ["x", "pitch", "omega_f", "fz_r"]
    np.testing.assert_array_equal(log.t, log["t"])
    assert [f for f in os.listdir(tmp_path) if f.endswith(".tmp")] == []


@pytest.mark.parametrize("ext", [".csv", ".npz", ".parquet"])
def test_missing_samples_round_trip(tmp_path, ext):
    """A measured column sampled at a tenth of the rate (the rest NaN) is written (an empty
    cell in CSV, a null in Parquet) and read back with the same cells missing."""
    if ext == ".parquet":
        pytest.importorskip("pyarrow")
    cols = _columns()
    cols["x"] = np.where(np.arange(50) % 10 == 0, cols["x"], np.nan)
    path = tmp_path / f"rates{ext}"
    L.write_log(path, cols)
    log = L.read_log(path)
    np.testing.assert_array_equal(np.isnan(log.columns["x"]), np.isnan(cols["x"]))
    np.testing.assert_allclose(log.columns["x"][::10], cols["x"][::10], rtol=1e-15, atol=0)
    if ext == ".csv":
        assert ",," in path.read_text() or ",\n" in path.read_text()
    if ext == ".parquet":
        import pyarrow.parquet as pq
        assert pq.read_table(path).column("x").null_count == 45


def test_missing_input_sample_is_refused_on_write(tmp_path):
    cols = _columns()
    cols["torque_r"] = cols["torque_r"].copy()
    cols["torque_r"][3] = np.nan
    with pytest.raises(L.LogError, match="column 'torque_r' row 4: nan is not finite"):
        L.write_log(tmp_path / "bad.csv", cols)
    assert not (tmp_path / "bad.csv").exists()


def test_csv_is_exact_with_17_digits(tmp_path):
    cols = _columns(seed=4)
    L.write_log(tmp_path / "a.csv", cols)
    log = L.read_log(tmp_path / "a.csv")
    for c, a in cols.items():
        np.testing.assert_array_equal(log.columns[c], a)
    assert log.meta == {}


def test_parquet_metadata_without_sidecar(tmp_path):
    L.write_log(tmp_path / "a.parquet", _columns(), META)
    os.unlink(tmp_path / "a.parquet.meta.json")
    assert L.read_log(tmp_path / "a.parquet").meta == META


def test_csv_comments_skipped(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("# recorded on sol 12\n# rover: planar\nt,torque_f,torque_r,torque_arm,x\n"
                 "0.0,1,2,3,0.5\n# a comment mid-table\n\n0.1,1,2,3,0.25\n")
    log = L.read_log(p)
    np.testing.assert_array_equal(log.t, [0.0, 0.1])
    np.testing.assert_array_equal(log["x"], [0.5, 0.25])


def test_arm_locked_and_four_wheel(tmp_path):
    p = tmp_path / "locked.csv"
    p.write_text("t,torque_f,torque_r,z\n0,1,2,3\n1,1,2,3\n")
    with pytest.raises(L.LogError, match="torque_arm"):
        L.read_log(p)
    (tmp_path / "locked.meta.json").write_text(json.dumps({"arm_locked": True}))
    assert list(L.read_log(p).outputs) == ["z"]

    n = 4
    cols = {"t": np.arange(n) * 0.01}
    cols.update({c: np.ones(n) for c in L.FOUR_WHEEL_INPUTS + ("yaw", "vy")})
    L.write_log(tmp_path / "fw.npz", cols)
    log = L.read_log(tmp_path / "fw.npz", rover="four_wheel")
    assert list(log.outputs) == ["yaw", "vy"] and len(log.inputs) == 8
    del cols["steer_rr"]
    L.write_log(tmp_path / "fw2.npz", cols)
    with pytest.raises(L.LogError, match="steer_rr"):
        L.read_log(tmp_path / "fw2.npz", rover="four_wheel")


HEAD = "t,torque_f,torque_r,torque_arm,pitch\n"


@pytest.mark.parametrize("body, meta, fragment", [
    ("", None, "empty file"),
    ("# only a comment\n", None, "empty file"),
    (HEAD, None, "no data rows"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,2,abc,0.1\n", None, "column 'torque_arm' row 2: cannot parse 'abc'"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,2,3\n", None, "row 2: 4 values, header has 5"),
    ("torque_f,torque_r,torque_arm,pitch\n1,2,3,0.1\n", None, "column 't'"),
    (HEAD + "".join(f"{i * 0.1},1,2,3,0.1\n" for i in range(16))
     + "1.6,1,2,nan,0.1\n", None, "column 'torque_arm' row 17: NaN"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,,3,0.1\n", None, "column 'torque_r' row 2: NaN"),
    (HEAD + "0,1,2,3,0.1\n,1,2,3,0.1\n", None, "column 't' row 2: NaN"),
    (HEAD + "0,1,2,3,\n0.1,1,2,3,\n", None, "column 'pitch': has no sample"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,2,3,-inf\n", None, "column 'pitch' row 2: -inf"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,inf,3,0.1\n", None, "column 'torque_r' row 2: inf"),
    (HEAD + "0,1,2,3,0.1\n0.1,1,2,3,0.1\n0.1,1,2,3,0.1\n", None, "column 't' row 3"),
    (HEAD + "0,1,2,3,0.1\n0.2,1,2,3,0.1\n0.1,1,2,3,0.1\n", None, "strictly increasing"),
    ("t,torque_f,torque_arm,pitch\n0,1,3,0.1\n", None, "column 'torque_r': required"),
    ("t,torque_f,torque_r,torque_arm,foo\n0,1,2,3,0.1\n", None, "no measured output"),
    (HEAD + "0,1,2,3,5\n", {"units": {"pitch": "deg"}},
     "column 'pitch': is in deg; rover-jax logs are SI (rad)"),
    (HEAD + "0,1,2,3,5\n", {"units": {"t": "ms"}}, "column 't': is in ms"),
    (HEAD + "0,1,2,3,5\n", {"units": {"torque_f": "kN m"}}, "(N m)"),
    ("t,torque_f,torque_r,torque_arm,pitch_rate\n0,1,2,3,5\n",
     {"units": {"pitch_rate": "deg/s"}}, "SI (rad/s)"),
])
def test_bad_csv(tmp_path, body, meta, fragment):
    p = tmp_path / "log.csv"
    p.write_text(body)
    if meta is not None:
        (tmp_path / "log.meta.json").write_text(json.dumps(meta))
    with pytest.raises(L.LogError) as e:
        L.read_log(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(str(p) + ": ")
    assert fragment in msg, msg


def test_units_accepted(tmp_path):
    p = tmp_path / "u.csv"
    p.write_text(HEAD + "0,1,2,3,5\n")
    (tmp_path / "u.meta.json").write_text(json.dumps(
        {"units": {"pitch": "rad", "t": "s", "torque_f": "N*m", "torque_r": "Nm"}}))
    assert L.read_log(p).meta["units"]["pitch"] == "rad"


def test_missing_file_and_bad_extension(tmp_path):
    with pytest.raises(L.LogError, match="no such file") as e:
        L.read_log(tmp_path / "nope.csv")
    assert "nope.csv" in str(e.value)
    with pytest.raises(L.LogError, match="unknown log format"):
        L.read_log(tmp_path / "x.txt")
    with pytest.raises(L.LogError, match="unknown log format"):
        L.write_log(tmp_path / "x.txt", _columns())
    assert not (tmp_path / "x.txt").exists()


def test_bad_npz_and_parquet(tmp_path):
    cols = _columns()
    cols["x"] = cols["x"].copy()
    cols["torque_f"] = cols["torque_f"].copy()
    cols["torque_f"][4] = np.nan
    np.savez(tmp_path / "n.npz", **cols)
    with pytest.raises(L.LogError, match=r"n\.npz: column 'torque_f' row 5: NaN"):
        L.read_log(tmp_path / "n.npz")
    np.savez(tmp_path / "m.npz", t=np.arange(3.0), x=np.ones((3, 2)))
    with pytest.raises(L.LogError, match="column 'x': has shape"):
        L.read_log(tmp_path / "m.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(L.LogError, match="not a readable NPZ"):
        L.read_log(tmp_path / "junk.npz")

    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq
    t = pa.table({"t": [0.0, 1.0, 0.5], "torque_f": [1.0] * 3, "torque_r": [1.0, None, 1.0],
                  "torque_arm": [1.0] * 3, "z": [0.0, None, 1.0]})
    pq.write_table(t, tmp_path / "p.parquet")
    with pytest.raises(L.LogError, match=r"p\.parquet: column 'torque_r' row 2: NaN"):
        L.read_log(tmp_path / "p.parquet")


def test_missing_pyarrow_message(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("pyarrow"):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(L.LogError, match=r"parquet extra: pip install .rover-jax\[parquet\]."):
        L.write_log(tmp_path / "a.parquet", _columns())
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("ext", [".csv", ".npz", ".parquet"])
def test_invalid_columns_write_nothing(tmp_path, ext):
    cols = _columns()
    cols["pitch"] = cols["pitch"].copy()
    cols["pitch"][7] = np.inf
    with pytest.raises(L.LogError) as e:
        L.write_log(tmp_path / f"bad{ext}", cols, META)
    assert "column 'pitch' row 8" in str(e.value) and "\n" not in str(e.value)
    cols = _columns()
    cols["x"] = cols["x"][:-1]
    with pytest.raises(L.LogError, match="column 'x'"):
        L.write_log(tmp_path / f"bad{ext}", cols, META)
    with pytest.raises(L.LogError, match="column 't'"):
        L.write_log(tmp_path / f"bad{ext}", {"x": np.ones(3)})
    assert os.listdir(tmp_path) == []


def test_failure_mid_write_leaves_no_file(tmp_path, monkeypatch):
    path = tmp_path / "run.csv"

    def half_then_fail(fh, data):
        np.savetxt(fh, data[: len(data) // 2], fmt="%.17g", delimiter=",")
        raise OSError("disk full")

    monkeypatch.setattr(L, "_write_csv_body", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        L.write_log(path, _columns(), META)
    assert os.listdir(tmp_path) == []  # no table, no sidecar, no temporary file

    # Overwriting an existing log: a failed write keeps the old one intact.
    monkeypatch.undo()
    old = _columns(seed=1)
    L.write_log(path, old, {"seed": 1})
    monkeypatch.setattr(L, "_write_csv_body", half_then_fail)
    with pytest.raises(OSError):
        L.write_log(path, _columns(seed=2), {"seed": 2})
    monkeypatch.undo()
    log = L.read_log(path)
    np.testing.assert_array_equal(log.t, old["t"])
    assert log.meta == {"seed": 1}
    assert sorted(os.listdir(tmp_path)) == ["run.csv", "run.csv.meta.json"]


def test_stale_sidecar_removed_when_meta_none(tmp_path):
    L.write_log(tmp_path / "a.npz", _columns(), META)
    L.write_log(tmp_path / "a.npz", _columns())
    assert L.read_log(tmp_path / "a.npz").meta == {}


def test_each_format_keeps_its_own_sidecar(tmp_path):
    L.write_log(tmp_path / "demo.csv", _columns(seed=1), {"made": "csv"})
    L.write_log(tmp_path / "demo.npz", _columns(seed=2), {"made": "npz"})
    csv_side, npz_side = tmp_path / "demo.csv.meta.json", tmp_path / "demo.npz.meta.json"
    assert json.loads(csv_side.read_text()) == {"made": "csv"}
    assert json.loads(npz_side.read_text()) == {"made": "npz"}
    assert L.read_log(tmp_path / "demo.csv").meta == {"made": "csv"}
    assert L.read_log(tmp_path / "demo.npz").meta == {"made": "npz"}
    assert not (tmp_path / "demo.meta.json").exists()


def test_old_sidecar_name_still_read(tmp_path):
    L.write_log(tmp_path / "old.csv", _columns())
    (tmp_path / "old.meta.json").write_text(json.dumps({"seed": 9}))
    assert L.find_sidecar(tmp_path / "old.csv") == str(tmp_path / "old.meta.json")
    assert L.read_log(tmp_path / "old.csv").meta == {"seed": 9}
    # The new name wins over the old one.
    (tmp_path / "old.csv.meta.json").write_text(json.dumps({"seed": 10}))
    assert L.read_log(tmp_path / "old.csv").meta == {"seed": 10}
    # Rewriting the log replaces the old-style sidecar that only it can own...
    L.write_log(tmp_path / "old.csv", _columns(), {"seed": 11})
    assert not (tmp_path / "old.meta.json").exists()
    # ...but not one that another format of the same stem may own.
    L.write_log(tmp_path / "both.npz", _columns())
    (tmp_path / "both.meta.json").write_text(json.dumps({"seed": 12}))
    L.write_log(tmp_path / "both.csv", _columns(), {"seed": 13})
    assert L.read_log(tmp_path / "both.npz").meta == {"seed": 12}
    assert L.read_log(tmp_path / "both.csv").meta == {"seed": 13}


def test_shipped_example_log_has_its_sidecar():
    from importlib import resources

    data = resources.files("rover_jax") / "data"
    assert (data / "example_log.csv.meta.json").is_file()
    log = L.read_log(str(data / "example_log.csv"))
    assert log.meta["generator"] == "rover-jax simulate" and log.meta["truth"]["K_F"] > 0


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_written_files_have_the_umask_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        L.write_log(tmp_path / "m.csv", _columns(), META)
        (tmp_path / "plain").write_text("x")  # what open() gives
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    assert os.stat(tmp_path / "plain").st_mode & 0o777 == want
    assert os.stat(tmp_path / "m.csv").st_mode & 0o777 == want
    assert os.stat(tmp_path / "m.csv.meta.json").st_mode & 0o777 == want


def test_schedule_needs_only_the_wheel_torques(tmp_path):
    t = np.arange(5) * 0.02
    L.write_log(tmp_path / "s.csv", {"t": t, "torque_f": np.ones(5), "torque_r": 2 * np.ones(5)})
    with pytest.raises(L.LogError, match="torque_arm"):
        L.read_log(tmp_path / "s.csv")  # a log to fit needs the arm torque and an output
    sched = L.read_log(tmp_path / "s.csv", schedule=True)
    assert list(sched.inputs) == ["torque_f", "torque_r"] and sched.outputs == {}
    np.testing.assert_array_equal(sched["torque_r"], 2.0)
    L.write_log(tmp_path / "f.csv", {"t": t, "torque_f": np.ones(5)})
    with pytest.raises(L.LogError, match="'torque_r'.*missing"):
        L.read_log(tmp_path / "f.csv", schedule=True)
