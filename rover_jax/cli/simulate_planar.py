"""`rover-jax simulate --rover planar`: the planar rover open-loop, one log.

Log layout. Row k holds the measured outputs at t_k and the inputs applied from t_k to
t_{k+1}; the first row is the initial state. Inputs are held constant over each log interval
(zero-order hold at the log's own sample times) and integrated in `substeps` steps of --dt,
so a log is an exact record of what was applied: replaying it with `--inputs` reproduces its
outputs to rounding. The arm servo (when used) is evaluated once per log interval from the
state at its start, through the rollout's `policy` hook, for the same reason.

The rollout runs in chunks of fixed length (one jitted function, compiled once and reused
for every chunk and every run with the same shapes), carrying the state, so a long run can
report progress.
"""

from __future__ import annotations

import math
import sys

import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..logs import (
    PLANAR_INPUTS,
    PLANAR_OUTPUTS,
    PLANAR_SENSORS,
    read_log,
    write_log,
)
from ..planar import initial_state
from ..planar.params import parse_assignments, preset, to_dict
from ..planar.servo import SERVO_D, SERVO_K, SERVO_MAX_INTERVAL, arm_servo
from ..sensors import load_sensors, motor_columns, sensor_columns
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

OWN_OPTIONS = ("sensors",)

EXCITE_HELP = """\
--excite program (wheel torques in N m, arm in rad, t in s, D = duration):
wheel torque = drive + chirp + steps, on each wheel:
  drive: front 4, rear 12 times cos(pi t / D) (40 N of traction per wheel at the start,
         braking by the end);
  chirp: amplitude front 15, rear 45; linear chirp 0.2 -> 5 Hz over D on the front wheel and
         5 -> 0.2 Hz on the rear, so the two wheel inputs are not collinear;
  steps: front 10, rear 30 times a level alternating +1, -0.6, held 0.4-1.2 s at random
         (seeded by --seed, independently per wheel): positive on average, so the rover
         rolls forward, some 5-10 m over 10 s;
  bursts: every 4 s from t = 2.5 s, a 0.3 s burst (raised-cosine edges) of 130 front and
         360 rear, alternately driving (x 1) and braking (x -0.55): driving at about 1.2
         times the friction limit mu F_z R of the preset, so the wheels spin up and the tyres
         saturate briefly (what makes mu identifiable); braking near the limit can still
         lock a wheel and spin it backwards for a moment (the rear wheel reaches -50 rad/s
         at t = 14.7 s in the example log). Between bursts peak |torque| is <= 29 front and
         <= 87 rear, tractions well inside the Dugoff linear range.
arm: the servo tracks psi0 + 0.25 sin(2 pi 0.3 t) + 0.12 sin(2 pi 1.1 t) rad, faded in over
  the first 0.5 s."""


# ---------------------------------------------------------------------------------------------
# Input programs (numpy, sampled at the log times: one row per log interval)


def excitation(t: np.ndarray, duration: float, seed: int) -> np.ndarray:
    """The --excite program at times t: (K, 3) = (T_F [N m], T_R [N m], psi_ref - psi0 [rad])."""
    D = max(float(duration), 1e-9)
    drive = np.cos(np.pi * np.clip(t / D, 0.0, 1.0))
    f0, f1 = 0.2, 5.0
    up = np.sin(2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / D))
    down = np.sin(2 * np.pi * (f1 * t + 0.5 * (f0 - f1) * t**2 / D) + 0.7)
    rng = np.random.default_rng([int(seed), 1])
    steps = random_steps(t, D, rng, 2)  # one per wheel
    burst = bursts(t, D)
    T_F = 4.0 * drive + 15.0 * up + 10.0 * steps[0] + 130.0 * burst
    T_R = 12.0 * drive + 45.0 * down + 30.0 * steps[1] + 360.0 * burst
    fade = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / 0.5, 0.0, 1.0))
    arm = fade * (0.25 * np.sin(2 * np.pi * 0.3 * t) + 0.12 * np.sin(2 * np.pi * 1.1 * t))
    return np.stack([T_F, T_R, arm], axis=1)


def _parse_torque(text: str | None) -> tuple[float, float]:
    if text is None:
        return 0.0, 0.0
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2:
        raise UsageError(f"--torque expects T_F,T_R (two numbers), got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--torque expects two numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"--torque values must be finite, got {text!r}")
    return values


# ---------------------------------------------------------------------------------------------
# Scenario set-up


def run(args) -> int:
    """The planar program of `rover-jax simulate` (the checks common to every rover have run
    already)."""
    sensor_set = None
    if getattr(args, "sensors", None) is not None:
        if args.noise:
            raise UsageError("--sensors sets each channel's noise; leave out --noise")
        sensor_set = load_sensors(args.sensors, PLANAR_OUTPUTS + PLANAR_SENSORS)
    overrides = parse_assignments(args.set)
    params = preset(args.preset, overrides, dtype=jnp.float64)
    dt = float(args.dt)

    log = None
    if args.inputs is not None:
        if args.rate is not None:
            raise UsageError("--rate cannot be combined with --inputs (the log's own sample "
                             "times are used)")
        log = read_log(args.inputs, schedule=True)
    terrain_spec = args.terrain
    if terrain_spec is None:
        meta_terrain = log.meta.get("terrain") if log is not None else None
        terrain_spec = meta_terrain if isinstance(meta_terrain, str) else "flat"
    terrain = parse_terrain_spec(terrain_spec)

    if log is not None:
        t, dts, substeps, n = replay_schedule(log, args.duration, dt)
        duration = float(t[-1] - t[0])
        rate = None
        servo = "torque_arm" not in log.columns
        # Without an arm torque the servo holds the arm at `arm_ref` (a designed drive's
        # reference angle, rover-jax design), else at psi0.
        if servo and "arm_ref" in log.columns:
            arm = log.columns["arm_ref"][:n] - float(params.psi0)
            if not np.all(np.isfinite(arm)):
                raise UsageError(f"{args.inputs}: column arm_ref has missing samples; an "
                                 "input schedule must be complete")
        else:
            arm = np.zeros(n) if servo else log.columns["torque_arm"][:n]
        u = np.stack([log.columns["torque_f"][:n], log.columns["torque_r"][:n], arm], axis=1)
        program = f"replay of {args.inputs}"
    else:
        duration = 10.0 if args.duration is None else float(args.duration)
        rate = 100.0 if args.rate is None else float(args.rate)
        t, dts, substeps = uniform_schedule(duration, rate, dt)
        servo = True
        if args.excite:
            u = excitation(t, duration, args.seed)
            program = "excite"
        else:
            T_F, T_R = _parse_torque(args.torque)
            u = np.tile(np.array([[T_F, T_R, 0.0]]), (t.size, 1))
            program = f"torque {T_F:g},{T_R:g}"
    if servo and float(dts.max()) > SERVO_MAX_INTERVAL * (1 + 1e-9):
        raise UsageError(f"the arm servo runs once per log interval and needs intervals <= "
                         f"{SERVO_MAX_INTERVAL:g} s (a rate >= {1 / SERVO_MAX_INTERVAL:g} Hz); "
                         f"got {float(dts.max()):g} s")

    state0 = initial_state(params, args.v0)
    rows, wall = run_with_progress(params, terrain, state0, t, dts, u, substeps=substeps,
                                   scheme=args.scheme, duration=duration, quiet=args.quiet,
                                   policy=arm_servo if servo else None)

    truth = to_dict(params)
    if sensor_set is None:
        columns, noise_std = log_columns(t, rows, PLANAR_INPUTS, PLANAR_OUTPUTS, args.noise,
                                         args.seed)
    else:
        clean, _ = log_columns(t, rows, PLANAR_INPUTS, PLANAR_OUTPUTS + PLANAR_SENSORS, 0.0,
                               args.seed)
        measured, noise_std, sensor_truth = sensor_columns(
            t, clean, sensor_set, 1.0 / float(np.median(dts)), args.seed)
        motors, motor_truth = motor_columns(clean, PLANAR_INPUTS, sensor_set)
        columns = {"t": t, **motors, **measured}
        truth.update(sensor_truth, **motor_truth)
    meta = log_metadata(args, truth, overrides, terrain_spec, dt, substeps, rate, duration,
                        noise_std, program, columns,
                        arm_servo={"K": SERVO_K, "D": SERVO_D} if servo else None,
                        **({} if sensor_set is None else {"sensors": sensor_set}))
    # The summary and the figure show the run itself (every state, no sensor's noise).
    run_columns = columns if sensor_set is None else clean
    summary = _summary(run_columns, truth, duration, wall, args.out)
    if args.out is not None:
        write_log(args.out, columns, meta)
    if args.json is not None:
        write_json(args.json, summary)
    if args.plot is not None:
        plot_run(args.plot, run_columns, program, _PLANAR_PANELS)
    if not args.quiet:
        print(f"simulate: {len(t)} rows, {duration:g} s, x {summary['distance_m']:+.3f} m, "
              f"final speed {summary['final_vx']:.3f} m/s, wall {wall:.1f} s"
              + (f" -> {args.out}" if args.out else ""), file=sys.stderr)
    return 0


def _summary(columns, truth, duration, wall, out) -> dict:
    fz = np.minimum(columns["fz_f"], columns["fz_r"])
    mu_fz = truth["mu"] * np.stack([columns["fz_f"], columns["fz_r"]])
    fx = np.abs(np.stack([columns["fx_f"], columns["fx_r"]]))
    return {
        "rows": int(columns["t"].size),
        "duration_s": float(duration),
        "distance_m": float(columns["x"][-1] - columns["x"][0]),
        "final_vx": float(columns["vx"][-1]),
        "max_vx": float(np.max(columns["vx"])),
        "max_abs_pitch": float(np.max(np.abs(columns["pitch"]))),
        "max_abs_arm_deviation": float(np.max(np.abs(columns["arm"] - truth["psi0"]))),
        "min_normal_load": float(np.min(fz)),
        "liftoff": bool(np.min(fz) < 1.0),  # F_z is a smooth max(., 0) of scale 1 N
        "max_friction_use": float(np.max(fx / np.maximum(mu_fz, 1e-9))),
        "max_abs_torque": {c: float(np.max(np.abs(columns[c]))) for c in PLANAR_INPUTS},
        "wall_s": float(wall),
        "out": out,
    }


_PLANAR_PANELS = (
    (("x",), "x [m]"), (("vx",), "vx [m/s]"),
    (("pitch", "arm"), "angle [rad]"), (("susp_f", "susp_r"), "compression [m]"),
    (("torque_f", "torque_r", "torque_arm"), "torque [N m]"),
    (("fx_f", "fx_r", "fz_f", "fz_r"), "tyre force [N]"),
)
