"""Our default fit of the example log against the same fit by
`scipy.optimize.least_squares` with finite-difference Jacobians, measured in one run.

    python benchmarks/identify_vs_scipy.py                 # the whole example log (20 s)
    python benchmarks/identify_vs_scipy.py --quick         # its first 6 s (a few minutes)
    python benchmarks/identify_vs_scipy.py --quick --json quick.json

Runs, in this order, in one process (float64):
1. ours, cold: `identify.fit.fit_logs` with the defaults of `rover-jax identify` (no
   arguments): Levenberg-Marquardt on the autodiff (forward-mode) Jacobian; the time includes
   compiling that Jacobian;
2. ours, warm: the same fit again (compiled program reused); compile = cold - warm;
3. the compile time of the residual-only forward model the baselines use (traced, lowered
   and compiled afresh: our fit already compiled it beside its Jacobian);
4. SciPy trf with `jac_sparsity` (grouped finite differences), warm;
5. SciPy trf with dense finite differences, warm, stopped after --dense-max-seconds.
A baseline's "cold" time is its warm time plus (3). No persistent compilation cache is used
unless JAX_COMPILATION_CACHE_DIR is set in the environment (the table says so).

Accuracy: max over the fitted parameters of |value / truth - 1|, truth from the log's
metadata. Final cost: 0.5 |r|^2 over the training rows at full continuity weight, every
result evaluated with the same Problem (the noise weights of our fit).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

QUICK_SECONDS = 6.0


def _rel_errors(names, values, truth):
    return {n: float(values[i] / float(truth[n]) - 1.0) for i, n in enumerate(names) if n in truth}


def _cost(problem, x, rows):
    w = problem.continuity_weight
    problem.continuity_weight = 1.0
    try:
        r = problem.residual(x[:problem.P], x[problem.P:].reshape(problem.S, -1))[rows]
    finally:
        problem.continuity_weight = w
    return 0.5 * float(r @ r)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"fit only the first {QUICK_SECONDS:g} s of the example log")
    ap.add_argument("--seconds", type=float, default=None,
                    help="fit only the first SECONDS of the example log (overrides --quick)")
    ap.add_argument("--json", metavar="FILE", help="write the numbers as JSON")
    ap.add_argument("--dense-max-seconds", type=float, default=1800.0,
                    help="stop the dense finite-difference fit after this long (default 1800)")
    ap.add_argument("--sparse-max-seconds", type=float, default=3600.0,
                    help="stop the sparse finite-difference fit after this long (default 3600)")
    ap.add_argument("--skip-dense", action="store_true", help="leave out the dense baseline")
    ap.add_argument("--no-warm", action="store_true",
                    help="run our fit once (no warm rerun; compile time not separated)")
    args = ap.parse_args(argv)

    from rover_jax.devices import expose_cpu_cores, prefer_fast_compile

    expose_cpu_cores()  # one CPU device per core, as `rover-jax identify` runs
    prefer_fast_compile(compile_bound=True)  # the compiler settings of `rover-jax identify`
    import jax

    jax.config.update("jax_enable_x64", True)
    from bench import identify_baseline as baseline
    from identify.fit import fit_logs

    seconds = args.seconds if args.seconds is not None else (QUICK_SECONDS if args.quick else None)
    log = baseline.example_log(seconds)
    truth = log.meta.get("truth") or {}
    kwargs = baseline.default_fit_kwargs()
    say = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    span = float(log.t[-1] - log.t[0])
    say(f"example log: {span:.2f} s, {len(log.t)} samples; fitting {', '.join(kwargs['fit'])}; "
        f"defaults of rover-jax identify: {kwargs}")
    out = {"log_seconds": span, "samples": int(len(log.t)), "fit_kwargs":
           {k: (list(v) if isinstance(v, tuple) else v) for k, v in kwargs.items()},
           "truth": {n: float(truth[n]) for n in kwargs["fit"] if n in truth},
           "persistent_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR") or None,
           "device": str(jax.devices()[0]), "device_count": jax.device_count(), "runs": {}}

    # 1-2. ours
    say("ours (LM, autodiff Jacobian), cold ...")
    t0 = time.perf_counter()
    ours = fit_logs([log], **kwargs)
    cold = time.perf_counter() - t0
    warm = None
    if not args.no_warm:
        say(f"  {cold:.1f} s; warm rerun ...")
        t0 = time.perf_counter()
        ours_w = fit_logs([log], **kwargs)
        warm = time.perf_counter() - t0
        assert np.allclose(ours_w.values, ours.values, rtol=1e-9), "warm rerun differs"
    problem, rows = ours.problem, ours.train_rows
    S, P = problem.S, problem.P
    n_free = P + (len(ours.x) - P) // S * (S - len(ours.validation_segments))
    # 3. compile time of the forward model the baselines use: traced, lowered and compiled
    # afresh, since our fit compiled it beside its Jacobian program and keeps it
    # (identify.problem._programs), so a first call would find it compiled.
    x = ours.x
    jax.clear_caches()  # else JAX hands back the executable it compiled for our fit
    t0 = time.perf_counter()
    problem.lower_outputs(x[:P], x[P:].reshape(S, -1))[0].compile()
    fwd_compile = time.perf_counter() - t0
    problem.residual(x[:P], x[P:].reshape(S, -1))
    t1 = time.perf_counter()
    problem.residual(x[:P], x[P:].reshape(S, -1))
    t2 = time.perf_counter()
    out["forward_compile_s"] = fwd_compile
    out["forward_eval_s"] = t2 - t1
    say(f"  forward model: compile {fwd_compile:.1f} s, one residual evaluation {t2 - t1:.4f} s")

    out["unknowns"] = int(len(ours.x))
    out["free_unknowns_train"] = int(n_free)
    out["train_rows"] = int(len(rows))
    out["segments"] = int(S)
    err = _rel_errors(ours.names, ours.values, truth)
    out["runs"]["ours_lm"] = dict(
        seconds_cold=cold, seconds_warm=warm,
        compile_s=(cold - warm) if warm is not None else None,
        iterations=int(ours.iterations), cost=_cost(problem, ours.x, rows),
        converged=bool(ours.converged), finished=True,
        values=dict(zip(ours.names, map(float, ours.values))), rel_err=err,
        max_rel_err=max(map(abs, err.values())) if err else None)

    # 4-5. baselines
    variants = [("scipy_sparse_fd", "sparse", args.sparse_max_seconds)]
    if not args.skip_dense:
        variants.append(("scipy_dense_fd", "dense", args.dense_max_seconds))
    for key, jac, cap in variants:
        say(f"{key} (trf, 2-point, {jac}), cap {cap:g} s ...")
        b = baseline.fit_logs_scipy([log], jac=jac, max_seconds=cap,
                                    progress=lambda it, c: say(f"    step {it}: cost {c:.6g}"),
                                    **kwargs)
        err = _rel_errors(b.names, b.values, truth)
        out["runs"][key] = dict(
            seconds_warm=b.seconds, seconds_cold=b.seconds + fwd_compile, compile_s=fwd_compile,
            iterations=int(b.iterations), njev=int(b.njev), nfev=int(b.nfev),
            residual_evals=int(b.n_residual_evals), cost=_cost(problem, b.x, rows),
            converged=bool(b.fit.converged) if b.fit is not None else False,
            finished=bool(b.finished), message=b.message,
            values=dict(zip(b.names, map(float, b.values))), rel_err=err,
            max_rel_err=max(map(abs, err.values())) if err else None,
            stages=[list(s) for s in b.stage_log])
        say(f"  {b.message}: {b.seconds:.1f} s")

    lm = out["runs"]["ours_lm"]
    for key, r in out["runs"].items():
        if key == "ours_lm":
            continue
        r["time_ratio_cold"] = r["seconds_cold"] / lm["seconds_cold"]
        if lm["seconds_warm"] is not None:
            r["time_ratio_warm"] = r["seconds_warm"] / lm["seconds_warm"]
        if r["max_rel_err"] is not None and lm["max_rel_err"]:
            r["accuracy_ratio"] = r["max_rel_err"] / lm["max_rel_err"]
    _print_table(out)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2)
        os.replace(tmp, args.json)
        say(f"wrote {args.json}")
    return 0


def _fmt(v, spec):
    width = int("".join(ch for ch in spec.split(".")[0] if ch.isdigit()) or 0)
    if v is None:
        return "-".rjust(width)
    if isinstance(v, float) and (not np.isfinite(v) or abs(v) >= 1e6):
        return format(v, ".3g").rjust(width)
    return format(v, spec)


def _print_table(out):
    print(f"\nexample log, first {out['log_seconds']:.2f} s: {out['segments']} segments, "
          f"{out['free_unknowns_train']} free unknowns, {out['train_rows']} residual rows; "
          f"device {out['device']} (x{out['device_count']}); "
          f"persistent compile cache: {out['persistent_cache'] or 'off'}")
    head = (f"{'run':<17}{'cold s':>9}{'warm s':>9}{'compile':>9}{'iter':>6}{'jac':>6}"
            f"{'res.evals':>10}{'final cost':>14}{'max|rel err|':>14}{'t/ours cold':>12}"
            f"{'t/ours warm':>12}{'err/ours':>9}")
    print(head)
    print("-" * len(head))
    for key, r in out["runs"].items():
        print(f"{key:<17}{_fmt(r['seconds_cold'], '9.1f')}{_fmt(r['seconds_warm'], '9.1f')}"
              f"{_fmt(r['compile_s'], '9.1f')}{r['iterations']:>6d}{_fmt(r.get('njev'), '6d')}"
              f"{_fmt(r.get('residual_evals'), '10d')}{r['cost']:>14.6g}"
              f"{_fmt(r['max_rel_err'], '14.3%')}{_fmt(r.get('time_ratio_cold'), '12.2f')}"
              f"{_fmt(r.get('time_ratio_warm'), '12.2f')}{_fmt(r.get('accuracy_ratio'), '9.2f')}")
        if not r["finished"]:
            print(f"{'':<17}{r['message']}: partial state shown (last accepted iterate)")
    print("\nrelative parameter errors vs the truth in the log's metadata:")
    names = list(out["truth"])
    print(f"{'run':<17}" + "".join(f"{n:>10}" for n in names))
    for key, r in out["runs"].items():
        print(f"{key:<17}" + "".join(_fmt(r["rel_err"].get(n), "10.3%") for n in names))


if __name__ == "__main__":
    sys.exit(main())
