"""Monte Carlo: bit-for-bit reproducible, a resumed run equals an uninterrupted one, samples
do not depend on the chunking, and a sharded batch equals the unsharded one (4 forced CPU
devices, in a subprocess: the device count is fixed when JAX starts). The comparison runs
in float64: XLA vectorises a per-device batch of 2 differently from a batch of 8, and in
float32 that rounding difference grows to 0.6% in the sampled stiff-loop torques (effort)."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from rover_jax import paper_params
from rover_jax.cli import UsageError, main
from tune import batch, montecarlo as MC, scenarios
from tune.gains_io import load_gains

batch.enable_compilation_cache()
SC = scenarios.get_scenario("short")
P = paper_params(dtype=batch.DTYPE)
VARY = MC.parse_vary("K_F=x0.8:1.2,mu=0.6:0.9,m0=550:650")
KW = dict(n=24, seed=7, chunk=16)  # two chunks, the second padded


def _run(out, **kw):
    return MC.run_chunks(SC, load_gains(None), P, VARY, out_dir=str(out), **dict(KW, **kw))


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_same_seed_bit_for_bit_and_resume(tmp_path):
    t = _run(tmp_path / "a")
    assert t["complete"] and t["computed"] == 2
    a = MC.load(str(tmp_path / "a"))
    assert a["objective"].shape == (24,) and a["x"].shape[0] == 24
    _run(tmp_path / "b")
    _same(a, MC.load(str(tmp_path / "b")))
    # interrupted after one chunk, then resumed: the same numbers
    t = _run(tmp_path / "c", max_chunks=1)
    assert not t["complete"] and t["computed"] == 1
    t = _run(tmp_path / "c")
    assert t["complete"] and t["computed"] == 1 and t["skipped"] == 1
    _same(a, MC.load(str(tmp_path / "c")))
    # a different seed differs; other settings in the same folder are refused
    with pytest.raises(UsageError):
        _run(tmp_path / "a", seed=8)
    res = MC.analyse(a, SC)
    assert set(res["bands"]) == {"X", "theta", "z_ee"}
    assert res["bands"]["X"].shape == (len(MC.QUANTILES), SC.steps // SC.record_every)
    assert res["summary"]["failures"] == int(a["failed"].sum())


def test_samples_do_not_depend_on_chunking():
    one = MC.sample_params(P, VARY, 3, [5])
    many = MC.sample_params(P, VARY, 3, range(10))
    for name in VARY:
        assert float(getattr(one, name)[0]) == float(getattr(many, name)[5])
    t1 = scenarios.terrain_batch(SC.terrain, 3, [5])
    t10 = scenarios.terrain_batch(SC.terrain, 3, 10)
    np.testing.assert_array_equal(t1.heights[0], t10.heights[5])
    assert float(many.mu.min()) >= 0.6 and float(many.mu.max()) <= 0.9
    ratio = np.asarray(many.K_F) / float(P.K_F)
    assert ratio.min() >= 0.8 - 1e-6 and ratio.max() <= 1.2 + 1e-6


def test_vary_syntax():
    assert MC.parse_vary("K_F=x0.8:1.2, mu=0.6:0.9") == {"K_F": ("rel", 0.8, 1.2),
                                                        "mu": ("abs", 0.6, 0.9)}
    for bad in ("mu=0.9", "mu=1:0.5", "zz=1:2", "mu=a:b"):
        with pytest.raises(UsageError):
            MC.parse_vary(bad)


def test_cli_montecarlo_resumes(tmp_path, capsys):
    args = ["montecarlo", "--n", "24", "--chunk", "16", "--seed", "7", "--quiet",
            "--vary", "K_F=x0.8:1.2,mu=0.6:0.9,m0=550:650", "--out", str(tmp_path / "mc")]
    assert main(args + ["--max-chunks", "1"]) == 0
    assert "rerun to resume" in capsys.readouterr().out
    assert main(args + ["--json", str(tmp_path / "mc.json")]) == 0
    s = json.loads((tmp_path / "mc.json").read_text())
    assert s["summary"]["n"] == 24 and "failures" in s["summary"]
    assert (tmp_path / "mc" / "bands.png").exists() and (tmp_path / "mc" / "metrics.png").exists()


SHARDED = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.local_device_count() == 4, jax.local_devices()
    from rover_jax import paper_params
    from tune import batch, montecarlo as MC, scenarios
    from tune.gains_io import load_gains
    batch.enable_compilation_cache()
    batch.DTYPE = jnp.float64  # float32 rounding differs with the per-device batch size
    sc = scenarios.get_scenario("short", duration=0.4)
    P = paper_params(dtype=batch.DTYPE)
    idx = range(8)
    params = MC.sample_params(P, MC.parse_vary("mu=0.6:0.9,C_x=x0.8:1.2"), 1, idx)
    terr = scenarios.terrain_batch(sc.terrain, 1, idx)
    a = batch.evaluate(sc, load_gains(None), params, terr, sharded=True)
    b = batch.evaluate(sc, load_gains(None), params, terr, sharded=False)
    exact = all(np.array_equal(a[k], b[k]) for k in a)
    for k in a:
        np.testing.assert_allclose(a[k].astype(float), b[k].astype(float), rtol=1e-9, atol=1e-12, err_msg=k)
    assert np.array_equal(a["failed"], b["failed"])
    print("SHARDED_OK exact" if exact else "SHARDED_OK close")
""")


def test_sharded_equals_unsharded():
    # Four devices, with the compiler options conftest asked for (the subprocess compiles
    # the batch twice, sharded and not).
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    print(r.stdout.strip())
    assert "SHARDED_OK" in r.stdout
