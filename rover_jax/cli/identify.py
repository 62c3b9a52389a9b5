"""`rover-jax identify`: fit parameters to logs (docs/interfaces.md, command line)."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from identify import sensors
from identify.data import records_currents, terrain_for_log
from identify.fit import COMMAND_DEFAULTS as DEFAULTS
from identify.fit import check_motor_constant, fit_logs

from .. import rovers
from ..bags import read
from ..extras import figures_wanted
from ..four_wheel import FOUR_WHEEL
from ..logs import example_log_path, find_sidecar
from ..planar import PLANAR


class _RoverDefault(str):
    """--fit's default: the planar list as text (what a script reading the parser's default
    sees), replaced by the chosen rover's own list when --fit is not given (argparse keeps a
    string default object as it is, so `is` tells the two apart)."""


_FIT_DEFAULT = _RoverDefault(",".join(PLANAR.identification.default_fit))


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "identify", help="fit suspension and tyre parameters to logs",
        description="Fit model parameters to one or more logs by multiple shooting and "
                    "Levenberg-Marquardt on the autodiff Jacobian; prints estimates with "
                    "standard errors, 95% intervals and an identifiability report. "
                    "With no LOG it fits the example log shipped with the package (about a "
                    "minute on a 2-core machine, most of it compiling).")
    p.add_argument("logs", nargs="*", metavar="LOG",
                   help="log files (.csv, .npz, .parquet) or ROS bags (a bag folder, .mcap, .bag)")
    p.add_argument("--topics", metavar="MAP.json", default=None,
                   help="for ROS bags: which topic and field gives each column (default: the "
                        "common case, rover_jax/bags.py DEFAULT_TOPICS)")
    p.add_argument("--rover", choices=rovers.names(), default=None,
                   help="rover model that made the logs (default: what the logs' metadata "
                        "says, else planar); four-wheel: the general-motion rover of "
                        "docs/model.md 9")
    p.add_argument("--fit", default=_FIT_DEFAULT,
                   help="comma-separated parameters to fit, by docs/model.md symbol, and "
                        "sensor parameters: offset:CHANNEL (a bias), delay:CHANNEL (a latency "
                        "[s]), k_t (motor constant of a log of currents) "
                        f"(default: {_FIT_DEFAULT}; four-wheel: "
                        f"{','.join(FOUR_WHEEL.identification.default_fit)})")
    p.add_argument("--preset", default=DEFAULTS["preset"], help="parameter preset (default: paper)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="fix a parameter that is not fitted, k_t included (repeatable)")
    p.add_argument("--init", action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a fitted parameter (default: the preset's)")
    p.add_argument("--terrain", default=DEFAULTS["terrain"],
                   help="terrain when a log's metadata has none (flat, sine:A,W, iso8608:C,SEED, file:PATH)")
    p.add_argument("--dt", type=float, default=DEFAULTS["dt"],
                   help="integration step of the fit [s] (default: 1e-3, L-stable IMEX scheme)")
    p.add_argument("--segment", type=float, default=DEFAULTS["segment_seconds"],
                   help="multiple-shooting segment length [s] (default: 0.5)")
    p.add_argument("--method", default=DEFAULTS["method"], choices=("lm", "lbfgs"),
                   help="lm: Levenberg-Marquardt (default, 6-11x faster on the example log); "
                        "lbfgs: optax Adam then L-BFGS on the gradient of the same loss")
    p.add_argument("--max-iter", type=int, default=DEFAULTS["max_iter"], metavar="N",
                   help="most solver iterations (Levenberg-Marquardt steps) in a fitting stage")
    p.add_argument("--holdout", type=float, default=DEFAULTS["holdout"],
                   help="fraction at the end of each log held out for validation (default: 0.2)")
    p.add_argument("--json", metavar="FILE", help="write the result as JSON")
    p.add_argument("--out", default="identify_out", metavar="DIR",
                   help="folder for the figures (default: identify_out)")
    p.add_argument("--no-plots", action="store_true", help="do not write figures")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def _rover_in_metadata(path: str) -> str | None:
    """The "rover" a log's sidecar names (as `rover-jax simulate` writes it), if any; a
    sidecar that cannot be read is left for `read_log` to report."""
    side = find_sidecar(path)
    if side is None:
        return None
    try:
        with open(side) as fh:
            meta = json.load(fh)
    except (OSError, ValueError):
        return None
    return meta.get("rover") if isinstance(meta, dict) else None


def _choose_rover(args, paths) -> rovers.RoverModel:
    from ..errors import UsageError

    if args.rover is not None:
        return rovers.get(args.rover)
    named = {rovers.for_log_kind(k).name for k in map(_rover_in_metadata, paths) if k}
    if len(named) > 1:
        raise UsageError(f"the logs come from different rovers ({', '.join(sorted(named))}); "
                         "fit them separately")
    return rovers.get(named.pop() if named else "planar")


def run(args) -> int:
    import jax

    from ..errors import UsageError

    # Identification runs in float64: the multiple-shooting normal equations (stiff
    # continuity rows beside noise-weighted data rows) are far too ill-conditioned for
    # float32 Jacobians, and the reported intervals are only as good as their arithmetic.
    jax.config.update("jax_enable_x64", True)

    paths = args.logs or [example_log_path()]
    rover = _choose_rover(args, paths)
    if not args.logs:
        made_by = rovers.for_log_kind(_rover_in_metadata(paths[0]))
        if rover is not made_by:
            raise UsageError(f"the example log is the {made_by.name} rover's; give a "
                             f"{rover.name} LOG")
    pm = rover.parameters
    fit = rover.identification.default_fit if args.fit is _FIT_DEFAULT else tuple(
        s.strip() for s in args.fit.split(",") if s.strip())
    if not fit:
        raise UsageError("--fit lists no parameter")
    sensors.check_names(fit, rover)
    set_physical, set_sensors = sensors.split_assignments(pm, args.set)
    overrides = {**set_physical, **set_sensors}
    init_physical, init_sensors = sensors.split_assignments(pm, args.init)
    init = {**init_physical, **init_sensors}
    clash = sorted(set(overrides) & set(fit))
    if clash:
        raise UsageError(f"--set fixes {', '.join(clash)}, which --fit also fits; use --init for a start value")
    if not 0.0 <= args.holdout < 0.9:
        raise UsageError(f"--holdout {args.holdout} must be in [0, 0.9)")
    if not args.dt > 0 or not args.segment > 0:
        raise UsageError("--dt and --segment must be positive")
    # Every log validated before any work (a planar log given as four-wheel is missing
    # the torque_fl.. and steer_fl.. columns, and says so).
    logs = [read(p, args.topics, rover=rover.log_kind) for p in paths]
    if rover.flat_ground:
        for lg in logs:
            if float(np.max(np.abs(np.asarray(terrain_for_log(lg, args.terrain).heights)))) > 0:
                raise UsageError(f"{lg.path}: the {rover.name} rover moves in the horizontal "
                                 "plane; its terrain must be flat")
    check_motor_constant(any(records_currents(lg, rover) for lg in logs), fit, overrides, init)
    truth = logs[0].meta.get("truth") if len(logs) == 1 else None
    draw = figures_wanted(args.no_plots)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    say(f"rover-jax identify: {len(logs)} log(s) of the {rover.name} rover, fitting "
        f"{', '.join(fit)} (compiling the model and its Jacobian first)")
    result = fit_logs(logs, fit=fit, preset=args.preset, overrides=overrides, init=init,
                      terrain=args.terrain, dt=args.dt, segment_seconds=args.segment,
                      method=args.method, max_iter=args.max_iter, holdout=args.holdout,
                      progress=lambda it, cost: say(f"    iteration {it}: cost {cost:.6g}"),
                      stage=lambda text: say(f"  {text}:"),
                      rover=rover)
    from identify import report

    print(report.table(result, truth))
    outputs = []
    if args.json:
        report.write_json_atomic(args.json, result.as_json())
        outputs.append(args.json)
    if draw:
        outputs += report.figures(result, args.out)
    if outputs:
        say("wrote " + ", ".join(outputs))
    return 0
