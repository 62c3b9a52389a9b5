"""`--distributed` for `montecarlo`, `sweep` and `tune`: the options, and the watch kept over
this process's share of the run (docs/design/distributed.md).

Every process of the run is the same command, started by the user's launcher. When the
command is given `--distributed` (or any of the explicit settings) it runs its work in a
child process and watches it: JAX's runtime stops a process from C++ (an abort, pages of
log) when it loses the coordinator or hears nothing from another process for `--timeout`
seconds, and only a parent can turn that into the one line on stderr that every other
failure of the command line is. The watch also keeps the runtime's own log lines out of the
command's output (they go to a file named on failure) and passes SIGTERM on to the child.
"""

from __future__ import annotations

import collections
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading

from ..distributed import DEFAULT_TIMEOUT_S, Settings

# Set in the child's environment: the child does the work instead of watching, and writes
# "K N" (its index and the run's size) into the file this names once it has joined the run.
CHILD_ENV = "ROVER_JAX_DISTRIBUTED_CHILD"
# Exit status of a run that lost one of its processes (docs/interfaces.md, Exit status).
LOST = 3

# The runtime's C++ log lines ("E1221 14:38:09.792 10211 file.cc:1549] ...") and gloo's
# connection notes; after a fatal one ("F...") everything is the dying process's report.
_LOG_LINE = re.compile(rb"^[IWEF]\d{4} \d\d:\d\d:\d\d\.\d+\s+\d+ \S+:\d+\]")
_FATAL = re.compile(rb"^F\d{4} |^\*\*\* Check failure")
_GLOO = re.compile(rb"^\[Gloo\] ")
# The gRPC detail the runtime appends to some of its log lines, on lines of their own.
_GRPC = re.compile(rb"^(Additional GRPC error information|:[A-Z_]+:Error received from peer)")


def add_arguments(p) -> None:
    g = p.add_argument_group(
        "several processes (jax.distributed; docs/tune.md, Several hosts)")
    g.add_argument("--distributed", action="store_true",
                   help="one of several processes of one run: under SLURM or Open MPI the "
                        "launcher's environment says which; elsewhere give the three below")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0, the same for every process (implies "
                        "--distributed)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="processes in the run")
    g.add_argument("--process-id", type=int, default=None, metavar="K",
                   help="this process's index, 0..N-1")
    g.add_argument("--timeout", type=int, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="how long a process may be unheard of (or the coordinator "
                        "unreachable at the start) before the others give up")


def wanted(args) -> bool:
    return bool(getattr(args, "distributed", False) or any(
        getattr(args, name, None) is not None
        for name in ("coordinator", "num_processes", "process_id")))


def settings(args) -> Settings:
    return Settings(args.coordinator, args.num_processes, args.process_id, args.timeout)


def is_child() -> bool:
    return bool(os.environ.get(CHILD_ENV))


def joined(index: int, count: int) -> None:
    """Tell the watching parent that this child has joined the run as process `index`."""
    with open(os.environ[CHILD_ENV], "w") as fh:
        fh.write(f"{index} {count}")


def _joined_as(path: str) -> tuple[int, int] | None:
    try:
        with open(path) as fh:
            index, count = (int(v) for v in fh.read().split())
        return index, count
    except (OSError, ValueError):
        return None


def supervise(argv: list[str], args) -> int:
    """Run the command in a child and watch it (see the module doc); returns its status."""
    fd, state = tempfile.mkstemp(prefix="rover-jax-process-")
    os.close(fd)
    env = dict(os.environ, **{CHILD_ENV: state, "PYTHONUNBUFFERED": "1"})
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # the runtime's info, warnings and errors
    child = subprocess.Popen([sys.executable, "-m", "rover_jax", *argv], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    runtime_log = collections.deque(maxlen=2000)
    fatal = threading.Event()

    def relay(stream, out):
        for line in iter(stream.readline, b""):
            if _FATAL.match(line):
                fatal.set()
            if fatal.is_set() or any(p.match(line) for p in (_LOG_LINE, _GLOO, _GRPC)):
                runtime_log.append(line)
                continue
            out.write(line)
            out.flush()

    threads = [threading.Thread(target=relay, args=(child.stdout, sys.stdout.buffer)),
               threading.Thread(target=relay, args=(child.stderr, sys.stderr.buffer))]
    for t in threads:
        t.start()
    forward = lambda signum, frame: child.send_signal(signum)  # noqa: E731
    previous = signal.signal(signal.SIGTERM, forward)
    # Ctrl-C reaches the child from the terminal itself; the parent only waits for it.
    previous_int = signal.signal(signal.SIGINT, lambda signum, frame: None)
    try:
        status = child.wait()
        for t in threads:
            t.join()
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        member = _joined_as(state)
        os.unlink(state)
    if status >= 0 and status != 134:
        return status  # the child said what happened (0, 1, 2, 3 or 130)
    log = _keep_log(runtime_log)
    where = f"; the runtime's messages are in {log}" if log else ""
    if member is None:
        what = (f"could not join the run at {args.coordinator or 'the launcher'}'s "
                f"coordinator (not reachable within --timeout {args.timeout} s, or gone)")
    elif fatal.is_set():
        what = (f"process {member[0]} of {member[1]} was stopped by JAX's distributed runtime: "
                "another process died or the coordinator is gone")
    else:
        what = f"process {member[0]} of {member[1]} was stopped by signal {-status}"
    print(f"rover-jax: error: {what}{resumable(args)}{where}", file=sys.stderr, flush=True)
    return LOST


def resumable(args) -> str:
    if getattr(args, "command", None) == "montecarlo":
        return f"; finished chunks stay in {args.out}: rerun to resume"
    return ""


def _keep_log(lines) -> str | None:
    if not lines:
        return None
    try:
        fd, path = tempfile.mkstemp(prefix="rover-jax-runtime-", suffix=".log")
        with os.fdopen(fd, "wb") as fh:
            fh.writelines(lines)
        return path
    except OSError:
        return None
