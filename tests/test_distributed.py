"""Several processes, one run (rover_jax.distributed, `--distributed`): two processes on this
machine, a localhost coordinator and one CPU device each, against one process.

- Monte Carlo: two processes give the one-process folder bit for bit; two processes that stop
  early and one process that resumes give it too; a process killed mid-run (the coordinator
  or the other) leaves the survivor with one line on stderr and status 3 within the
  heartbeat timeout, and a folder that one process then completes to the same bits.
- tune: the gains after three steps equal one process's over the same two devices.
- Bad settings are one line and status 2; an unreachable coordinator is one line and 3.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from rover_jax.distributed import share

MC = ["montecarlo", "--n", "48", "--chunk", "4", "--seed", "7", "--duration", "1",
      "--vary", "K_F=x0.8:1.2,mu=0.6:0.9", "--no-plots", "--timeout", "15"]
TIMEOUT = 15  # the heartbeat timeout given above [s]


def _env(devices: int = 1) -> dict:
    # The device count is set through ROVER_JAX_CPU_DEVICES alone (an XLA_FLAGS count wins).
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count"))
    return dict(os.environ, XLA_FLAGS=flags, ROVER_JAX_CPU_DEVICES=str(devices),
                JAX_PLATFORMS="cpu")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _command(args):
    return [sys.executable, "-m", "rover_jax", *args]


def _start(args, n=2, devices=1):
    """n processes of one run, each its own process group (so a test can kill one whole)."""
    port = _free_port()
    return [subprocess.Popen(_command(args + ["--coordinator", f"localhost:{port}",
                                              "--num-processes", str(n), "--process-id", str(k)]),
                             env=_env(devices), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True)
            for k in range(n)]


def _finish(procs, timeout=600):
    out = []
    for p in procs:
        o, e = p.communicate(timeout=timeout)
        out.append((p.returncode, o, e))
    return out


def _alone(args, devices=1):
    r = subprocess.run(_command(args), env=_env(devices), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _chunks(folder) -> dict:
    files = sorted(f for f in os.listdir(folder) if f.startswith("chunk_"))
    return {f: dict(np.load(os.path.join(folder, f))) for f in files}


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and len(a) == 12
    for f in a:
        assert a[f].keys() == b[f].keys()
        for k in a[f]:
            np.testing.assert_array_equal(a[f][k], b[f][k], err_msg=f"{f} {k}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The one-process run: its chunks and its summary."""
    out = tmp_path_factory.mktemp("mc") / "one"
    _alone(MC + ["--out", str(out), "--json", str(out) + ".json"])
    return _chunks(out), json.loads(open(str(out) + ".json").read())["summary"]


def test_share_splits_every_index_once():
    for n in (0, 1, 5, 12, 13):
        for count in (1, 2, 3, 5):
            parts = [share(n, k, count) for k in range(count)]
            assert [i for p in parts for i in p] == list(range(n))
            assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_montecarlo_two_processes_equal_one(reference, tmp_path):
    chunks, summary = reference
    out = tmp_path / "two"
    results = _finish(_start(MC + ["--out", str(out), "--json", str(tmp_path / "two.json")]))
    for status, _, err in results:
        assert status == 0, err[-3000:]
    _same(chunks, _chunks(out))
    # Process 0 merged the folder: the summary is the one process's, number for number.
    assert json.loads((tmp_path / "two.json").read_text())["summary"] == summary
    # Each process said which chunks it computed, and they split the run between them.
    assert "[process 0/2] chunk 1/12" in results[0][2]
    assert "[process 1/2] chunk 7/12" in results[1][2]
    # The runtime's own log lines stay out of the output.
    assert not any("[Gloo]" in o + e or "coordination_service" in e for _, o, e in results)

    # Two processes that stop after one chunk each, then one process: the same bits.
    part = tmp_path / "part"
    for status, _, err in _finish(_start(MC + ["--out", str(part), "--max-chunks", "1"])):
        assert status == 0, err[-3000:]
    assert len(_chunks(part)) == 2
    r = _alone(MC + ["--out", str(part)])
    assert "resumed from 2 finished chunk(s) of 12" in r.stderr
    _same(chunks, _chunks(part))


@pytest.mark.parametrize("victim", [1, 0])
def test_a_killed_process_stops_the_other_with_one_line(reference, tmp_path, victim):
    out = tmp_path / "killed"
    procs = _start(MC + ["--out", str(out)])
    # Kill the victim once a chunk of its own is on disk: it is in the middle of its share.
    first_own = out / ("chunk_00006.npz" if victim == 1 else "chunk_00000.npz")
    deadline = time.monotonic() + 300
    while not first_own.exists():
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.02)
    os.killpg(procs[victim].pid, signal.SIGKILL)
    killed_at = time.monotonic()
    survivor = procs[1 - victim]
    _, err = survivor.communicate(timeout=TIMEOUT + 120)
    waited = time.monotonic() - killed_at
    procs[victim].communicate()
    assert survivor.returncode == 3, err[-3000:]
    lines = [line for line in err.splitlines() if not line.startswith("[process")]
    assert len(lines) == 1, err[-3000:]
    assert lines[0].startswith("rover-jax: error:") and "rerun to resume" in lines[0]
    assert waited < TIMEOUT + 60  # no hang past the heartbeat timeout
    assert len(_chunks(out)) < 12
    # What the run left is a folder one process completes to the one-process bits.
    _alone(MC + ["--out", str(out)])
    _same(reference[0], _chunks(out))


def test_tune_two_processes_hold_the_gains_of_one(tmp_path):
    args = ["tune", "--steps", "3", "--train", "2", "--val", "2", "--duration", "0.4",
            "--no-plots", "--timeout", "60"]
    _alone(args + ["--out", str(tmp_path / "one" / "gains.json")], devices=2)
    results = _finish(_start(args + ["--out", str(tmp_path / "two" / "gains.json")]))
    for status, _, err in results:
        assert status == 0, err[-3000:]
    # Every process took the same steps (the progress lines of each say so, but for the
    # wall time that ends them).
    steps = [[line.split("]", 1)[1].rsplit("  ", 1)[0] for line in err.splitlines()
              if " step " in line] for _, _, err in results]
    assert len(steps[0]) == 4 and steps[0] == steps[1]
    one = json.loads((tmp_path / "one" / "gains.json").read_text())
    two = json.loads((tmp_path / "two" / "gains.json").read_text())
    for name in ("M_des", "K_d", "K_p", "K_F"):
        np.testing.assert_allclose(np.asarray(two[name]), np.asarray(one[name]), rtol=1e-6,
                                   atol=0, err_msg=name)
    assert two["meta"]["validation_mean_after"] == pytest.approx(
        one["meta"]["validation_mean_after"], rel=1e-6)


@pytest.mark.parametrize("extra, message", [
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"],
     "--process-id must be in 0..1"),
    (["--distributed"], "--distributed"),
])
def test_bad_settings_are_one_line(tmp_path, extra, message):
    env = {k: v for k, v in _env().items() if not k.startswith(("SLURM_", "OMPI_"))}
    r = subprocess.run(_command(MC + ["--out", str(tmp_path / "mc")] + extra), env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-3000:]
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr


def test_an_unreachable_coordinator_is_one_line(tmp_path):
    args = MC + ["--out", str(tmp_path / "mc"), "--coordinator", f"localhost:{_free_port()}",
                 "--num-processes", "2", "--process-id", "1", "--timeout", "3"]
    r = subprocess.run(_command(args), env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr[-3000:]
    assert len(r.stderr.strip().splitlines()) == 1 and "could not join" in r.stderr
