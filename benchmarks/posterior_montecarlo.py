"""Time of a posterior Monte Carlo: closed-loop rollouts of rovers drawn from a fit.

Fits the example log (`rover-jax identify --json`, or takes a fit already made), then runs
`rover-jax montecarlo --from-fit` over N rovers drawn from the fit's estimate and covariance,
each on its own random terrain, and reports the wall time of each stage, compilation
included (montecarlo runs with --no-cache, so it compiles every time).

    python benchmarks/posterior_montecarlo.py --n 1000 --scenario paper --out posterior_mc.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="rollouts")
    ap.add_argument("--chunk", type=int, default=500, help="rollouts per compiled batch")
    ap.add_argument("--scenario", default="paper", help="montecarlo scenario (paper: 10 s)")
    ap.add_argument("--inflate", type=float, default=1.0)
    ap.add_argument("--fit", default=None, help="a fit JSON already made (skips identify)")
    ap.add_argument("--out", default="posterior_mc.json")
    args = ap.parse_args(argv)

    from rover_jax.cli import main as cli

    work = tempfile.mkdtemp(prefix="posterior_mc_")
    fit, identify_s = args.fit, None
    if fit is None:
        fit = os.path.join(work, "fit.json")
        t0 = time.perf_counter()
        assert cli(["identify", "--json", fit, "--no-plots", "--quiet"]) == 0
        identify_s = time.perf_counter() - t0
    summary = os.path.join(work, "mc.json")
    t0 = time.perf_counter()
    assert cli(["montecarlo", "--from-fit", fit, "--inflate", str(args.inflate), "--n",
                str(args.n), "--chunk", str(args.chunk), "--scenario", args.scenario,
                "--out", os.path.join(work, "mc"), "--json", summary, "--no-plots",
                "--quiet", "--no-cache"]) == 0
    montecarlo_s = time.perf_counter() - t0
    result = json.load(open(summary))
    out = {"n": args.n, "chunk": args.chunk, "scenario": args.scenario,
           "identify_s": identify_s, "montecarlo_s": montecarlo_s,
           "rollouts_per_s": args.n / montecarlo_s, "summary": result["summary"],
           "timing": result["timing"]}
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    if identify_s is not None:
        print(f"identify (example log, compilation included): {identify_s:.1f} s")
    print(f"montecarlo --from-fit, {args.n} rollouts ({args.scenario}), compilation included: "
          f"{montecarlo_s:.1f} s ({args.n / montecarlo_s:.1f} rollouts/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
