"""`rover-jax design`: a test drive's input schedule chosen to identify given parameters
(identify/design.py), against the --excite program of the same length and limits."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ..errors import UsageError
from ..files import read_json

LIMIT_HELP = "(a penalty on the simulated drive)"


def add_parser(subparsers) -> argparse.ArgumentParser:
    from identify.design import CRITERIA, Drive

    p = subparsers.add_parser(
        "design", help="design a test drive that identifies given parameters",
        description="Optimise a planar test drive's inputs (multisine wheel torques and arm "
                    "reference) by gradient through the simulator to maximise the information "
                    "about --fit with the segment states profiled out, as identify computes "
                    "it; writes the schedule for `simulate --inputs` and compares the "
                    "predicted standard errors with the --excite program's.")
    p.add_argument("--fit", default=None, metavar="NAMES",
                   help="parameters to identify (default: identify's, K_F,K_R,C_F,C_R,C_x,mu)")
    p.add_argument("--from-fit", default=None, metavar="FIT.json",
                   help="an earlier identification (identify --json): its estimate is the "
                        "rover designed for, its channels and noise levels the log's, and "
                        "its covariance what is known already")
    p.add_argument("--preset", default="paper", help="parameter preset")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override rover parameters")
    p.add_argument("--terrain", default="flat", help="ground of the drive (terrain spec)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="drive length [s]")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="log rate")
    p.add_argument("--dt", type=float, default=1e-3, help="integration step [s]")
    p.add_argument("--v0", type=float, default=Drive.v0, metavar="V",
                   help="start speed [m/s], rolling without slip (simulate the plan with the "
                        "same --v0)")
    p.add_argument("--torque-max", type=float, default=80.0, metavar="NM",
                   help="limit on either wheel's torque [N m]")
    p.add_argument("--speed-max", type=float, default=2.0, metavar="M/S",
                   help=f"limit on the forward speed {LIMIT_HELP}")
    p.add_argument("--slip-max", type=float, default=1.0, metavar="S",
                   help=f"limit on either wheel's |slip| {LIMIT_HELP}")
    p.add_argument("--criterion", choices=CRITERIA, default="D",
                   help="D: log det of the information; A: its inverse's trace; E: its "
                        "smallest eigenvalue")
    p.add_argument("--channels", default=None, metavar="NAMES",
                   help="columns the drive will log (default: the fit's, else every state "
                        "column simulate writes)")
    p.add_argument("--noise", type=float, default=0.01, metavar="LEVEL",
                   help="without --from-fit: each channel's noise, LEVEL times its spread in "
                        "the --excite program's run (as simulate --noise)")
    p.add_argument("--iterations", type=int, default=30, metavar="N",
                   help="gradient steps of the optimisation")
    p.add_argument("--seed", type=int, default=0, help="seed of the --excite program's steps")
    p.add_argument("--out", required=True, metavar="PLAN.csv",
                   help="the designed schedule (t, torque_f, torque_r, arm_ref)")
    p.add_argument("--json", metavar="FILE", help="write the comparison as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def _names(text, default):
    if text is None:
        return tuple(default)
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise UsageError("--fit lists no parameter")
    return names


def _read_fit(path):
    fit = read_json(path, f"--from-fit {path}")
    if not isinstance(fit, dict) or not isinstance(fit.get("parameters"), dict) \
            or not isinstance(fit.get("noise_std"), dict):
        raise UsageError(f"--from-fit {path}: not a fit written by `rover-jax identify --json`")
    if fit.get("rover", "planar") != "planar":
        raise UsageError(f"--from-fit {path}: a fit of the {fit.get('rover')} rover; design "
                         "plans planar drives")
    return fit


def _prior(fit, names, path) -> np.ndarray:
    """What the fit knows about `names` in log space: the inverse of its covariance over the
    ones it determined (zero information about the rest)."""
    cov = fit.get("covariance") or {}
    known = [n for n in names if n in cov.get("names", ()) and
             cov["space"][cov["names"].index(n)] == "log"]
    P = len(names)
    out = np.zeros((P, P))
    if not known:
        return out
    idx = [cov["names"].index(n) for n in known]
    m = np.array([[np.nan if c is None else c for c in row] for row in cov["matrix"]], float)
    m = m[np.ix_(idx, idx)]
    ok = np.isfinite(np.diag(m))
    if not np.all(np.isfinite(m[np.ix_(ok, ok)])):
        raise UsageError(f"--from-fit {path}: its covariance is not finite")
    pos = [names.index(n) for n, k in zip(known, ok) if k]
    if pos:
        out[np.ix_(pos, pos)] = np.linalg.pinv(m[np.ix_(ok, ok)])
    return out


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from identify import design as D
    from identify.fit import COMMAND_DEFAULTS

    from ..logs import PLANAR_OUTPUTS, write_log
    from ..planar import PLANAR
    from ..planar.params import parse_assignments, preset
    from ..planar.servo import SERVO_D, SERVO_K, SERVO_MAX_INTERVAL
    from ..terrain import parse_terrain_spec
    from .recording import write_json
    from .simulate_planar import excitation

    say = (lambda m: None) if args.quiet else (lambda m: print(f"  {m}", file=sys.stderr))
    for name, v in (("--duration", args.duration), ("--rate", args.rate), ("--dt", args.dt),
                    ("--torque-max", args.torque_max), ("--speed-max", args.speed_max),
                    ("--slip-max", args.slip_max), ("--noise", args.noise)):
        if not (np.isfinite(v) and v > 0):
            raise UsageError(f"{name} must be a positive number, got {v}")
    if 1.0 / args.rate > SERVO_MAX_INTERVAL * (1 + 1e-9):
        raise UsageError(f"the arm servo needs a log rate >= {1 / SERVO_MAX_INTERVAL:g} Hz")
    if args.iterations < 0:
        raise UsageError("--iterations must be >= 0")
    fit_json = _read_fit(args.from_fit) if args.from_fit else None
    names = _names(args.fit, PLANAR.identification.default_fit)
    unknown = [n for n in names if n not in PLANAR.parameters.names]
    if unknown:
        raise UsageError(f"--fit: the planar rover has no parameter {', '.join(unknown)}")
    overrides = parse_assignments(args.set)
    if fit_json is not None:
        foreign = [n for n in fit_json["parameters"] if n not in PLANAR.parameters.names
                   and not n.startswith(("offset:", "delay:")) and n != "k_t"]
        if foreign:
            raise UsageError(f"--from-fit {args.from_fit}: the planar rover has no parameter "
                             f"{', '.join(foreign)}")
        estimate = {n: p["value"] for n, p in fit_json["parameters"].items()
                    if n in PLANAR.parameters.names and p.get("value") is not None}
        overrides = {**estimate, **overrides}
    params = preset(args.preset, overrides, dtype=jnp.float64)
    terrain = parse_terrain_spec(args.terrain)
    if not (np.isfinite(args.v0) and args.v0 >= 0):
        raise UsageError(f"--v0 must be a speed >= 0, got {args.v0}")
    drive = D.Drive(args.duration, args.rate, args.dt, args.torque_max, args.speed_max,
                    args.slip_max, args.v0)
    if drive.samples < 2 * int(round(COMMAND_DEFAULTS["segment_seconds"] * args.rate)) + 1:
        raise UsageError(f"--duration {args.duration:g} s is too short for two "
                         f"{COMMAND_DEFAULTS['segment_seconds']:g} s segments")

    # The --excite program of the same length, its torques clipped to the same limit.
    t = drive.times()
    excite = excitation(t, drive.duration, args.seed)
    excite[:, :2] = np.clip(excite[:, :2], -args.torque_max, args.torque_max)

    if fit_json is not None:
        noise = {c: float(s) for c, s in fit_json["noise_std"].items()}
        channels = tuple(c for c in PLANAR.outputs if c in noise)
    else:
        channels = tuple(c for c in PLANAR_OUTPUTS)
    if args.channels is not None:
        channels = _names(args.channels, ())
        bad = [c for c in channels if c not in PLANAR.outputs]
        if bad:
            raise UsageError(f"--channels: the planar model does not predict {', '.join(bad)}")
    if fit_json is not None:
        missing = [c for c in channels if c not in noise]
        if missing:
            raise UsageError(f"--from-fit {args.from_fit}: no noise level of "
                             f"{', '.join(missing)}")
        sigma = np.array([noise[c] for c in channels])
        prior = _prior(fit_json, list(names), args.from_fit)
    else:
        sigma = args.noise * _channel_spread(params, terrain, excite, drive, channels)
        prior = np.zeros((len(names), len(names)))
    if not np.all(sigma > 0):
        raise UsageError("a channel's noise level is zero; name --channels that vary")

    problem = D.DesignProblem(params, terrain, drive, names, channels, sigma, prior, args.criterion,
                        COMMAND_DEFAULTS["segment_seconds"], COMMAND_DEFAULTS["holdout"])
    t0 = time.perf_counter()
    say("the --excite program's information (compiling the model and its tangents first)")
    baseline = problem.assess(excite)
    say("optimising the drive (compiling the gradient first)")
    best, history, _ = D.optimise(problem, iterations=args.iterations, progress=say)
    u = np.asarray(D.schedule(jnp.asarray(best), drive))
    designed = problem.assess(u)
    seconds = time.perf_counter() - t0

    plan = {"t": t, "torque_f": u[:, 0], "torque_r": u[:, 1],
            "arm_ref": float(params.psi0) + u[:, 2]}
    meta = {"generator": "rover-jax design", "rover": "planar", "terrain": args.terrain,
            "criterion": args.criterion, "fit": list(names), "duration": drive.duration,
            "v0": drive.v0,
            "torque_max": args.torque_max, "arm_servo": {"K": SERVO_K, "D": SERVO_D}}
    write_log(args.out, plan, meta)

    rows = []
    for k, n in enumerate(names):
        rows.append({"name": n, "designed": float(designed["std"][k]),
                     "excite": float(baseline["std"][k])})
    # The worst-determined parameter of --excite, among those it determines at all.
    finite = np.where(np.isfinite(baseline["std"]), baseline["std"], -1.0)
    worst = int(np.argmax(finite))
    summary = {
        "fit": list(names), "criterion": args.criterion, "channels": list(channels),
        "v0": drive.v0, "duration": drive.duration, "torque_max": drive.torque_max,
        "noise_std": dict(zip(channels, map(float, sigma))),
        "predicted_std": {r["name"]: {"designed": r["designed"], "excite": r["excite"]}
                          for r in rows},
        "predicted_std_with_prior": (
            {n: {"designed": float(designed["std_with_prior"][k]),
                 "excite": float(baseline["std_with_prior"][k])} for k, n in enumerate(names)}
            if fit_json is not None else None),
        "worst_excite": names[worst],
        "improvement_worst": (float(baseline["std"][worst] / designed["std"][worst])
                              if np.isfinite(designed["std"][worst]) else 0.0),
        "criterion_value": {"designed": designed["criterion"], "excite": baseline["criterion"]},
        "limit_excess": {"designed": designed["excess"], "excite": baseline["excess"]},
        "max_speed": {"designed": designed["max_speed"], "excite": baseline["max_speed"]},
        "iterations": max(len(history) - 1, 0), "seconds": seconds, "out": args.out,
    }
    print(f"design ({args.criterion}-optimal, {drive.duration:g} s, |torque| <= "
          f"{args.torque_max:g} N m): predicted standard error (relative)")
    print(f"{'parameter':<10} {'designed':>10} {'--excite':>10} {'ratio':>7}")
    for r in rows:
        print(f"{r['name']:<10} {r['designed']:>10.3%} {r['excite']:>10.3%} "
              f"{r['excite'] / r['designed']:>7.2f}")
    print(f"worst-determined by --excite: {names[worst]}, {summary['improvement_worst']:.2f}x "
          f"smaller with the design; limit excess {designed['excess']:.2g}; "
          f"{seconds:.0f} s -> {args.out} (rover-jax simulate --inputs {args.out} --v0 "
          f"{drive.v0:g} --terrain {args.terrain})")
    if args.json:
        write_json(args.json, summary)
    return 0


def _channel_spread(params, terrain, u, drive, channels):
    """Each channel's standard deviation over a simulated run of inputs u (the spread
    `simulate --noise` scales)."""
    import jax
    import jax.numpy as jnp

    from identify import design as D

    from ..planar import PLANAR

    @jax.jit
    def measured(u):
        commands, states = D.simulate(params, terrain, u, drive)
        model = PLANAR.fit_rollout()
        ref = model.reference(params)
        law = model.default_law()
        ident = PLANAR.identification
        padded = jnp.concatenate([commands, commands[-1:]])

        def one(c, x):
            rec = model.measurements(params, ref, terrain, law, c, ident.state_from_vector(x))
            return jnp.stack([rec[ch] for ch in channels])

        return jax.vmap(one)(padded, states)

    y = np.asarray(measured(jnp.asarray(u)))
    return y.std(axis=0)
