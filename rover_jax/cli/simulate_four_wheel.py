"""`rover-jax simulate --rover four-wheel`: the general-motion rover open-loop, one log.

Same log layout, schedule, chunked jitted rollout and metadata as the planar run
(rover_jax/cli/simulate_planar.py; both use rover_jax/cli/recording.py): row k holds the
measured outputs at t_k and the inputs (torque_fl.., steer_fl..) held from t_k to t_{k+1}; the
sidecar carries the true four-wheel parameters under "parameters" and "truth".

The rover moves in the horizontal plane, so the terrain's height profile is meaningless to it;
only `flat` is accepted (its friction scale would be honoured by the model).
"""

from __future__ import annotations

import math
import sys

import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..four_wheel.model import WHEELS
from ..four_wheel.params import parse_assignments, preset, to_dict
from ..four_wheel.rover import FOUR_WHEEL, INPUTS, OUTPUTS, initial_state
from ..logs import read_log, write_log
from ..terrain import parse_terrain_spec
from .recording import (
    bursts,
    log_columns,
    log_metadata,
    plot_run,
    random_steps,
    replay_schedule,
    run_with_progress,
    uniform_schedule,
    write_json,
)

EXCITE_HELP = """\
four-wheel --excite program (torques in N m, steering in rad, t in s, D = duration), chosen
to excite C_x, C_y and mu in one log:
  drive: front 4, rear 12 times cos(pi t / D) on every wheel (accelerate, then brake);
  steps: front 8, rear 24 times levels alternating +1, -0.6, held 0.4-1.2 s at random,
         independently per wheel (seeded by --seed): left/right differences yaw the body;
  bursts: every 4 s from t = 2.5 s a 0.3 s burst of 64 front, 192 rear (about 1.2 times the
         static friction limit mu F_z R), alternately driving and braking (x -0.55);
  steering: front 0.2 sin(2 pi (0.1 t + 0.45 t^2 / D)) (a 0.1 -> 1 Hz sweep), rear
         -0.08 sin(2 pi 0.37 t), both faded in over 0.5 s: cornering with side slip.
"""


def excitation(t: np.ndarray, duration: float, seed: int) -> np.ndarray:
    """The four-wheel --excite program at times t: (K, 8) = (torques (4), steering (4))."""
    D = max(float(duration), 1e-9)
    drive = np.cos(np.pi * np.clip(t / D, 0.0, 1.0))
    rng = np.random.default_rng([int(seed), 3])
    steps = random_steps(t, D, rng, 4)  # one per wheel
    burst = bursts(t, D)
    scale = np.array([1.0, 1.0, 3.0, 3.0])  # rear wheels have three times the radius
    T = np.stack([scale[i] * (4.0 * drive + 8.0 * steps[i] + 64.0 * burst) for i in range(4)],
                 axis=1)
    fade = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / 0.5, 0.0, 1.0))
    front = fade * 0.2 * np.sin(2 * np.pi * (0.1 * t + 0.45 * t**2 / D))
    rear = -fade * 0.08 * np.sin(2 * np.pi * 0.37 * t)
    return np.concatenate([T, np.stack([front, front, rear, rear], axis=1)], axis=1)


def _numbers(option: str, text: str, n: int, names: str) -> tuple[float, ...]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{option} expects {names} (numbers), got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option} expects {names} ({n} finite numbers), got {text!r}")
    return values


OWN_OPTIONS = ("steer",)


def run(args) -> int:
    """The four-wheel program of `rover-jax simulate` (the checks common to every rover have
    run already)."""
    overrides = parse_assignments(args.set)
    params = preset(args.preset, overrides, dtype=jnp.float64)
    dt = float(args.dt)
    if args.steer is not None and args.torque is None:
        raise UsageError("--steer goes with --torque (constant inputs)")

    log = None
    if args.inputs is not None:
        if args.rate is not None:
            raise UsageError("--rate cannot be combined with --inputs (the log's own sample "
                             "times are used)")
        log = read_log(args.inputs, rover="four_wheel", schedule=True)
    terrain_spec = args.terrain
    if terrain_spec is None:
        meta_terrain = log.meta.get("terrain") if log is not None else None
        terrain_spec = meta_terrain if isinstance(meta_terrain, str) else "flat"
    terrain = parse_terrain_spec(terrain_spec)
    if float(np.max(np.abs(np.asarray(terrain.heights)))) > 0.0:
        raise UsageError(f"--terrain {terrain_spec}: the four-wheel rover moves in the "
                         "horizontal plane; use a flat terrain")

    if log is not None:
        t, dts, substeps, n = replay_schedule(log, args.duration, dt)
        duration = float(t[-1] - t[0])
        rate = None
        # A schedule without steering columns drives straight ahead (logs.read_log).
        u = np.stack([log.columns[c][:n] if c in log.columns else np.zeros(n) for c in INPUTS],
                     axis=1)
        program = f"replay of {args.inputs}"
    else:
        duration = 10.0 if args.duration is None else float(args.duration)
        rate = 100.0 if args.rate is None else float(args.rate)
        t, dts, substeps = uniform_schedule(duration, rate, dt)
        if args.excite:
            u = excitation(t, duration, args.seed)
            program = "excite"
        else:
            torques = (0.0,) * 4 if args.torque is None else _numbers(
                "--torque", args.torque, 4, "T_FL,T_FR,T_RL,T_RR")
            steer = (0.0, 0.0) if args.steer is None else _numbers("--steer", args.steer, 2,
                                                                   "D_F,D_R")
            row = list(torques) + [steer[0], steer[0], steer[1], steer[1]]
            u = np.tile(np.array([row]), (t.size, 1))
            program = "torque " + ",".join(f"{v:g}" for v in torques) + (
                f" steer {steer[0]:g},{steer[1]:g}" if args.steer is not None else "")

    state0 = initial_state(params, args.v0)
    rows, wall = run_with_progress(params, terrain, state0, t, dts, u, substeps=substeps,
                                   scheme=args.scheme, duration=duration, quiet=args.quiet,
                                   rover=FOUR_WHEEL)
    columns, noise_std = log_columns(t, rows, INPUTS, OUTPUTS, args.noise, args.seed)

    truth = to_dict(params)
    meta = log_metadata(args, truth, overrides, terrain_spec, dt, substeps, rate, duration,
                        noise_std, program, columns, rover="four_wheel", load_transfer=False)
    summary = _summary(columns, truth, duration, wall, args.out)
    if args.out is not None:
        write_log(args.out, columns, meta)
    if args.json is not None:
        write_json(args.json, summary)
    if args.plot is not None:
        plot_run(args.plot, columns, f"four-wheel: {program}", _PANELS)
    if not args.quiet:
        print(f"simulate: {len(t)} rows, {duration:g} s, x {summary['distance_m']:+.3f} m, "
              f"y {summary['lateral_m']:+.3f} m, max |yaw rate| "
              f"{summary['max_abs_yaw_rate']:.3f} rad/s, wall {wall:.1f} s"
              + (f" -> {args.out}" if args.out else ""), file=sys.stderr)
    return 0


_PANELS = (
    (("x", "y"), "position [m]"), (("vx", "vy"), "velocity [m/s]"),
    (("yaw", "yaw_rate"), "yaw [rad], yaw rate [rad/s]"),
    (tuple(f"steer_{w}" for w in WHEELS), "steering [rad]"),
    (tuple(f"torque_{w}" for w in WHEELS), "torque [N m]"),
    (tuple(f"fy_{w}" for w in WHEELS), "lateral tyre force [N]"),
)


def _summary(columns, truth, duration, wall, out) -> dict:
    fz = np.stack([columns[f"fz_{w}"] for w in WHEELS])
    F = np.hypot(np.stack([columns[f"fx_{w}"] for w in WHEELS]),
                 np.stack([columns[f"fy_{w}"] for w in WHEELS]))
    return {
        "rows": int(columns["t"].size),
        "duration_s": float(duration),
        "distance_m": float(columns["x"][-1] - columns["x"][0]),
        "lateral_m": float(columns["y"][-1] - columns["y"][0]),
        "final_speed": float(np.hypot(columns["vx"][-1], columns["vy"][-1])),
        "max_abs_yaw_rate": float(np.max(np.abs(columns["yaw_rate"]))),
        "min_normal_load": float(np.min(fz)),
        "max_friction_use": float(np.max(F / np.maximum(truth["mu"] * fz, 1e-9))),
        "max_abs_torque": {f"torque_{w}": float(np.max(np.abs(columns[f"torque_{w}"])))
                           for w in WHEELS},
        "wall_s": float(wall),
        "out": out,
    }
