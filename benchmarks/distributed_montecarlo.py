"""Monte Carlo over two processes against one process, on this machine.

The same `rover-jax montecarlo` run (planar, the short scenario, --n samples in chunks of
--chunk) is timed as one process with one CPU device per core and as two processes on a
localhost coordinator with one device each, alternating, each into a fresh folder with the
compilation cache warm (a first, untimed run of each fills it). Printed: the wall time of
each run and the ratio two-process / one-process per pair. Both layouts use every core; the
ratio is the cost of the distributed runtime (start-up, the barriers, process 0's merge),
not a speed-up.

    python benchmarks/distributed_montecarlo.py --n 1024 --chunk 256 --pairs 3
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time


def _env(devices: int) -> dict:
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count"))
    return dict(os.environ, XLA_FLAGS=flags, ROVER_JAX_CPU_DEVICES=str(devices),
                JAX_PLATFORMS="cpu")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _run(args: list[str], out: str, processes: int, cores: int) -> float:
    command = [sys.executable, "-m", "rover_jax", *args, "--out", out]
    t0 = time.perf_counter()
    if processes == 1:
        subprocess.run(command, env=_env(cores), check=True, capture_output=True)
    else:
        port = _port()
        procs = [subprocess.Popen(command + ["--coordinator", f"localhost:{port}",
                                             "--num-processes", str(processes),
                                             "--process-id", str(k)],
                                  env=_env(max(1, cores // processes)),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                 for k in range(processes)]
        for p in procs:
            _, err = p.communicate()
            if p.returncode:
                raise SystemExit(f"process failed ({p.returncode}): {err.decode()[-2000:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--pairs", type=int, default=3)
    a = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    args = ["montecarlo", "--n", str(a.n), "--chunk", str(a.chunk), "--duration",
            str(a.duration), "--vary", "K_F=x0.8:1.2,mu=0.6:0.9", "--no-plots", "--quiet"]
    root = tempfile.mkdtemp(prefix="rover-jax-dist-bench-")
    try:
        for processes in (1, 2):  # warm the compilation cache of both layouts
            _run(args, os.path.join(root, f"warm{processes}"), processes, cores)
        print(f"montecarlo --n {a.n} --chunk {a.chunk} --duration {a.duration}, {cores} cores")
        print("pair  one process [s]  two processes [s]  ratio two/one")
        for k in range(a.pairs):
            one = _run(args, os.path.join(root, f"one{k}"), 1, cores)
            two = _run(args, os.path.join(root, f"two{k}"), 2, cores)
            print(f"{k:4d}  {one:15.1f}  {two:17.1f}  {two / one:14.2f}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
