"""What a fit tells its user: the table, the JSON, and figures of fitted against measured."""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from rover_jax.extras import require
from rover_jax.files import make_ordinary
from rover_jax.logs import si_unit

from .fit import FitResult
from .sensors import is_sensor


def _fmt(v):
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v:.6g}"


def table(result: FitResult, truth: dict | None = None) -> str:
    u = result.uncertainty
    w = max([10] + [len(n) for n in result.names])
    head = f"{'parameter':<{w}} {'estimate':>12} {'std':>11} {'95% interval':>27} {'start':>11}"
    if truth:
        head += f" {'truth':>11} {'error':>8}"
    lines = [head, "-" * len(head)]
    for i, n in enumerate(result.names):
        lo, hi = (_fmt(b) if np.isfinite(b) else "open" for b in u.ci95[i])
        ci = f"[{lo}, {hi}]" if np.isfinite(u.std[i]) else "not identifiable"
        row = (f"{n:<{w}} {_fmt(result.values[i]):>12} {_fmt(u.std[i]):>11} {ci:>27} "
               f"{_fmt(result.start[i]):>11}")
        if truth and n in truth and is_sensor(n):  # a sensor parameter's error in its units
            row += f" {_fmt(truth[n]):>11} {result.values[i] - truth[n]:>+8.2g}"
        elif truth and n in truth:
            err = result.values[i] / truth[n] - 1.0
            row += f" {_fmt(truth[n]):>11} {err:>+8.2%}"
        if not u.identifiable[i]:
            row += "  (!)"
        lines.append(row)
    lines.append("")
    lines.append("rms of residuals (training): " + ", ".join(
        f"{c}={v:.3g}" for c, v in result.rms.items()))
    if result.validation_rms:
        lines.append("rms of residuals (held out): " + ", ".join(
            f"{c}={v:.3g}" for c, v in result.validation_rms.items()))
    if result.noise_known:
        lines.append("noise levels from the log metadata")
    else:
        lines.append("noise levels estimated from the residuals; read off the samples: " + ", ".join(
            f"{c}={v:.3g}" for c, v in result.sample_noise.items()))
    lines.append(f"converged: {result.converged} after {result.iterations} iterations "
                 f"and {result.state_evaluations} states-only Jacobian evaluations "
                 f"({result.method}, {result.seconds:.1f} s)")
    lines.append(f"adequate: {result.adequate} (does the model explain the data?)")
    lines += [f"  - {w}" for w in result.warnings]
    if u.statements:
        lines.append("identifiability:")
        lines += [f"  - {s}" for s in u.statements]
    else:
        lines.append("identifiability: every fitted parameter is determined by the data")
    return "\n".join(lines)


def write_json_atomic(path: str, obj: dict) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=2)
        make_ordinary(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def figures(result: FitResult, out_dir: str) -> list[str]:
    """measured-vs-fitted channels and residuals, one PNG each (written atomically); raises
    rover_jax.extras.MissingExtra without matplotlib."""
    require("plot", "identify's figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prob = result.problem
    seg = prob.seg
    S = prob.S
    pred, _ = prob.predictions(result.x[:prob.P], result.x[prob.P:].reshape(S, prob.N))
    t_samples = np.concatenate([seg.t[:, :1], seg.t + seg.dt], axis=1)  # (S, L + 1)
    channels = seg.channels
    first = seg.log_index == 0
    n = len(channels)
    cols = 2
    rows = int(np.ceil(n / cols))
    paths = []
    os.makedirs(out_dir, exist_ok=True)
    validation = set(result.validation_segments.tolist())
    for kind in ("channels", "residuals"):
        fig, axes = plt.subplots(rows, cols, figsize=(12, 1.8 * rows + 1), sharex=True,
                                 squeeze=False)
        for k, c in enumerate(channels):
            ax = axes[k // cols, k % cols]
            # One line per colour, the segments separated by NaN breaks (a line per segment
            # made the figures take 3 s on the example log).
            for held, colour in ((False, "tab:blue"), (True, "tab:orange")):
                tt, yy, pp = [], [], []
                for j in np.nonzero(first)[0]:
                    if (j in validation) == held:
                        m = seg.mask[j, :, k]
                        tt += [t_samples[j][m], [np.nan]]
                        yy += [seg.y[j, m, k], [np.nan]]
                        pp += [pred[j, m, k], [np.nan]]
                if not tt:
                    continue
                tt, yy, pp = map(np.concatenate, (tt, yy, pp))
                if kind == "channels":
                    ax.plot(tt, yy, ".", ms=1.5, color="0.6")
                    ax.plot(tt, pp, "-", lw=1.0, color=colour)
                else:
                    ax.plot(tt, yy - pp, ".", ms=1.5, color=colour)
            unit = si_unit(c)
            ax.set_ylabel(f"{c} [{unit}]" if unit else c, fontsize=8)
            ax.tick_params(labelsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("t [s]")
        title = ("measured (grey) and fitted (blue: training, orange: held out)"
                 if kind == "channels" else "residuals, measured - fitted (orange: held out)")
        fig.suptitle(f"{title}; segments start from fitted states", fontsize=10)
        # Fixed margins: tight_layout measured every tick label of the 16 axes (1.3 s).
        inch = 1.0 / fig.get_figheight()
        fig.subplots_adjust(left=0.07, right=0.985, bottom=0.55 * inch, top=1 - 0.6 * inch,
                            hspace=0.12, wspace=0.16)
        path = os.path.join(out_dir, f"fit_{kind}.png")
        tmp = path + ".tmp.png"
        fig.savefig(tmp, dpi=90)
        plt.close(fig)
        os.replace(tmp, path)
        paths.append(path)
    return paths
