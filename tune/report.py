"""Tables and figures of tune, sweep and montecarlo (matplotlib, Agg)."""

from __future__ import annotations

import numpy as np

from .objective import TERMS, summarize

STATS = ("mean", "p50", "p95", "cvar")


def before_after_table(before: dict, after: dict, level: float = 0.9,
                       names=("paper", "tuned"), terms=TERMS) -> tuple[str, dict]:
    """A text table (and the same numbers as a dict) of the validation aggregates."""
    sb, sa = summarize(before, level, terms), summarize(after, level, terms)
    rows = [f"{'quantity':<12}{'gains':<8}" + "".join(f"{s:>12}" for s in STATS) + f"{'failures':>10}"]
    for key in ("objective",) + tuple(terms):
        for name, s in zip(names, (sb, sa)):
            a = s[key]
            fails = str(s["failures"]) if key == "objective" else ""
            rows.append(f"{key:<12}{name:<8}" + "".join(f"{a[k]:>12.4g}" for k in STATS) + f"{fails:>10}")
    rows.append(f"lifted wheels (rollouts): {names[0]} {sb['lifted']}, {names[1]} {sa['lifted']};"
                f" CVaR at level {level}")
    return "\n".join(rows), {names[0]: sb, names[1]: sa}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def learning_curve(path: str, history: dict, val_before: float, val_after: float) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(history["step"], history["risk"], "o-", label="training risk")
    ax.axhline(val_before, color="gray", ls="--", label="validation, initial gains")
    ax.axhline(val_after, color="C2", ls="--", label="validation, tuned gains")
    ax.set_xlabel("adam step")
    ax.set_ylabel("objective")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def heat_map(path: str, x_values, y_values, Z, x_label: str, y_label: str, failures=None) -> None:
    """Z (ny, nx) of the mean objective; failed cells hatched."""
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
    ax.set_xticks(np.arange(len(x_values)) + 0.5, [f"{v:.3g}" for v in x_values], rotation=45)
    ax.set_yticks(np.arange(len(y_values)) + 0.5, [f"{v:.3g}" for v in y_values])
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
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


def bands_figure(path: str, t, bands: dict, quantiles) -> None:
    """bands: {'X': (nq, K), ...} of the task error e = x_d - x."""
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
        ax.set_ylabel(f"error {name}")
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def histograms(path: str, metrics: dict, keys=("objective", "e_X", "e_z", "effort")) -> None:
    plt = _plt()
    failed = np.asarray(metrics["failed"])
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3))
    for ax, k in zip(axes, keys):
        v = np.asarray(metrics[k], float)[~failed]
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(40, max(5, v.size // 5)))
        ax.set_title(f"{k} ({failed.sum()} failed)" if k == "objective" else k, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
