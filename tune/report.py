"""Tables and figures of tune, sweep and montecarlo (matplotlib, Agg; every figure raises
rover_jax.extras.MissingExtra without it)."""

from __future__ import annotations

import numpy as np

from rover_jax.extras import require

from .objective import TERMS, summarize

STATS = ("mean", "p50", "p95", "cvar")


def before_after_table(before: dict, after: dict, level: float = 0.9,
                       names=("paper", "tuned"), terms=TERMS) -> tuple[str, dict]:
    """A text table (and the same numbers as a dict) of the validation aggregates of two
    gain sets."""
    return comparison_table({names[0]: before, names[1]: after}, level, terms)


def comparison_table(results: dict, level: float = 0.9, terms=TERMS) -> tuple[str, dict]:
    """The validation aggregates of several gain sets ({name: per-rollout metrics}, all on
    the same rollouts): a text table and the same numbers as a dict."""
    stats = {name: summarize(m, level, terms) for name, m in results.items()}
    width = max(8, max(len(n) for n in stats) + 1)
    rows = [f"{'quantity':<12}{'gains':<{width}}" + "".join(f"{s:>12}" for s in STATS)
            + f"{'failures':>10}"]
    for key in ("objective",) + tuple(terms):
        for name, s in stats.items():
            a = s[key]
            fails = str(s["failures"]) if key == "objective" else ""
            rows.append(f"{key:<12}{name:<{width}}" + "".join(f"{a[k]:>12.4g}" for k in STATS)
                        + f"{fails:>10}")
    rows.append("lifted wheels (rollouts): " + ", ".join(f"{n} {s['lifted']}"
                                                        for n, s in stats.items())
                + f"; CVaR at level {level}")
    return "\n".join(rows), stats


def _plt():
    require("plot", "this figure")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def sweep_table(axes, J, F) -> str:
    """The sweep's text table: one row per value of the first axis; for two axes one column
    per value of the second (a cell's failures follow its value as F<count>), else columns
    of the mean objective and failures. J, F: (n_x, n_y) (n_y = 1 for one axis)."""
    xs = axes[0].values
    width = max(12, len(axes[0].label) + 2)
    if len(axes) == 1:
        rows = [f"{axes[0].label:>{width}}{'mean objective':>16}{'failures':>10}"]
        rows += [f"{x:>{width}.4g}{J[i, 0]:>16.4g}{int(F[i, 0]):>10d}" for i, x in enumerate(xs)]
        return "\n".join(rows)
    # A cell is a value (10 wide) and, after a space, its failures (F<count>).
    rows = [f"{'':>{width}}  mean objective; columns: {axes[1].label}",
            f"{axes[0].label:>{width}}" + "".join(f"{y:>10.4g}{'':5}" for y in axes[1].values)]
    for i, x in enumerate(xs):
        rows.append(f"{x:>{width}.4g}" + "".join(
            f"{J[i, j]:>10.4g} {'F' + str(int(F[i, j])) if F[i, j] else '':<4}"
            for j in range(len(axes[1].values))))
    return "\n".join(rows)


def learning_curve(path: str, history: dict, val_before: float, val_after: float) -> None:
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(history["step"], history["risk"], "o-", label="training risk")
    ax.axhline(val_before, color="gray", ls="--", label="validation, initial gains")
    ax.axhline(val_after, color="C2", ls="--", label="validation, tuned gains")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole numbers
    ax.set_xlabel("adam step")
    ax.set_ylabel("objective")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def heat_map(path: str, x_values, y_values, Z, x_label: str, y_label: str, failures=None) -> None:
    """Z (ny, nx) of the mean objective; failed cells labelled with their failure count, the
    best (lowest) cell outlined."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    Zl = np.log10(np.maximum(np.asarray(Z, float), 1e-12))
    im = ax.pcolormesh(np.arange(len(x_values) + 1), np.arange(len(y_values) + 1), Zl,
                       cmap="viridis", shading="flat")
    fig.colorbar(im, ax=ax, label="log10 mean objective")
    if failures is not None:
        for (j, i), f in np.ndenumerate(np.asarray(failures)):
            if f:
                ax.text(i + 0.5, j + 0.5, f"{int(f)}F", ha="center", va="center", color="w", fontsize=7)
    j, i = np.unravel_index(int(np.argmin(np.asarray(Z, float))), np.shape(Z))
    ax.add_patch(plt.Rectangle((i, j), 1, 1, fill=False, edgecolor="red", lw=2))
    ax.text(i + 0.5, j + 0.15, "best", ha="center", va="bottom", color="red", fontsize=7)
    ax.set_xticks(np.arange(len(x_values)) + 0.5, [f"{v:.3g}" for v in x_values], rotation=45)
    ax.set_yticks(np.arange(len(y_values)) + 0.5, [f"{v:.3g}" for v in y_values])
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(f"mean objective over the {y_label} x {x_label} grid (best outlined)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def sweep_line(path: str, x_values, Z, x_label: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(x_values, Z, "o-")
    ax.set_xlabel(x_label)
    ax.set_ylabel("mean objective")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bands_figure(path: str, t, bands: dict, quantiles, units: dict | None = None,
                 title: str | None = None) -> None:
    """bands: {'X': (nq, K), ...} of the task error e = x_d - x; units: {'X': 'm', ...};
    title: a line above the panels (what the samples are)."""
    plt = _plt()
    names = list(bands)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.2 * len(names)), sharex=True)
    nq = len(quantiles)
    for ax, name in zip(np.atleast_1d(axes), names):
        b = np.asarray(bands[name])
        for k in range(nq // 2):
            ax.fill_between(t, b[k], b[nq - 1 - k], alpha=0.25, color="C0",
                            label=f"{quantiles[k]:.0%}-{quantiles[nq - 1 - k]:.0%}")
        ax.plot(t, b[nq // 2], color="C0", label="median")
        unit = (units or {}).get(name)
        ax.set_ylabel(f"error {name}" + (f" [{unit}]" if unit else ""))
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    if title:
        np.atleast_1d(axes)[0].set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# What each Monte Carlo metric is (objective.py), for the histograms' axes.
_METRIC_LABELS = {"objective": "objective J", "effort": "effort term (torque / limit)^2"}


def _metric_label(key: str) -> str:
    if key.startswith("e_"):
        return f"{key} term (rms error / scale)^2"
    return _METRIC_LABELS.get(key, key)


def histograms(path: str, metrics: dict, keys=("objective", "e_X", "e_theta", "e_z", "effort")) -> None:
    """One histogram per metric of the samples that did not fail; keys the metrics lack
    are left out."""
    plt = _plt()
    failed = np.asarray(metrics["failed"])
    from matplotlib.ticker import MaxNLocator

    keys = [k for k in keys if k in metrics]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3), squeeze=False)
    for ax, k in zip(axes[0], keys):
        v = np.asarray(metrics[k], float)[~failed]
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(40, max(5, v.size // 5)))
        ax.set_title(f"{k} ({failed.sum()} failed)" if k == "objective" else k, fontsize=9)
        ax.xaxis.set_major_locator(MaxNLocator(4))  # five panels side by side: few ticks
        ax.set_xlabel(_metric_label(k), fontsize=8)
        ax.set_ylabel("samples", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
