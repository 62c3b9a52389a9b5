"""Identification on synthetic logs: recovery, interval coverage, identifiability, bad logs.

Logs come from `rover-jax simulate --excite` (chirps, steps, an arm motion and, from
t = 2.5 s, a tyre-saturating burst) on ISO 8608 class C ground, with parameters 30-50% away
from the preset, which is where every fit starts.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _fit_checks import covariance_agrees

from identify.fit import fit_logs
from identify.report import table
from rover_jax.cli import main
from rover_jax.logs import PLANAR_OUTPUTS, Log, read_log

# The preset (the first guess) is 30-50% off each of these.
TRUTH = dict(K_F=20500.0, K_R=21000.0, C_F=2050.0, C_R=4100.0, C_x=22000.0, mu=0.65)
FIT = ("K_F", "K_R", "C_F", "C_R", "C_x", "mu")
PRESET = dict(K_F=28700.0, K_R=28700.0, C_F=2870.0, C_R=2870.0, C_x=1.5e4, mu=0.9)


def _simulate(path, duration, noise, seed=3):
    sets = ",".join(f"{k}={v}" for k, v in TRUTH.items())
    rc = main(["simulate", "--excite", "--duration", str(duration), "--rate", "100",
               "--terrain", "iso8608:C,7", "--set", sets, "--noise", str(noise),
               "--seed", str(seed), "--out", str(path), "--quiet"])
    assert rc == 0
    return read_log(str(path))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    return {"noisy6": _simulate(d / "noisy6.csv", 6.0, 0.01),
            "clean3": _simulate(d / "clean3.csv", 3.0, 0.0)}


def test_preset_is_30_to_50_percent_off():
    for k, v in TRUTH.items():
        assert 0.3 <= abs(PRESET[k] / v - 1.0) <= 0.5, k


def test_recovers_parameters_with_honest_intervals(logs):
    res = fit_logs([logs["noisy6"]], fit=FIT, holdout=0.0)
    rel = {n: res.values[i] / TRUTH[n] - 1.0 for i, n in enumerate(res.names)}
    print("\nrelative errors", {k: f"{v:+.3%}" for k, v in rel.items()},
          f"in {res.seconds:.0f} s, {res.iterations} iterations")
    assert res.converged
    for n in ("K_F", "K_R", "C_x", "mu"):
        assert abs(rel[n]) < 0.02, (n, rel[n])
    for n in ("C_F", "C_R"):
        assert abs(rel[n]) < 0.05, (n, rel[n])
    u = res.uncertainty
    for i, n in enumerate(res.names):
        assert u.identifiable[i], n
        assert u.ci95[i, 0] <= TRUTH[n] <= u.ci95[i, 1], (n, u.ci95[i], TRUTH[n])
    # Residuals at the optimum are at the noise level the log states.
    for c, r in res.rms.items():
        assert r < 3.0 * res.sigma[c], (c, r, res.sigma[c])
    covariance_agrees(res.as_json())



def _with_noise(log: Log, level: float, seed: int) -> Log:
    rng = np.random.default_rng(seed)
    cols = dict(log.columns)
    noise_std = {}
    for c in PLANAR_OUTPUTS:
        s = level * float(np.std(cols[c]))
        noise_std[c] = s
        cols[c] = cols[c] + s * rng.standard_normal(len(cols[c]))
    return Log(columns=cols, meta={**log.meta, "noise_std": noise_std}, path=f"seed{seed}")


@pytest.mark.slow
def test_intervals_cover_the_truth_over_noise_seeds(logs):
    """20 noise realisations of one 3 s log: the 95% intervals must cover the truth in at
    least 80% of the cases. Fits start near the truth (recovery from a poor guess is the
    test above); every fit reuses one compiled Jacobian (same shapes)."""
    clean = logs["clean3"]
    hits = np.zeros(len(FIT))
    n = 20
    for seed in range(n):
        res = fit_logs([_with_noise(clean, 0.01, 1000 + seed)], fit=FIT, holdout=0.0,
                       init={k: 1.05 * v for k, v in TRUTH.items()}, max_iter=15)
        ci = res.uncertainty.ci95
        hits += [(ci[i, 0] <= TRUTH[nm] <= ci[i, 1]) for i, nm in enumerate(res.names)]
    coverage = hits / n
    print("\ncoverage", dict(zip(FIT, coverage)))
    assert np.all(coverage >= 0.8), dict(zip(FIT, coverage))


def _with_coloured_noise(log: Log, level: float, seed: int, phi: float = 0.8) -> Log:
    """First-order autoregressive noise of std `level` times each channel's std (correlation
    phi from sample to sample: a sensor low-pass filtered at about a fifth of the sample
    rate), its std stated in the metadata."""
    rng = np.random.default_rng(seed)
    cols = dict(log.columns)
    noise_std = {}
    n = len(log.t)
    for c in PLANAR_OUTPUTS:
        s = level * float(np.std(cols[c]))
        e = rng.standard_normal(n) * np.sqrt(1.0 - phi * phi)
        a = np.empty(n)
        a[0] = rng.standard_normal()
        for k in range(1, n):
            a[k] = phi * a[k - 1] + e[k]
        noise_std[c] = s
        cols[c] = cols[c] + s * a
    return Log(columns=cols, meta={**log.meta, "noise_std": noise_std}, path=f"ar{seed}")


@pytest.mark.slow
def test_intervals_cover_the_truth_with_coloured_noise(logs):
    """As above with noise correlated over about nine samples (AR(1), phi = 0.8): intervals
    from white-noise Gauss-Newton would be about 3x too narrow; the sandwich widened by each
    channel's residual autocorrelation time must still cover in at least 80% of 20 cases."""
    clean = logs["clean3"]
    hits = np.zeros(len(FIT))
    n = 20
    for seed in range(n):
        res = fit_logs([_with_coloured_noise(clean, 0.01, 2000 + seed)], fit=FIT, holdout=0.0,
                       init={k: 1.05 * v for k, v in TRUTH.items()}, max_iter=15)
        ci = res.uncertainty.ci95
        hits += [(ci[i, 0] <= TRUTH[nm] <= ci[i, 1]) for i, nm in enumerate(res.names)]
        assert any("correlated in time" in w for w in res.warnings)
    coverage = hits / n
    print("\ncoverage with coloured noise", dict(zip(FIT, coverage)))
    assert np.all(coverage >= 0.8), dict(zip(FIT, coverage))


def test_flags_parameters_the_log_cannot_determine(logs):
    """C_y (cornering stiffness) does not enter the planar model, and mu does not enter a
    log whose tyres never saturate (the first 2.4 s, before the burst): below saturation
    Dugoff's reduction is exactly 1, so the tractions do not depend on mu at all."""
    clean = logs["clean3"]
    keep = clean.t <= 2.4
    early = Log(columns={k: v[keep] for k, v in clean.columns.items()}, meta=clean.meta,
                path="early")
    noisy = _with_noise(early, 0.01, 7)
    # The parameters not fitted at the truth: the model is right, so what the flags say is
    # the log's information, not a misfit (which would also send the fit into its restarts).
    held = {k: v for k, v in TRUTH.items() if k not in ("K_F", "mu")}
    res = fit_logs([noisy], fit=("K_F", "C_y", "mu"), holdout=0.0, overrides=held,
                   init={"K_F": TRUTH["K_F"] * 1.05, "mu": TRUTH["mu"]}, max_iter=10)
    u = res.uncertainty
    status = dict(zip(res.names, u.identifiable))
    print("\n", u.statements)
    assert status == {"K_F": True, "C_y": False, "mu": False}
    out = res.as_json()["parameters"]
    for name in ("C_y", "mu"):
        assert out[name]["std"] is None and out[name]["identifiable"] is False, out[name]
        assert out[name]["value"] == pytest.approx(TRUTH[name] if name == "mu" else
                                                   res.start[res.names.index(name)])
        assert any(s.startswith(f"{name}: not identifiable - the data carry no information")
                   for s in u.statements), u.statements
    assert out["K_F"]["std"] < 0.05 * out["K_F"]["value"]
    assert abs(out["K_F"]["value"] / TRUTH["K_F"] - 1) < 0.01
    # The printed report says so too.
    row = next(line for line in table(res).splitlines() if line.startswith("mu "))
    assert "not identifiable" in row and row.endswith("(!)"), row


def _bad_logs(tmp_path, good: Log):
    cols = good.columns
    n = len(good.t)
    base = {k: v[:50] for k, v in cols.items()}
    cases = {}
    cases["missing_column.csv"] = ({k: v for k, v in base.items() if k != "torque_r"}, {})
    nan = dict(base)
    nan["torque_f"] = nan["torque_f"].copy()
    nan["torque_f"][17] = np.nan  # a gap in an input (a measured column may miss samples)
    cases["nan.csv"] = (nan, {})
    unsampled = dict(base)
    unsampled["pitch"] = np.full(50, np.nan)
    cases["unsampled.csv"] = (unsampled, {})
    back = dict(base)
    back["t"] = back["t"].copy()
    back["t"][20] = back["t"][19]
    cases["time.csv"] = (back, {})
    cases["no_measured.csv"] = ({k: base[k] for k in ("t", "torque_f", "torque_r", "torque_arm")}, {})
    cases["degrees.csv"] = (base, {"units": {"pitch": "deg"}})
    assert n > 50
    paths = {}
    for name, (columns, meta) in cases.items():
        p = tmp_path / name
        header = ",".join(columns)
        rows = np.stack([columns[k] for k in columns], 1)
        with open(p, "w") as fh:  # written by hand: write_log refuses these, as it should
            fh.write(header + "\n")
            for r in rows:
                fh.write(",".join("nan" if not np.isfinite(x) else repr(float(x)) for x in r) + "\n")
        if meta:
            (tmp_path / name.replace(".csv", ".meta.json")).write_text(json.dumps(meta))
        paths[name] = p
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    paths["empty.csv"] = empty
    return paths


def test_bad_logs_exit_2_with_one_line_and_write_nothing(logs, tmp_path, capsys):
    for name, path in _bad_logs(tmp_path, logs["clean3"]).items():
        out = tmp_path / f"{name}.json"
        figs = tmp_path / f"{name}_figs"
        rc = main(["identify", str(path), "--json", str(out), "--out", str(figs)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, name
        assert len(err) == 1 and name in err[0], (name, err)
        assert not out.exists() and not figs.exists(), name


def test_unknown_parameter_exits_2(capsys, tmp_path):
    rc = main(["identify", "--fit", "K_F,K_Q", "--json", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "K_Q" in err[0]
    assert not (tmp_path / "x.json").exists()


def test_example_log_ships_with_truth():
    from rover_jax.logs import example_log_path

    log = read_log(example_log_path())
    assert log.t[-1] - log.t[0] >= 20.0 - 1e-9
    assert set(PLANAR_OUTPUTS) <= set(log.columns)
    truth = log.meta["truth"] if isinstance(log.meta["truth"], dict) else json.loads(log.meta["truth"])
    assert log.meta["terrain"].startswith("iso8608:C")
    for k in FIT:
        assert abs(truth[k] / PRESET[k] - 1.0) > 0.2, k


def test_fit_logs_refuses_float32():
    """A library call without float64 would fit and return numbers (the held-out refit
    stopped at 1e4 times its float64 cost on the example log): it is refused, with the fix."""
    import jax

    from rover_jax.logs import example_log_path

    log = read_log(example_log_path())
    was = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match=r"float64.*jax_enable_x64"):
            fit_logs([log])
    finally:
        jax.config.update("jax_enable_x64", was)
