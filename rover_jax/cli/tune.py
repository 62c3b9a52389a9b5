"""`rover-jax tune`, `rover-jax sweep`, `rover-jax montecarlo` (one module, three subcommands;
each subparser carries its own `_run`, which rover_jax.cli dispatches on)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .. import distributed, rovers
from ..errors import UsageError
from ..extras import figures_wanted, require
from . import distributed as launch


def _common(p: argparse.ArgumentParser, gains: bool = True) -> None:
    p.add_argument("--rover", choices=rovers.names(), default="planar",
                   help="planar (docs/model.md 1-8) or four-wheel (docs/model.md 9: task X, Y, "
                        "yaw; four force loops; flat ground of varying friction)")
    p.add_argument("--scenario", default="short",
                   help="scenario preset: short (2 s) or paper (10 s; four-wheel: 8 s, the "
                        "Figs 14-15 crab move); four-wheel also turn (12 s quarter turn)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated time [s] (default: the scenario's)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override nominal rover parameters (docs/model.md symbols)")
    if gains:
        p.add_argument("--gains", default=None, metavar="FILE",
                       help="gains JSON (written by tune); default: the paper's gains")
    p.add_argument("--seed", type=int, default=0, help="seed of the terrain (and parameter) samples")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    p.add_argument("--no-plots", action="store_true", help="do not write figures")
    p.add_argument("--from-fit", default=None, metavar="FIT.json",
                   help="draw the parameters an identification fitted from its estimate and "
                        "covariance (rover-jax identify --json), correlations kept; the rest "
                        "stay nominal (or come from --vary)")
    p.add_argument("--inflate", type=float, default=1.0, metavar="F",
                   help="with --from-fit: widen the fit's standard deviations F times")
    launch.add_arguments(p)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune the controller gains over a terrain batch",
                              description="Gradient-based tuning (adam, log-space gains) of M_des, "
                              "K_d, K_p, K_F through vmapped closed-loop rollouts.")
    _common(p, gains=False)
    p.add_argument("--init", default=None, metavar="FILE", help="starting gains (default: paper)")
    p.add_argument("--train", type=int, default=8, metavar="N", help="training terrains")
    p.add_argument("--val", type=int, default=16, metavar="N", help="held-out validation terrains")
    p.add_argument("--steps", type=int, default=10, help="adam steps")
    p.add_argument("--lr", type=float, default=0.1, help="adam learning rate (log-gain units)")
    p.add_argument("--risk", choices=("mean", "cvar"), default="mean", help="training risk")
    p.add_argument("--level", type=float, default=0.9, help="CVaR level")
    p.add_argument("--full", action="store_true", help="full SPD matrices (log-Cholesky), not diagonal")
    p.add_argument("--out", default="gains.json", metavar="FILE", help="tuned gains JSON")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="folder for table.txt, table.json and learning_curve.png (default: beside --out)")
    p.set_defaults(_run=run_tune)

    from tune.sweep import AXIS_HELP

    p = subparsers.add_parser("sweep", help="grid of one or two gains, one vmapped batch",
                              description="Evaluate a grid over one or two gain entries (every "
                              "grid point on every terrain, one vmapped batch of closed-loop "
                              "rollouts): a table of the mean objective and failures, the best "
                              "point, and a heat map (a line plot for one axis). " + AXIS_HELP)
    _common(p)
    p.add_argument("--x", required=True, metavar="NAME:COORD=LO:HI:N",
                   help="first axis (table rows), e.g. K_p:X=50:2000:6")
    p.add_argument("--y", default=None, metavar="NAME:COORD=LO:HI:N",
                   help="second axis (table columns), e.g. K_d:X=5:100:6")
    p.add_argument("--linear", action="store_true", help="linear spacing (default: geometric)")
    p.add_argument("--terrains", type=int, default=4, metavar="N", help="terrains per grid point")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="heat map (line plot for one axis)")
    p.set_defaults(_run=run_sweep)

    p = subparsers.add_parser("montecarlo", help="robustness under parameter and terrain uncertainty",
                              description="Closed-loop rollouts over sampled rover parameters "
                              "(--vary) and terrains, in chunks written to --out: a rerun with "
                              "the same settings and folder resumes where it stopped and ends "
                              "bit for bit the same. Prints aggregates of the objective and the "
                              "tracking errors; writes bands.png (quantile bands of the task "
                              "errors over time) and metrics.png (histograms) into --out.")
    _common(p)
    p.add_argument("--n", type=int, default=256, help="number of samples")
    p.add_argument("--chunk", type=int, default=256, help="samples per chunk (one compiled batch)")
    p.add_argument("--vary", default="", metavar="SPEC",
                   help="NAME=LO:HI (absolute) or NAME=xLO:HI (factor on the nominal), comma-separated")
    p.add_argument("--out", required=True, metavar="DIR", help="chunk folder; rerun to resume")
    p.add_argument("--max-chunks", type=int, default=None, help="stop after computing this many chunks (default: all; rerun to resume)")
    p.add_argument("--level", type=float, default=0.9, help="CVaR level")
    p.set_defaults(_run=run_montecarlo)


def run(args) -> int:
    """Dispatch on the subcommand (the subparsers also set `_run` themselves)."""
    return {"tune": run_tune, "sweep": run_sweep, "montecarlo": run_montecarlo}[args.command](args)


# ------------------------------------------------------------------------------ helpers


def _setup(args):
    from tune import batch, scenarios

    if not args.no_cache:
        batch.enable_compilation_cache()
    rover = rovers.get(args.rover)
    try:
        scenario = scenarios.get_scenario(args.scenario, rover, duration=args.duration)
    except KeyError as err:
        raise UsageError(str(err.args[0])) from None
    if scenario.duration <= 0 or scenario.steps % scenario.record_every:
        raise UsageError(f"--duration must be a positive multiple of {scenario.record_every * scenario.dt} s")
    params = rover.nominal(rover.parameters.parse_assignments(args.set), batch.DTYPE)
    # In a run of several processes each one's progress lines say whose they are.
    who = (f"[process {distributed.process_index()}/{distributed.process_count()}] "
           if distributed.process_count() > 1 else "")
    say = (lambda s: None) if args.quiet else (
        lambda s: print(who + s, file=sys.stderr, flush=True))
    return scenario, params, say


def _posterior(args, params, varied=()):
    """The --from-fit posterior (None without it) and the nominal parameters with the fit's
    estimates in place of the preset's."""
    if args.from_fit is None:
        if args.inflate != 1.0:
            raise UsageError("--inflate goes with --from-fit")
        return None, params
    from tune.posterior import load_fit

    posterior = load_fit(args.from_fit, args.rover, args.inflate, tuple(varied))
    import jax.numpy as jnp

    estimate = {k: jnp.asarray(v, jnp.asarray(getattr(params, k)).dtype)
                for k, v in posterior.estimate().items()}
    return posterior, params.replace(**estimate)


def _sources(posterior, varied=()) -> dict:
    """Which parameters came from where, for the JSON and the figures."""
    return {"from_fit": list(posterior.names) if posterior else [],
            "fit": posterior.source if posterior else None,
            "inflate": posterior.inflate if posterior else None, "varied": sorted(varied)}


def _sources_line(sources) -> str:
    parts = []
    if sources["from_fit"]:
        parts.append(f"from {sources['fit']}: {', '.join(sources['from_fit'])}"
                     + (f" (std x{sources['inflate']:g})" if sources["inflate"] != 1 else ""))
    if sources["varied"]:
        parts.append(f"varied: {', '.join(sources['varied'])}")
    return "; ".join(parts)


def _write_json(path, data) -> None:
    if path:
        with open(path, "w") as fh:
            json.dump(data, fh, indent=2, default=lambda o: np.asarray(o).tolist())
            fh.write("\n")


def _check_parent(option: str, path: str | None, create: bool = False) -> None:
    """Stop before the work, not after it, when an output file's folder is missing (or
    create it: the folder of tune's gains)."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if create:
        os.makedirs(folder, exist_ok=True)
    elif not os.path.isdir(folder):
        raise UsageError(f"{option} {path}: directory {folder} does not exist")


def _positive(name, v):
    if v <= 0:
        raise UsageError(f"{name} must be positive, got {v}")


# ------------------------------------------------------------------------------ tune


def run_tune(args) -> int:
    from tune import batch, gains_io, report, scenarios, transforms
    from tune.tuning import tune_gains

    scenario, params, say = _setup(args)
    for name in ("train", "val", "steps"):
        _positive(f"--{name}", getattr(args, name))
    _positive("--lr", args.lr)
    if not 0 < args.level < 1:
        raise UsageError("--level must be in (0, 1)")
    gains0 = gains_io.load_gains(args.init, rover=args.rover)
    _check_parent("--out", args.out, create=True)
    _check_parent("--json", args.json)
    draw = figures_wanted(args.no_plots)
    posterior, params = _posterior(args, params)
    # training and validation come from different seed streams: held out by construction
    train = scenarios.terrain_batch(scenario.terrain, 2 * args.seed, args.train)
    val = scenarios.terrain_batch(scenario.terrain, 2 * args.seed + 1, args.val)
    say(f"tune ({args.rover}): {args.train} training / {args.val} validation terrains, {scenario.duration} s at "
        f"dt {scenario.dt}, {'full' if args.full else 'diagonal'} gains, risk {args.risk}")
    kw = dict(steps=args.steps, learning_rate=args.lr, mode="full" if args.full else "diagonal",
              risk=args.risk, level=args.level, progress=say)
    t0 = time.perf_counter()
    point = None
    if posterior is None:
        res = tune_gains(scenario, params, gains0, train, val, **kw)
    else:
        # Training terrain k with posterior sample k of the training stream, validation on
        # samples and terrains of the held-out streams; the same tuning at the point estimate
        # alone is the baseline the robust gains must beat.
        from tune.montecarlo import sample_params

        train_p = sample_params(params, {}, 2 * args.seed, range(args.train), args.rover,
                                posterior)
        val_p = sample_params(params, {}, 2 * args.seed + 1, range(args.val), args.rover,
                              posterior)
        say("parameters " + _sources_line(_sources(posterior)) + "; tuning for the point "
            "estimate, then over the posterior")
        # The point estimate as a batch too: both tunings run one compiled program.
        point = tune_gains(scenario, batch.broadcast(params, args.train), gains0, train, val,
                           val_params=val_p, **kw)
        res = tune_gains(scenario, train_p, gains0, train, val, val_params=val_p, **kw)
    wall = time.perf_counter() - t0
    if not distributed.is_main():
        return 0  # every process holds the same gains; process 0 reports them
    terms = rovers.get(args.rover).tuning.terms
    first = "initial" if args.init else "paper"
    results = {first: res.before, "tuned": res.after}
    if point is not None:
        results = {first: res.before, "point-estimate": point.after, "tuned": res.after}
    table, numbers = report.comparison_table(results, args.level, terms)
    print(table)
    b, a = numbers[first]["objective"]["mean"], numbers["tuned"]["objective"]["mean"]
    print(f"validation mean objective {b:.4g} -> {a:.4g} ({100 * (1 - a / b):.1f}% lower), "
          f"best step {res.best_step}, {wall:.1f} s")
    if point is not None:
        pp, pr = numbers["point-estimate"]["objective"], numbers["tuned"]["objective"]
        print(f"held-out posterior: p95 {pp['p95']:.4g} tuned for the point estimate, "
              f"{pr['p95']:.4g} tuned over the posterior; CVaR {pp['cvar']:.4g} -> "
              f"{pr['cvar']:.4g}")
    meta = {"rover": args.rover, "scenario": scenario.name, "duration": scenario.duration,
            "steps": args.steps,
            "lr": args.lr, "risk": args.risk, "mode": "full" if args.full else "diagonal",
            "train": args.train, "val": args.val, "seed": args.seed,
            "validation_mean_before": b, "validation_mean_after": a,
            "positive_definite": transforms.is_positive(res.gains),
            "parameters": _sources(posterior)}
    gains_io.save_gains(args.out, res.gains, meta)
    rep = args.report or (os.path.dirname(os.path.abspath(args.out)))
    os.makedirs(rep, exist_ok=True)
    with open(os.path.join(rep, "table.txt"), "w") as fh:
        fh.write(table + "\n")
    _write_json(os.path.join(rep, "table.json"), {"validation": numbers, "history": res.history})
    written = [args.out, os.path.join(rep, "table.txt"), os.path.join(rep, "table.json")]
    if draw:
        written.append(os.path.join(rep, "learning_curve.png"))
        report.learning_curve(written[-1], res.history, b, a)
    _write_json(args.json, {"validation": numbers, "history": res.history, "wall_s": wall,
                            "gains": gains_io.gains_to_dict(res.gains, meta),
                            **({} if point is None else {
                                "point_estimate_gains": gains_io.gains_to_dict(point.gains)})})
    say("wrote " + ", ".join(written + ([args.json] if args.json else [])))
    return 0


# ------------------------------------------------------------------------------ sweep


def run_sweep(args) -> int:
    from tune import gains_io, report, scenarios
    from tune.sweep import parse_axis
    from tune.sweep import run_sweep as sweep

    scenario, params, say = _setup(args)
    _positive("--terrains", args.terrains)
    axes = [parse_axis(args.x, args.linear, args.rover)] + (
        [parse_axis(args.y, args.linear, args.rover)] if args.y else [])
    posterior, params = _posterior(args, params)
    gains = gains_io.load_gains(args.gains, rover=args.rover)
    _check_parent("--json", args.json)
    plot = None if args.no_plots else args.plot
    if plot is not None:  # the asked-for figure: its extra is checked before the run
        _check_parent("--plot", plot)
        require("plot", "--plot")
    terrain = scenarios.terrain_batch(scenario.terrain, args.seed, args.terrains)
    if posterior is not None:  # terrain k with posterior sample k, at every grid point
        from tune.montecarlo import sample_params

        params = sample_params(params, {}, args.seed, range(args.terrains), args.rover,
                               posterior)
        say("parameters " + _sources_line(_sources(posterior)))
    n = int(np.prod([len(a.values) for a in axes])) * args.terrains
    say(f"sweep: {n} rollouts of {scenario.duration} s in one batch")
    t0 = time.perf_counter()
    out = sweep(scenario, gains, params, terrain, axes)
    wall = time.perf_counter() - t0
    if not distributed.is_main():
        return 0  # every process has the whole grid; process 0 reports it
    J, F = np.atleast_2d(out["mean_objective"]), np.atleast_2d(out["failures"])
    if len(axes) == 1:
        J, F = J.T, F.T
    print(report.sweep_table(axes, J, F))
    best = ", ".join(f"{k}={v:.4g}" for k, v in out["best"].items())
    print(f"best: {best}  ({n} rollouts, {wall:.1f} s)")
    if plot:
        if len(axes) == 1:
            report.sweep_line(plot, axes[0].values, J[:, 0], axes[0].label)
        else:
            report.heat_map(plot, axes[1].values, axes[0].values, J, axes[1].label,
                            axes[0].label, F)
        say(f"wrote {plot}")
    _write_json(args.json, dict(out, wall_s=wall, parameters=_sources(posterior)))
    return 0


# ------------------------------------------------------------------------------ montecarlo


def run_montecarlo(args) -> int:
    from tune import gains_io, report
    from tune import montecarlo as MC

    scenario, params, say = _setup(args)
    _positive("--n", args.n)
    _positive("--chunk", args.chunk)
    vary = MC.parse_vary(args.vary, args.rover)
    posterior, params = _posterior(args, params, vary)
    sources = _sources(posterior, vary)
    gains = gains_io.load_gains(args.gains, rover=args.rover)
    _check_parent("--json", args.json)
    draw = figures_wanted(args.no_plots)
    if posterior is not None:
        say("parameters " + _sources_line(sources))
    timing = MC.run_chunks(scenario, gains, params, vary, n=args.n, seed=args.seed,
                           out_dir=args.out, chunk=args.chunk, max_chunks=args.max_chunks,
                           progress=say, posterior=posterior)
    if timing["computed"]:
        say(f"computed {timing['computed']} chunk(s) in {timing['wall_s']:.1f} s, "
            f"{timing['rover_steps_per_s']:.3g} rover-steps/s")
    if not distributed.is_main():
        return 0  # process 0 merges the folder and reports
    if not timing["complete"]:
        print(f"stopped after {timing['computed']} new chunk(s); "
              f"{timing['done']}/{timing['chunks']} done; rerun to resume")
        _write_json(args.json, {"timing": timing})
        return 0
    res = MC.analyse(MC.load(args.out), scenario, args.level)
    s = res["summary"]
    o = s["objective"]
    print(f"{s['n']} samples: failures {s['failures']}, lifted {s['lifted']}; objective mean "
          f"{o['mean']:.4g} p50 {o['p50']:.4g} p95 {o['p95']:.4g} CVaR{args.level:g} {o['cvar']:.4g}")
    for name, e in s["e_rms"].items():
        if e:
            print(f"  rms error {name}: p50 {e['p50']:.3g}  p95 {e['p95']:.3g}")
    rover = rovers.get(args.rover).tuning
    written = []
    if draw and res["bands"]:
        written.append(os.path.join(args.out, "bands.png"))
        report.bands_figure(written[-1], res["t"], res["bands"], MC.QUANTILES,
                            units=dict(zip(rover.task, rover.task_units)),
                            title=f"{s['n']} samples; parameters " + (
                                _sources_line(sources) or "nominal"))
    if draw:
        written.append(os.path.join(args.out, "metrics.png"))
        report.histograms(written[-1], MC.load(args.out),
                          ("objective",) + rover.terms[:3] + ("effort",))
    _write_json(args.json, {"summary": s, "timing": timing, "quantiles": list(MC.QUANTILES),
                            "t": res["t"], "bands": res["bands"], "parameters": sources})
    if args.json:
        written.append(args.json)
    if written:
        say("wrote " + ", ".join(written))
    return 0
