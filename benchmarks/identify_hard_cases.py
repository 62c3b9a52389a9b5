"""Identification on logs it was not developed on: success rate over generated hard cases.

Each case is drawn from its seed alone: parameters up to +-40% from the preset (mu 0.45-0.9),
an excitation from gentle (the --excite torques scaled to 0.35, linear tyres) to spin-out
(1.4: wheels break loose, tyres saturate, on class D ground wheels lift off), ISO 8608
class B-D ground, 6, 8 or 10 s, white noise of 0.5-3% of each channel's std, the noise
levels stated in metadata or not, and one of four channel sets (all; no tyre forces; no x;
wheel speeds and struts only). Every fit starts at the preset with the default --fit.

A case succeeds when every parameter the fit calls identifiable is within tolerance (K_F,
K_R, C_x, mu 3%, C_F, C_R 8%) with the truth inside its 95% interval, every parameter it
calls not identifiable has no tight interval, and it never says `converged` at residuals far
above the noise (that is a failure whatever the estimates).

Each case is judged twice, by two readings of "the truth inside its 95% interval". Strict:
inside every parameter's own interval. Six exactly calibrated intervals all cover the truth
together in only 0.95^6 = 74% of cases (less for correlated ones, at most 95%), so a
strict success rate near 95% would mean intervals too wide. Joint: the truth inside the
fit's 95% confidence region of the identifiable parameters together (the JSON covariance,
chi-square with as many degrees of freedom as parameters), which a calibrated fit meets in
95% of cases. Both rates are printed; the per-parameter coverage is the calibration check.

With `--field` each case's run is recorded by field sensors instead (`simulate --sensors`):
encoders, a gyro with a bias (+-0.02 rad/s) and a latency (0-40 ms), an accelerometer, the
struts at 50 or 100 Hz, the arm encoder and x at 5 or 10 Hz, each with its own noise level;
the fit adds `offset:pitch_rate,delay:pitch_rate`, and the tolerances are those of a field
log: K_F, K_R, C_x 5%, mu 3%, C_F, C_R 10%, the bias 0.003 rad/s, the latency 5 ms.

    python benchmarks/identify_hard_cases.py --n 40 --out hard_cases.jsonl

The seeds (default from 7000) are used for nothing else: the method is not tuned on them.
Results are appended one JSON line per case, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

PRESET = dict(K_F=28700.0, K_R=28700.0, C_F=2870.0, C_R=2870.0, C_x=1.5e4, mu=0.9)
TOLERANCE = dict(K_F=0.03, K_R=0.03, C_x=0.03, mu=0.03, C_F=0.08, C_R=0.08)
CHANNEL_SETS = {
    "all": None,
    "no forces": ("x", "z", "pitch", "arm", "vx", "vz", "pitch_rate", "arm_rate", "omega_f",
                  "omega_r", "susp_f", "susp_r"),
    "no x": ("z", "pitch", "arm", "pitch_rate", "arm_rate", "omega_f", "omega_r", "susp_f",
             "susp_r"),
    "wheels and struts": ("omega_f", "omega_r", "susp_f", "susp_r"),
}
INPUTS = ("t", "torque_f", "torque_r", "torque_arm")
FIELD_TOLERANCE = dict(K_F=0.05, K_R=0.05, C_x=0.05, mu=0.03, C_F=0.10, C_R=0.10)
# Absolute tolerances of the sensor parameters [rad/s, s].
SENSOR_TOLERANCE = {"offset:pitch_rate": 0.003, "delay:pitch_rate": 0.005}
FIELD_FIT = tuple(PRESET) + tuple(SENSOR_TOLERANCE)


def draw_field_case(seed: int) -> dict:
    """The case of `seed` (`draw_case`), recorded by field sensors drawn from the same seed."""
    case = draw_case(seed)
    rng = np.random.default_rng([seed, 1])
    bias, latency = float(rng.uniform(-0.02, 0.02)), float(rng.uniform(0.0, 0.04))
    case["sensors"] = {
        "omega_f": {"noise": float(rng.uniform(0.02, 0.1))},
        "omega_r": {"noise": float(rng.uniform(0.02, 0.1))},
        "pitch_rate": {"noise": float(rng.uniform(0.001, 0.005)), "offset": bias,
                       "delay": latency},
        "acc_x": {"noise": float(rng.uniform(0.01, 0.05))},
        "acc_z": {"noise": float(rng.uniform(0.01, 0.05))},
        "susp_f": {"rate": float(rng.choice([50.0, 100.0])), "noise": float(rng.uniform(1e-4, 5e-4))},
        "arm": {"noise": float(rng.uniform(5e-4, 2e-3))},
        "x": {"rate": float(rng.choice([5.0, 10.0])), "noise": float(rng.uniform(0.005, 0.03))},
    }
    case["sensors"]["susp_r"] = dict(case["sensors"]["susp_f"])
    case["truth"].update({"offset:pitch_rate": bias, "delay:pitch_rate": latency})
    case["channels"] = "field"
    return case


def draw_case(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    truth = {k: float(v * rng.uniform(0.6, 1.4)) for k, v in PRESET.items()}
    truth["mu"] = float(rng.uniform(0.45, 0.9))
    return dict(seed=seed, truth=truth, scale=float(rng.uniform(0.35, 1.4)),
                ground=str(rng.choice(["B", "C", "D"])), duration=float(rng.choice([6, 8, 10])),
                noise=float(rng.uniform(0.005, 0.03)), metadata=bool(rng.random() < 0.5),
                channels=str(rng.choice(list(CHANNEL_SETS))))


def make_log(case: dict, folder: str) -> tuple[str, str]:
    """Writes the case's log; returns its path and terrain spec."""
    from rover_jax.cli import main
    from rover_jax.logs import read_log, write_log

    terrain = f"iso8608:{case['ground']},{case['seed']}"
    sets = ",".join(f"{k}={v}" for k, v in case["truth"].items() if k in PRESET)
    program = os.path.join(folder, "program.csv")
    assert main(["simulate", "--excite", "--duration", str(case["duration"]), "--seed",
                 str(case["seed"]), "--terrain", terrain, "--set", sets, "--out", program,
                 "--quiet"]) == 0
    lg = read_log(program)
    # The wheel torques scaled; the arm's servo runs again (without torque_arm the replay
    # servoes it), since the program's arm torques held the arm only on the program's motion.
    cols = {"t": lg.t, "torque_f": lg.columns["torque_f"] * case["scale"],
            "torque_r": lg.columns["torque_r"] * case["scale"]}
    scaled = os.path.join(folder, "scaled.csv")
    write_log(scaled, cols, {})
    full = os.path.join(folder, "full.csv")
    if "sensors" in case:
        spec = os.path.join(folder, "sensors.json")
        with open(spec, "w") as fh:
            json.dump(case["sensors"], fh)
        recording = ["--sensors", spec]
    else:
        recording = ["--noise", str(case["noise"])]
    assert main(["simulate", "--inputs", scaled, "--terrain", terrain, "--set", sets,
                 *recording, "--seed", str(case["seed"]), "--out", full, "--quiet"]) == 0
    lg = read_log(full)
    keep = CHANNEL_SETS.get(case["channels"])
    out_cols = {k: v for k, v in lg.columns.items()
                if k in INPUTS or keep is None or k in keep}
    meta = {"terrain": terrain}
    if case["metadata"]:
        meta["noise_std"] = {k: v for k, v in lg.meta["noise_std"].items() if k in out_cols}
    path = os.path.join(folder, "case.csv")
    write_log(path, out_cols, meta)
    return path, terrain


def joint_distance(case: dict, fit: dict) -> tuple[float, int]:
    """Squared Mahalanobis distance of the truth from the estimate in the fit's covariance
    (its own log / linear space) over the identifiable parameters, and their count; inf
    where the covariance of any of them is missing."""
    cov = fit.get("covariance")
    names = [k for k, p in fit["parameters"].items() if p["identifiable"]]
    if not names:
        return 0.0, 0
    if cov is None:
        return float("inf"), len(names)
    idx = [cov["names"].index(k) for k in names]
    m = np.array([[cov["matrix"][i][j] for j in idx] for i in idx], dtype=float)
    if not np.all(np.isfinite(m)):
        return float("inf"), len(names)
    truth = np.array([case["truth"][k] if cov["space"][i] == "linear"
                      else np.log(case["truth"][k]) for k, i in zip(names, idx)])
    d = truth - np.array([cov["mean"][i] for i in idx])
    return float(d @ np.linalg.solve(m, d)), len(names)


def judge_joint(case: dict, fit: dict, kinds: list[str]) -> tuple[bool, list[str]]:
    """The joint reading (module doc) of a case `judge_case` judged strictly (its `kinds`):
    the per-parameter interval misses replaced by one test of the joint region."""
    from scipy.stats import chi2

    joint = [k for k in kinds if not k.endswith("interval misses")]
    d2, n = joint_distance(case, fit)
    if n and not d2 <= chi2.ppf(0.95, n):
        joint.append(f"truth outside the joint 95% region (chi2 {d2:.3g}, {n} dof)")
    return not joint, joint


def judge_case(case: dict, fit: dict) -> tuple[bool, list[str]]:
    kinds = []
    tolerance = FIELD_TOLERANCE if "sensors" in case else TOLERANCE
    for name, p in fit["parameters"].items():
        truth = case["truth"][name]
        if p["identifiable"] and name in SENSOR_TOLERANCE:
            if abs(p["value"] - truth) > SENSOR_TOLERANCE[name]:
                kinds.append(f"{name} off {p['value'] - truth:+.2g}")
            lo, hi = p["ci95"]
            if lo is None or not lo <= truth <= hi:
                kinds.append(f"{name} interval misses")
        elif p["identifiable"]:
            err = p["value"] / truth - 1.0
            if abs(err) > tolerance[name]:
                kinds.append(f"{name} off {err:+.1%}")
            lo, hi = p["ci95"]
            if lo is None or not lo <= truth <= hi:
                kinds.append(f"{name} interval misses")
        elif p["std"] is not None and p["std"] < 0.05 * p["value"]:
            kinds.append(f"{name} tight interval but flagged")
    if fit.get("converged"):
        ratios = fit.get("level_ratio", {})
        if any(r > 3.0 for r in ratios.values()):
            kinds.append("converged far above the noise")
    return not kinds, kinds


def identify_as_a_user(argv: list[str]) -> int:
    """`rover-jax identify` in a process of its own, as a user runs it: the compiler options
    are fixed by a process's first command (`rover_jax.devices.prefer_fast_compile`), so the
    fit inside this process, after `simulate`, would compile and run differently."""
    return subprocess.run([sys.executable, "-m", "rover_jax", *argv]).returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--n", type=int, default=40, help="number of cases")
    ap.add_argument("--first-seed", type=int, default=7000)
    ap.add_argument("--out", default="hard_cases.jsonl", help="JSON lines, one per case")
    ap.add_argument("--seeds", default=None, metavar="S,S,...",
                    help="these seeds instead of --n from --first-seed (a comparison of two "
                         "methods on cases already drawn)")
    ap.add_argument("--summary", action="store_true", help="only summarise --out")
    ap.add_argument("--field", action="store_true",
                    help="field sensors at their own rates, with a gyro bias and latency")
    args = ap.parse_args(argv)
    if args.summary:
        summary(args.out)
        return 0
    done = set()
    if os.path.exists(args.out):
        with open(args.out) as fh:
            done = {json.loads(line)["seed"] for line in fh if line.strip()}
    seeds = (range(args.first_seed, args.first_seed + args.n) if args.seeds is None
             else [int(v) for v in args.seeds.split(",") if v.strip()])
    for seed in seeds:
        if seed in done:
            continue
        case = draw_field_case(seed) if args.field else draw_case(seed)
        fit_list = ["--fit", ",".join(FIELD_FIT)] if args.field else []
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            try:
                path, terrain = make_log(case, d)
                out = os.path.join(d, "fit.json")
                rc = identify_as_a_user(["identify", path, "--terrain", terrain, *fit_list,
                                         "--json", out, "--no-plots", "--quiet"])
                fit = json.load(open(out)) if rc == 0 else None
            except Exception as exc:  # a crash is a result of the benchmark, not its end
                rc, fit = -1, None
                case["error"] = f"{type(exc).__name__}: {exc}"
            seconds = time.perf_counter() - t0
        if fit is None:
            ok, kinds = False, [f"exit {rc}"]
            ok_joint, joint = ok, kinds
        else:
            ok, kinds = judge_case(case, fit)
            ok_joint, joint = judge_joint(case, fit, kinds)
        rec = dict(case, ok=ok, failures=kinds, ok_joint=ok_joint, joint_failures=joint,
                   covariance=fit and fit.get("covariance"), seconds=round(seconds, 1),
                   converged=fit and fit["converged"], adequate=fit and fit["adequate"],
                   warnings=fit and fit["warnings"],
                   estimates=fit and {k: v["value"] for k, v in fit["parameters"].items()},
                   identifiable=fit and {k: v["identifiable"] for k, v in fit["parameters"].items()},
                   ci95=fit and {k: v["ci95"] for k, v in fit["parameters"].items()})
        with open(args.out, "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(f"seed {seed}: {'ok  ' if ok else 'FAIL'} {'ok  ' if ok_joint else 'FAIL'} "
              f"{case['channels']:<17} scale "
              f"{case['scale']:.2f} noise {case['noise']:.3f} meta {case['metadata']!s:<5} "
              f"{seconds:5.1f} s {'; '.join(kinds)}", flush=True)
    summary(args.out)
    return 0


def summary(path: str) -> None:
    """Success rate, failures by kind and by channel set, and per-parameter interval coverage.

    With six parameters, 95% intervals that are exactly calibrated and independent all cover
    the truth in only 0.95^6 = 74% of cases, so the per-parameter coverage is the figure to
    hold against 95%; the success rate asks more than calibration gives."""
    with open(path) as fh:
        recs = [json.loads(line) for line in fh if line.strip()]
    n = len(recs)
    n_ok = sum(r["ok"] for r in recs)
    print(f"success {n_ok}/{n} = {n_ok / max(n, 1):.0%} (strict: every interval covers)")
    judged = [r for r in recs if "ok_joint" in r]
    if judged:
        n_joint = sum(r["ok_joint"] for r in judged)
        print(f"success {n_joint}/{len(judged)} = {n_joint / len(judged):.0%} (joint: the truth "
              "inside the 95% region)")
    kinds: dict = {}
    for r in recs:
        for k in r["failures"]:
            kind = ("estimate outside tolerance" if " off " in k
                    else k.split(" ", 1)[1] if " " in k else k)
            kinds[kind] = kinds.get(kind, 0) + 1
    print("failures by kind:", ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "none")
    joint_kinds: dict = {}
    for r in judged:
        for k in r["joint_failures"]:
            kind = ("estimate outside tolerance" if " off " in k else "outside the joint region"
                    if "joint" in k else k.split(" ", 1)[1] if " " in k else k)
            joint_kinds[kind] = joint_kinds.get(kind, 0) + 1
    if judged:
        print("joint failures by kind:", ", ".join(
            f"{k} {v}" for k, v in sorted(joint_kinds.items())) or "none")
    for cs in (*CHANNEL_SETS, "field"):
        sub = [r for r in recs if r["channels"] == cs]
        if sub:
            print(f"  {cs:<17} {sum(r['ok'] for r in sub)}/{len(sub)} strict, "
                  f"{sum(bool(r.get('ok_joint')) for r in sub)} joint, adequate "
                  f"{sum(bool(r['adequate']) for r in sub)}, converged "
                  f"{sum(bool(r['converged']) for r in sub)}")
    fitted = [r for r in recs if r["estimates"]]

    def within(r, k, v):
        if k in SENSOR_TOLERANCE:
            return abs(v - r["truth"][k]) <= SENSOR_TOLERANCE[k]
        tolerance = FIELD_TOLERANCE if "sensors" in r else TOLERANCE
        return abs(v / r["truth"][k] - 1) <= tolerance[k]

    n_within = sum(all(r["identifiable"][k] is False or within(r, k, v)
                       for k, v in r["estimates"].items()) for r in fitted)
    print(f"every identifiable estimate within tolerance: {n_within}/{n}")
    names = dict.fromkeys(k for r in fitted for k in r["estimates"])
    cover = {k: [0, 0] for k in names}
    for r in fitted:
        for k in r["estimates"]:
            if r["identifiable"][k]:
                cover[k][1] += 1
                cover[k][0] += not any(f == f"{k} interval misses" for f in r["failures"])
    print("95% interval coverage per parameter:",
          ", ".join(f"{k} {a}/{b}" for k, (a, b) in cover.items()))
    # An estimate outside tolerance whose interval still covers the truth is a log that
    # determines the parameter less precisely than the tolerance asks (the interval says so);
    # one whose interval misses is a fit that claims more than it has.
    limited = sum(bool(r["failures"]) and all(" off " in f for f in r["failures"])
                  for r in recs)
    print(f"failed only on tolerance, every interval covering the truth: {limited}")
    adequate_wrong = sum(bool(r["converged"]) and not r["ok"] and bool(r["adequate"]) for r in recs)
    print(f"adequate but failed: {adequate_wrong}; converged far above the noise: "
          f"{kinds.get('far above the noise', 0)}")


if __name__ == "__main__":
    sys.exit(main())
