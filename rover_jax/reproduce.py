"""`rover-jax reproduce`: the paper's planar simulations (section 4, Figs 8-12, Table 1).

The paper does not print its desired motions, so this module states them (and
docs/controller.md repeats them): from rest at the static equilibrium on flat ground,
- X (Fig 8): a quintic move of the CoM by 3 m between t = 0.5 s and 6.5 s;
- pitch (Fig 9): a quintic change by +0.03 rad (nose up) between t = 2 s and 3 s;
- z_ee (Fig 10): the end effector asked to be 5 cm above its rest height from t = 0 (an initial
  error, as the paper's Fig 10 shows one), then a further 15 cm quintic rise between 3 s and 6 s.
The same run without the pitch change is the second scenario ("no_pitch_demand"), so the
effect of the unrealisable pitch demand on X and z_ee can be seen apart. Paper gains, Table 1
parameters, ideal force sensor, dt = 1 ms.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import controller as C
from . import terrain as terrain_mod
from . import trajectories as TR
from .params import paper_params
from .rollout import initial_state
from .statics import static_equilibrium

TASK_NAMES = ("X", "theta", "z_ee")
TASK_UNITS = ("m", "rad", "m")


def rest_task(params, ref, terrain):
    """The task (X, theta, z_ee) (3,) of the rover at rest at the static equilibrium."""
    s = initial_state(params)
    kin = C.controller_model(params, ref, terrain, s.q, s.qd)[0]
    return C.task(kin, s.q, s.qd)[0]


def paper_trajectory(x0, pitch_change: float = 0.03, dtype=None) -> TR.Trajectory:
    """The desired motions stated in the module docstring, from the rest task x0 (3,)."""
    x0 = jnp.asarray(x0)
    return TR.combine(TR.constant(x0 + jnp.array([0.0, 0.0, 0.05]), dtype),
                      TR.polynomial_move([0.0, 0.0, 0.0], [3.0, pitch_change, 0.15],
                                         [0.5, 2.0, 3.0], [6.0, 1.0, 3.0], dtype))


def settling_time(t, err, band):
    """First time after which |err| <= band for good: 0 if always inside, None if never."""
    outside = np.nonzero(np.abs(err) > band)[0]
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(t) - 1:
        return None
    return float(t[outside[-1] + 1])


def metrics(params, records, stats) -> dict:
    """RMS and max error and 2% settling time per task coordinate, peak torques, saturation
    counts, cond(B) range. The 2% band is of each coordinate's scale: the largest excursion of
    its desired value plus its initial error."""
    t = records["t"]
    x, x_d = records["x"], records["x_d"]
    e = x_d - x
    out = {"tasks": {}}
    for i, name in enumerate(TASK_NAMES):
        scale = float(np.max(np.abs(x_d[:, i] - x_d[0, i])) + abs(e[0, i]))
        band = 0.02 * scale
        ts = settling_time(t, e[:, i], band) if scale > 0 else None
        out["tasks"][name] = {
            "unit": TASK_UNITS[i], "scale": scale, "band_2pct": band,
            "rms_error": float(np.sqrt(np.mean(e[:, i] ** 2))),
            "max_abs_error": float(np.max(np.abs(e[:, i]))),
            "final_error": float(e[-1, i]),
            "settling_time_2pct_s": ts, "settled": (ts is not None) if scale > 0 else None,
        }
    T = records["torque"]
    out["peak_torque_Nm"] = {"front": float(np.max(np.abs(T[:, 0]))),
                             "rear": float(np.max(np.abs(T[:, 1])))}
    out["peak_demanded_traction_N"] = {"front": float(np.max(np.abs(records["force_des"][:, 0]))),
                                       "rear": float(np.max(np.abs(records["force_des"][:, 1])))}
    out["peak_arm_torque_Nm"] = float(np.max(np.abs(records["tau_arm"])))
    out["friction_saturations"] = {"front": int(stats.friction_saturations[0]),
                                   "rear": int(stats.friction_saturations[1])}
    out["torque_saturations"] = {"front": int(stats.torque_saturations[0]),
                                 "rear": int(stats.torque_saturations[1])}
    out["control_periods"] = int(stats.periods)
    out["cond_B"] = {"min": float(stats.cond_min), "max": float(stats.cond_max),
                     "median": float(np.median(records["cond_B"]))}
    out["min_normal_load_N"] = float(np.min(records["normal_load"]))
    return out


def simulate(duration: float = 10.0, dt: float = 1e-3, record_every: int = 10):
    """Both scenarios in one vmapped run. Returns (params, {name: (records, stats)})."""
    params = paper_params()
    ref = static_equilibrium(params)
    flat = terrain_mod.flat()
    x0 = rest_task(params, ref, flat)
    trajs = [paper_trajectory(x0, 0.03), paper_trajectory(x0, 0.0)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trajs)
    gains = C.paper_gains()
    run = jax.jit(jax.vmap(lambda tr: C.closed_loop_rollout(
        params, gains, flat, tr, duration, dt, record_every=record_every, ref=ref)))
    res = run(batch)
    res = jax.tree_util.tree_map(np.asarray, res)
    out = {}
    for k, name in enumerate(("paper", "no_pitch_demand")):
        rec = {key: v[k] for key, v in res.records.items()}
        stats = C.ControllerStats(*[v[k] for v in res.stats])
        out[name] = (rec, stats)
    return params, out


def figures(params, results, out_dir: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec, _ = results["paper"]
    rec0, _ = results["no_pitch_demand"]
    t = rec["t"]
    paths = []

    def save(fig, name):
        path = os.path.join(out_dir, name)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    titles = ("Fig 8: CoM position X", "Fig 9: pitch theta (above static theta0)",
              "Fig 10: end-effector height z_ee")
    for i, (name, title) in enumerate(zip(("fig08_x.png", "fig09_pitch.png", "fig10_z_ee.png"),
                                          titles)):
        fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True,
                                       gridspec_kw=dict(height_ratios=(2, 1)))
        ax.plot(t, rec["x_d"][:, i], "k--", label="desired")
        ax.plot(t, rec["x"][:, i], "C0", label="actual")
        if i == 1:
            ax.plot(t, rec0["x"][:, i], "C2", lw=0.8, label="actual, no pitch demand")
            ax.text(0.02, 0.05, f"cond(B) {np.min(rec['cond_B']):.0f}..{np.max(rec['cond_B']):.2g}:"
                    " tractions cannot realise the pitch moment", transform=ax.transAxes,
                    fontsize=8, color="C3")
        ax.set_ylabel(f"{TASK_NAMES[i]} [{TASK_UNITS[i]}]")
        ax.set_title(title)
        ax.legend(fontsize=8)
        ax_e.plot(t, rec["x_d"][:, i] - rec["x"][:, i], "C3", label="error")
        if i != 1:
            ax_e.plot(t, rec0["x_d"][:, i] - rec0["x"][:, i], "C2", lw=0.8,
                      label="error, no pitch demand")
        ax_e.set_ylabel("error")
        ax_e.set_xlabel("t [s]")
        ax_e.legend(fontsize=8)
        save(fig, name)
    R = (float(params.R_F), float(params.R_R))
    for j, (name, wheel) in enumerate((("fig11_front_torque.png", "front"),
                                       ("fig12_rear_torque.png", "rear"))):
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        ax.plot(t, R[j] * rec["force_des"][:, j], "k--", label="R F^des (desired, slip equilibrium)")
        ax.plot(t, rec["torque"][:, j], "C0", label="motor torque T")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("torque [N m]")
        ax.set_title(f"Fig {11 + j}: {wheel} wheel torque")
        ax.legend(fontsize=8)
        save(fig, name)
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.semilogy(t, rec["cond_B"], "C3")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("cond(B)")
    ax.set_title("Conditioning of the traction map B (eq 61)")
    save(fig, "cond_B.png")
    return paths


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "reproduce", help="the paper's planar simulations (Figs 8-12): figures and metrics",
        description="Planar simulations of the paper's section 4 with Table 1 and the paper's "
                    "gains: PNG figures and metrics.json in --out.")
    p.add_argument("--out", default="reproduce_out", help="output directory (default %(default)s)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time [s]")
    p.add_argument("--dt", type=float, default=1e-3, help="control period and step [s]")
    p.add_argument("--json", default=None, help="also write the metrics to this file")
    p.add_argument("--no-figures", action="store_true", help="metrics only")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if not (math.isfinite(args.duration) and args.duration > 0):
        print(f"reproduce: --duration must be positive, got {args.duration}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.dt) and 0 < args.dt <= args.duration):
        print(f"reproduce: --dt must be in (0, duration], got {args.dt}", file=sys.stderr)
        return 2
    jax.config.update("jax_enable_x64", True)
    os.makedirs(args.out, exist_ok=True)
    steps = int(round(args.duration / args.dt))
    record_every = max(1, min(10, steps // 100))
    t0 = time.perf_counter()
    print(f"reproduce: simulating 2 scenarios x {steps} steps of {args.dt * 1e3:g} ms ...",
          file=sys.stderr, flush=True)
    params, results = simulate(args.duration, args.dt, record_every)
    print(f"reproduce: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    report = {name: metrics(params, rec, stats) for name, (rec, stats) in results.items()}
    report["scenario"] = {
        "duration_s": args.duration, "dt_s": args.dt, "gains": "paper (M_des=I, K_d=20I, "
        "K_p=200I, K_F=200)", "terrain": "flat", "sensor": "ideal",
        "desired": "X: +3 m quintic 0.5-6.5 s; theta: +0.03 rad quintic 2-3 s (0 in "
                   "no_pitch_demand); z_ee: +5 cm from t=0 then +15 cm quintic 3-6 s",
    }
    if not args.no_figures:
        report["figures"] = figures(params, results, args.out)
    text = json.dumps(report, indent=2)
    tmp = os.path.join(args.out, "metrics.json.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, os.path.join(args.out, "metrics.json"))
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            fh.write(text)
        os.replace(args.json + ".tmp", args.json)
    for name in ("paper", "no_pitch_demand"):
        m = report[name]["tasks"]
        line = ", ".join(f"{k}: rms {v['rms_error']:.3g} {v['unit']}, settle "
                         f"{'never' if v['settling_time_2pct_s'] is None else format(v['settling_time_2pct_s'], '.2f') + ' s'}"
                         for k, v in m.items())
        print(f"{name}: {line}")
    c = report["paper"]["cond_B"]
    print(f"cond(B): {c['min']:.0f} .. {c['max']:.3g}; outputs in {args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="rover-jax")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
