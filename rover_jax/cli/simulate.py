"""`rover-jax simulate`: run one scenario of a rover open-loop and write a log
(docs/interfaces.md, Command line).

The options common to every rover are parsed and checked here; each rover's program (its
input programs, its summary, its figure) is a module of its own, looked up by the rover's
registry name in PROGRAMS. Options that only one rover's program reads are refused for the
others, naming the rover they belong to.
"""

from __future__ import annotations

import argparse
import math
import os

import jax

from .. import rovers
from ..errors import UsageError
from ..extras import require
from ..logs import LOG_FORMATS
from ..terrain import TERRAIN_KINDS
from . import simulate_four_wheel, simulate_planar

# Each program module has EXCITE_HELP, OWN_OPTIONS (argument names only it reads) and run(args).
PROGRAMS = {"planar": simulate_planar, "four-wheel": simulate_four_wheel}


def _per_rover(listing) -> str:
    return "; ".join(f"{name}: {', '.join(listing(rovers.get(name)))}" for name in PROGRAMS)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate", help="run a scenario and write a log",
        description="Simulate a rover open-loop and write a log (CSV, Parquet or NPZ) whose "
                    "metadata carries the true parameters.",
        epilog="\n".join(program.EXCITE_HELP for program in PROGRAMS.values())
               + "\nNoise: --noise LEVEL adds Gaussian noise to every measured output column "
               "with std = LEVEL times the std of that clean column over the run (LEVEL 0.01 = "
               "1%); the per-column std is written to the metadata 'noise_std'. Inputs and t are "
               "never noisy.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rover", choices=rovers.names(), default="planar",
                   help="rover model (default: planar; four-wheel: the general-motion rover of "
                        "docs/model.md 9, open-loop torques and steering)")
    p.add_argument("--preset", default="paper",
                   help="parameter preset: " + _per_rover(lambda m: m.parameters.presets))
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (repeatable or comma-separated); names: "
                        + _per_rover(lambda m: m.parameters.names))
    p.add_argument("--terrain", default=None, metavar="SPEC",
                   help=f"terrain: {TERRAIN_KINDS}; default flat (with --inputs: the log's own "
                        "metadata terrain if it has one)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated time [s] (default: 10; with --inputs the log's span)")
    p.add_argument("--dt", type=float, default=1e-3, metavar="S",
                   help="integration step [s] (default: 1e-3)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="log sample rate [Hz] (default: 100); 1/(rate dt) must be an integer. "
                        "Not with --inputs, which logs at the input log's own times")
    p.add_argument("--v0", type=float, default=0.0, metavar="V",
                   help="initial forward speed [m/s] from the static equilibrium, wheels rolling "
                        "without slip (default: 0, at rest)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--inputs", metavar="LOG",
                     help="replay the input columns (torque_f, torque_r, torque_arm) of LOG "
                          "open-loop, zero-order hold between its samples; LOG may be a bare "
                          "schedule of t and the wheel torques; without torque_arm the arm "
                          "servo holds psi0 (four-wheel: without steer_* columns, straight)")
    src.add_argument("--torque", default=None, metavar="T_F,T_R",
                     help="constant wheel torques [N m] (default: 0,0); the arm servo holds psi0 "
                          "(four-wheel: T_FL,T_FR,T_RL,T_RR)")
    src.add_argument("--excite", action="store_true",
                     help="rich excitation for identification (chirps, steps, arm motion; "
                          "see below)")
    p.add_argument("--steer", default=None, metavar="D_F,D_R",
                   help="four-wheel only, with --torque: constant front and rear steering [rad]")
    p.add_argument("--noise", type=float, default=0.0, metavar="LEVEL",
                   help="relative sensor noise (see below; default 0)")
    p.add_argument("--sensors", default=None, metavar="field|FILE.json",
                   help="planar only: write what field sensors record instead of the model's "
                        "states, each channel at its own rate (the others' cells empty) with "
                        "its own noise, offset and latency; 'field' is encoders, gyro with a "
                        "bias, accelerometer, struts at 50 Hz, arm encoder and x at 10 Hz "
                        "(rover_jax/sensors.py), FILE.json a set of your own "
                        "{CHANNEL: {rate, noise, offset, delay}}. Not with --noise")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and the --excite steps")
    p.add_argument("--scheme", choices=("imex", "rk4"), default="imex",
                   help="integrator (default: imex; rk4 needs dt near 1e-5 for stiff tyres)")
    p.add_argument("--out", metavar="FILE", help="log to write: .csv, .parquet or .npz")
    p.add_argument("--json", metavar="FILE", help="write summary numbers as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure of the main channels")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p



def run(args) -> int:
    jax.config.update("jax_enable_x64", True)
    for name in ("--dt", "--rate", "--duration"):
        _check_positive(name, getattr(args, name[2:]))
    if not (math.isfinite(args.v0)):
        raise UsageError(f"--v0 must be finite, got {args.v0}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise UsageError(f"--noise must be a non-negative number, got {args.noise}")
    _check_output_paths(args)
    rover = getattr(args, "rover", "planar")
    for other, program in PROGRAMS.items():
        if other == rover:
            continue
        for option in program.OWN_OPTIONS:
            if getattr(args, option, None) is not None:
                raise UsageError(f"--{option} is for the {other} rover (this run: --rover {rover})")
    return PROGRAMS[rover].run(args)


def _check_positive(name: str, value) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name} must be a positive number, got {value}")


def _check_output_paths(args) -> None:
    if args.out is not None:
        ext = os.path.splitext(args.out)[1].lower()
        if ext not in LOG_FORMATS:
            raise UsageError(f"--out {args.out}: unknown log format {ext or '(none)'!r}; use "
                             ".csv, .parquet or .npz")
    for opt, path in (("--out", args.out), ("--json", args.json), ("--plot", args.plot)):
        if path is not None:
            d = os.path.dirname(os.path.abspath(path))
            if not os.path.isdir(d):
                raise UsageError(f"{opt} {path}: directory {d} does not exist")
    if args.plot is not None and not args.plot.lower().endswith(".png"):
        raise UsageError(f"--plot {args.plot}: expected a .png file name")
    # The asked-for outputs' extras, checked before the run rather than after it.
    if args.plot is not None:
        require("plot", "--plot")
    if args.out is not None and args.out.lower().endswith(".parquet"):
        require("parquet", f"--out {args.out}")
