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

Four-wheel rover (section 5, Figs 14-15; `four_wheel_control`), unless --no-four-wheel: from
rest at the origin on flat ground, 12 s, paper gains, paper four-wheel preset, dt = 1 ms
(1 integrator step per period), both steering laws (side-slip "slip" and the paper's eq 70):
- "crab" (Figs 14-15: X(t), Y(t) desired vs actual): quintic moves of X by 3 m and Y by 2 m
  over 0.5-6.5 s (Fig 8's timing) with yaw held at 0, a straight diagonal that all four
  wheels steer to 33.7 degrees for;
- "turn": a path that needs steering: 1.5 m straight, a 90-degree left turn whose curvature
  rises smoothly to 1/(2 m) and back, 1.5 m straight (9 m), along a quintic arc-length profile
  over 0.5-10.5 s (peak 1.7 m/s), yaw following the path heading.
Both desired motions are sampled every 0.05 s and splined (C^2), so that they batch.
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

from .. import terrain as terrain_mod
from .. import trajectories as TR
from ..extras import figures_wanted, require
from ..planar import controller as C
from ..planar import initial_state
from ..planar.params import paper_params
from ..planar.statics import static_equilibrium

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
    # min and max over every control period (the controller's own accumulators); the median
    # and max_recorded over the recorded samples only (every record_every-th period), which
    # is all that cond_B.png can draw: the peak lasts a few periods and falls between them.
    out["cond_B"] = {"min": float(stats.cond_min), "max": float(stats.cond_max),
                     "median": float(np.median(records["cond_B"])),
                     "max_recorded": float(np.max(records["cond_B"])),
                     "recorded_every_s": float(records["t"][1] - records["t"][0])
                     if len(records["t"]) > 1 else None}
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
    """Figs 8-12 and cond_B.png into out_dir; raises extras.MissingExtra without matplotlib."""
    require("plot", "the paper's figures")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec, stats = results["paper"]
    rec0, _ = results["no_pitch_demand"]
    t = rec["t"]
    paths = []
    cond_min, cond_max = float(stats.cond_min), float(stats.cond_max)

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
        # A wide line under a dashed one: in Fig 9 the two runs' pitch is the same (the
        # demand is not realised), and a solid line on top hid the other.
        ax.plot(t, rec["x"][:, i], "C0", lw=2.5, alpha=0.6, zorder=2, label="actual")
        if i == 1:
            ax.plot(t, rec0["x"][:, i], "C2", ls=(0, (4, 2)), lw=1.0, zorder=3,
                    label="actual, no pitch demand")
            ax.text(0.98, 0.3, f"cond(B) {cond_min:.0f}..{cond_max:.3g} (every control "
                    "period): tractions cannot realise the pitch moment",
                    transform=ax.transAxes, fontsize=8, color="C3", ha="right")
        ax.set_ylabel(f"{TASK_NAMES[i]} [{TASK_UNITS[i]}]")
        ax.set_title(title)
        ax.legend(fontsize=8)
        # Errors are small beside the motions: mm and mrad.
        scale, unit = 1e3, {"m": "mm", "rad": "mrad"}[TASK_UNITS[i]]
        ax_e.plot(t, scale * (rec["x_d"][:, i] - rec["x"][:, i]), "C3", label="error")
        if i != 1:
            ax_e.plot(t, scale * (rec0["x_d"][:, i] - rec0["x"][:, i]), "C2", lw=0.8,
                      label="error, no pitch demand")
        ax_e.set_ylabel(f"error [{unit}]")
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
    ax.semilogy(t, rec["cond_B"], "C3", label=f"recorded every {t[1] - t[0]:.3g} s"
                if len(t) > 1 else "recorded")
    ax.axhline(cond_max, color="k", ls=":", lw=1,
               label=f"max over every control period: {cond_max:.3g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("cond(B)")
    ax.set_title("Conditioning of the traction map B (eq 61)")
    ax.legend(fontsize=8)
    save(fig, "cond_B.png")
    return paths


# ---------------------------------------------------------------------------- four wheels

FW_TASK_NAMES = ("X", "Y", "yaw")
FW_TASK_UNITS = ("m", "m", "rad")
FW_LAWS = ("slip", "paper")  # side-slip steering (default) and eq 70


def four_wheel_trajectories(t_end: float = 12.0, knot_dt: float = 0.05):
    """{"crab", "turn"}: the desired motions of the module docstring, on shared knots."""
    from ..four_wheel import controller as FC

    t = np.arange(0.0, t_end + 0.5 * knot_dt, knot_dt)
    crab = FC.crab_manoeuvre(3.0, 2.0, 0.5, 6.0)
    crab = TR.sampled(t, np.stack([np.asarray(TR.evaluate(crab, tk)[0]) for tk in t]))
    turn = FC.quarter_turn(radius_min=2.0, straight=1.5, t0=0.5, duration=10.0,
                           knot_dt=knot_dt, t_end=t_end)
    return {"crab": crab, "turn": turn}


def simulate_four_wheel(duration: float = 12.0, dt: float = 1e-3, record_every: int = 10):
    """Both manoeuvres under both steering laws (one vmapped run per law).
    Returns (params, {(scenario, law): (records, stats)})."""
    from .. import four_wheel as FW
    from ..four_wheel import controller as FC

    params = FW.paper_four_wheel_params()
    flat = terrain_mod.flat()
    trajs = four_wheel_trajectories(max(duration, 12.0))
    names = tuple(trajs)
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trajs.values())
    gains = FC.paper_four_wheel_gains()
    out = {}
    for law in FW_LAWS:
        cfg = FC.FourWheelConfig(steering=law)
        run = jax.jit(jax.vmap(lambda tr: FC.closed_loop_rollout(
            params, gains, flat, tr, duration, dt, config=cfg, record_every=record_every)))
        res = jax.tree_util.tree_map(np.asarray, run(batch))
        for k, name in enumerate(names):
            rec = {key: v[k] for key, v in res.records.items()}
            stats = FC.Stats4(*[v[k] for v in res.stats])
            out[(name, law)] = (rec, stats)
    return params, out


def four_wheel_metrics(params, records, stats, dt: float) -> dict:
    """RMS / max / final error and 2% settling per task coordinate (as the planar metrics),
    peak torques and demands, saturation counts, allocation residual, steering."""
    from ..four_wheel import controller as FC

    t = records["t"]
    e = records["x_d"] - records["x"]
    out = {"tasks": {}}
    for i, name in enumerate(FW_TASK_NAMES):
        scale = float(np.max(np.abs(records["x_d"][:, i] - records["x_d"][0, i])) + abs(e[0, i]))
        band = 0.02 * scale
        ts = settling_time(t, e[:, i], band) if scale > 0 else None
        out["tasks"][name] = {
            "unit": FW_TASK_UNITS[i], "scale": scale, "band_2pct": band,
            "rms_error": float(np.sqrt(np.mean(e[:, i] ** 2))),
            "max_abs_error": float(np.max(np.abs(e[:, i]))), "final_error": float(e[-1, i]),
            "settling_time_2pct_s": ts, "settled": (ts is not None) if scale > 0 else None}
    wheels = ("fl", "fr", "rl", "rr")
    per = lambda v: {w: float(x) for w, x in zip(wheels, v)}
    T_max = np.asarray(FC.DEFAULT_T_MAX)
    T = np.abs(records["torque"])
    out["peak_torque_Nm"] = per(T.max(0))
    out["torque_limit_Nm"] = per(T_max)
    out["records_over_torque_limit"] = per((T > T_max).sum(0))
    out["peak_demanded_traction_N"] = per(np.abs(records["force_des"]).max(0))
    out["peak_lateral_force_N"] = per(np.abs(records["lateral"]).max(0))
    out["peak_steer_deg"] = per(np.degrees(np.abs(records["delta"]).max(0)))
    out["friction_saturations"] = {w: int(x) for w, x in zip(wheels, stats.friction_saturations)}
    out["torque_saturations"] = {w: int(x) for w, x in zip(wheels, stats.torque_saturations)}
    out["steer_rate_limited"] = {w: int(x) for w, x in zip(wheels, stats.steer_rate_limited)}
    out["infeasible_periods"] = int(stats.infeasible)
    periods = max(int(stats.periods), 1)
    out["allocation_residual"] = {
        "max": dict(zip(("F_X_N", "F_Y_N", "M_z_Nm"), map(float, stats.max_residual))),
        "rms": dict(zip(("F_X_N", "F_Y_N", "M_z_Nm"),
                        map(float, np.sqrt(stats.sq_residual / (periods * dt)))))}
    out["control_periods"] = int(stats.periods)
    speed = np.linalg.norm(records["xd"][:, :2], axis=1)
    out["peak_speed_m_s"] = float(speed.max())
    out["min_normal_load_N"] = float(np.min(records["normal_load"]))
    return out


def four_wheel_figures(results, out_dir: str) -> list[str]:
    """Figs 14-15 and the quarter turn; raises extras.MissingExtra without matplotlib."""
    require("plot", "the paper's figures")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def save(fig, name):
        path = os.path.join(out_dir, name)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    rec, rec70 = results[("crab", "slip")][0], results[("crab", "paper")][0]
    t = rec["t"]
    for i, (name, title) in enumerate((("fig14_four_wheel_x.png", "Fig 14: platform X"),
                                       ("fig15_four_wheel_y.png", "Fig 15: platform Y"))):
        fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True,
                                       gridspec_kw=dict(height_ratios=(2, 1)))
        ax.plot(t, rec["x_d"][:, i], "k--", label="desired")
        ax.plot(t, rec["x"][:, i], "C0", label="actual (side-slip steering)")
        ax.plot(t, rec70["x"][:, i], "C1", lw=0.8, label="actual (eq 70 steering)")
        ax.set_ylabel(f"{FW_TASK_NAMES[i]} [m]")
        ax.set_title(title + " (crab move 3 m x 2 m, yaw 0)")
        ax.legend(fontsize=8)
        ax_e.plot(t, 1e3 * (rec["x_d"][:, i] - rec["x"][:, i]), "C0", label="error, side-slip")
        ax_e.set_ylabel("error [mm]")
        ax_e.set_xlabel("t [s]")
        ax_e.legend(fontsize=8)
        save(fig, name)
    rec, rec70 = results[("turn", "slip")][0], results[("turn", "paper")][0]
    fig, (ax, ax_d) = plt.subplots(1, 2, figsize=(10.0, 4.4))
    ax.plot(rec["x_d"][:, 0], rec["x_d"][:, 1], "k--", label="desired")
    ax.plot(rec["x"][:, 0], rec["x"][:, 1], "C0", label="side-slip steering")
    ax.plot(rec70["x"][:, 0], rec70["x"][:, 1], "C1", lw=0.8, label="eq 70 steering")
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_title("Quarter turn (min radius 2 m): path")
    ax.legend(fontsize=8)
    for j, w in enumerate(("fl", "fr", "rl", "rr")):
        ax_d.plot(rec["t"], np.degrees(rec["delta"][:, j]), f"C{j}", label=f"delta_{w}")
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel("steering [deg]")
    ax_d.set_title("Steering angles (side-slip law)")
    ax_d.legend(fontsize=8)
    save(fig, "four_wheel_turn.png")
    return paths


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "reproduce", help="the paper's planar simulations (Figs 8-12): figures and metrics",
        description="Planar simulations of the paper's section 4 with Table 1 and the paper's "
                    "gains: PNG figures and metrics.json in --out.")
    p.add_argument("--out", default="reproduce_out", metavar="DIR", help="output directory")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="simulated time [s]")
    p.add_argument("--dt", type=float, default=1e-3, metavar="S", help="control period and step [s]")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the metrics to this file")
    p.add_argument("--no-plots", "--no-figures", dest="no_figures", action="store_true",
                   help="metrics only, no figures")
    p.add_argument("--no-four-wheel", action="store_true",
                   help="skip the four-wheel manoeuvres (section 5, Figs 14-15)")
    p.add_argument("--four-wheel-duration", type=float, default=12.0,
                   metavar="S", help="simulated time of the four-wheel manoeuvres [s]")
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
    draw = figures_wanted(args.no_figures)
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
    if draw:
        report["figures"] = figures(params, results, args.out)
    fw_lines = []
    if not getattr(args, "no_four_wheel", False):
        fw_duration = getattr(args, "four_wheel_duration", 12.0)
        if not (math.isfinite(fw_duration) and fw_duration >= args.dt):
            print(f"reproduce: --four-wheel-duration must be at least dt, got {fw_duration}",
                  file=sys.stderr)
            return 2
        fw_steps = int(round(fw_duration / args.dt))
        t0 = time.perf_counter()
        print(f"reproduce: simulating 2 four-wheel manoeuvres x 2 steering laws x {fw_steps} "
              "steps ...", file=sys.stderr, flush=True)
        _, fw_results = simulate_four_wheel(fw_duration, args.dt, max(1, min(10, fw_steps // 100)))
        print(f"reproduce: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        fw = {f"{name}_{'eq70' if law == 'paper' else 'slip'}":
              four_wheel_metrics(None, rec, stats, args.dt)
              for (name, law), (rec, stats) in fw_results.items()}
        fw["scenario"] = {
            "duration_s": fw_duration, "dt_s": args.dt, "substeps": 1,
            "gains": "paper (M_des=I, K_d=20I, K_p=200I, K_F=200 per wheel)",
            "params": "four_wheel paper preset", "terrain": "flat", "sensor": "ideal",
            "steering": "slip: side slip supplies the lateral force (default); eq70: "
                        "delta = atan2(Y_i, X_i), the paper's",
            "desired": "crab (Figs 14-15): X +3 m, Y +2 m quintic 0.5-6.5 s, yaw 0; turn: "
                       "1.5 m straight, 90 deg left turn, min radius 2 m (quintic heading in "
                       "arc length), 1.5 m straight, quintic arc length 0.5-10.5 s, yaw = "
                       "heading; both splined at 0.05 s"}
        if draw:
            fw["figures"] = four_wheel_figures(fw_results, args.out)
        report["four_wheel"] = fw
        for key, m in fw.items():
            if key in ("scenario", "figures"):
                continue
            line = ", ".join(f"{k}: rms {v['rms_error']:.3g} {v['unit']}" for k, v in m["tasks"].items())
            peak = max(m["peak_torque_Nm"].values())
            fw_lines.append(f"four-wheel {key}: {line}; peak torque {peak:.3g} N m, "
                            f"infeasible periods {m['infeasible_periods']}")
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
    for line in fw_lines:
        print(line)
    c = report["paper"]["cond_B"]
    print(f"cond(B): {c['min']:.0f} .. {c['max']:.3g} over every control period (recorded "
          f"samples, as cond_B.png draws them: up to {c['max_recorded']:.3g}); outputs in "
          f"{args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="rover-jax")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
