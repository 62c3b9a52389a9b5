"""A designed drive against the --excite program, predicted and realised.

Designs a drive (`rover-jax design`), then records it and the --excite program of the same
length (its torques clipped to the same limit) with noise at the design's noise levels, for
several noise seeds, fits every log from the preset (`rover-jax identify`, noise levels
stated) and compares, per parameter and drive, the predicted standard error with the ones
the fits report and with the RMS of their errors.

    python benchmarks/design_check.py --seeds 10 --criterion A --out design_check.json

Prints one line per (drive, parameter): predicted, mean reported and realised (RMS error)
relative standard errors, and the ratio realised / predicted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np


def _schedule_of_excite(path, duration, torque_max, seed):
    from rover_jax.cli.simulate_planar import excitation
    from rover_jax.logs import write_log
    from rover_jax.planar.params import preset

    t = np.arange(int(round(duration * 100.0))) / 100.0
    u = excitation(t, duration, seed)
    psi0 = float(preset("paper", {}).psi0)
    write_log(path, {"t": t, "torque_f": np.clip(u[:, 0], -torque_max, torque_max),
                     "torque_r": np.clip(u[:, 1], -torque_max, torque_max),
                     "arm_ref": psi0 + u[:, 2]}, {})


def _noisy_log(clean_path, out_path, noise_std, channels, seed):
    from rover_jax.logs import PLANAR_INPUTS, read_log, write_log

    lg = read_log(clean_path)
    rng = np.random.default_rng([seed, 7])
    cols = {"t": lg.t, **{c: lg.columns[c] for c in PLANAR_INPUTS}}
    for c in channels:
        cols[c] = lg.columns[c] + noise_std[c] * rng.standard_normal(lg.t.size)
    write_log(out_path, cols, {"noise_std": {c: noise_std[c] for c in channels},
                               "terrain": lg.meta.get("terrain", "flat")})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--torque-max", type=float, default=80.0)
    ap.add_argument("--set", default="K_F=37000,K_R=21000,C_F=3700,C_R=2000,C_x=21000,mu=0.68",
                    help="the true rover of the check (the design is for it too)")
    ap.add_argument("--criterion", default="A", choices=("D", "A", "E"))
    ap.add_argument("--plan", default=None, help="a plan already designed (its JSON beside)")
    ap.add_argument("--drives", default="designed,excite",
                    help="which drives to record and fit (comma-separated)")
    ap.add_argument("--out", default="design_check.json")
    args = ap.parse_args(argv)

    from rover_jax.cli import main as cli

    work = tempfile.mkdtemp(prefix="design_check_")
    t0 = time.perf_counter()
    if args.plan is None:
        plan, info = os.path.join(work, "plan.csv"), os.path.join(work, "design.json")
        assert cli(["design", "--duration", str(args.duration), "--torque-max",
                    str(args.torque_max), "--criterion", args.criterion, "--set", args.set,
                    "--out", plan, "--json", info]) == 0
    else:
        plan, info = args.plan, os.path.splitext(args.plan)[0] + ".json"
    design_s = time.perf_counter() - t0
    design = json.load(open(info))
    excite = os.path.join(work, "excite.csv")
    _schedule_of_excite(excite, args.duration, args.torque_max, 0)
    noise, channels, names = design["noise_std"], design["channels"], design["fit"]
    truth = dict(kv.split("=") for kv in args.set.split(","))
    rows = []
    drives = [(d, s) for d, s in (("designed", plan), ("excite", excite))
              if d in args.drives.split(",")]
    for drive, schedule in drives:
        clean = os.path.join(work, f"{drive}_clean.csv")
        assert cli(["simulate", "--inputs", schedule, "--set", args.set, "--out", clean,
                    "--v0", str(design.get("v0", 0.0)), "--quiet"]) == 0
        fits = []
        for seed in range(args.seeds):
            log = os.path.join(work, f"{drive}_{seed}.csv")
            _noisy_log(clean, log, noise, channels, seed)
            out = os.path.join(work, f"{drive}_{seed}.json")
            assert cli(["identify", log, "--fit", ",".join(names), "--json", out, "--no-plots",
                        "--quiet"]) == 0
            fits.append(json.load(open(out)))
            print(f"{drive} seed {seed}: {fits[-1]['seconds']:.0f} s", file=sys.stderr)
        for n in names:
            err = np.array([np.log(f["parameters"][n]["value"] / float(truth[n])) for f in fits])
            rel_std = np.array([f["parameters"][n]["std"] / f["parameters"][n]["value"]
                                for f in fits])
            pred = design["predicted_std"][n][drive]
            realised = float(np.sqrt(np.mean(err ** 2)))
            rows.append({"drive": drive, "name": n, "predicted": pred,
                         "reported": float(np.mean(rel_std)), "realised": realised,
                         "ratio": realised / pred})
            print(f"{drive:<9} {n:<5} predicted {pred:.3%}  reported {np.mean(rel_std):.3%}  "
                  f"realised {realised:.3%}  realised/predicted {realised / pred:.2f}")
    with open(args.out, "w") as fh:
        json.dump({"design": design, "design_s": design_s, "rows": rows,
                   "seeds": args.seeds}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
