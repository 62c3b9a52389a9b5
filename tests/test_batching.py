"""Batching: one vmap over parameters, terrains, initial states and inputs (alone and
together) equals a Python loop; a jitted rollout traces once for new values; float32 agrees
with float64."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rover_jax
from rover_jax import terrain as terrain_lib

from _scenarios import P, REF, cast_tree, state_vector

DT = 1e-3
K = 50
B = 3
TRACES = {"rollout": 0}


def _final_state(params, terrain, state0, u):
    """Final (12,) state of a K-interval IMEX rollout (record=None)."""
    final, _, _ = rover_jax.rollout(params, terrain, state0, rover_jax.uniform_inputs(u, DT),
                                    record=None)
    return state_vector(final)


def _counted_final_state(*args):
    TRACES["rollout"] += 1  # Python side effect: runs once per trace, not once per call
    return _final_state(*args)


rollout_final = jax.jit(_counted_final_state)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *trees)


def _unstack(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _inputs(T_F, T_R, arm):
    t = jnp.arange(K) * DT
    return jnp.stack([T_F + 10.0 * jnp.sin(2 * np.pi * 5 * t), T_R + 0.0 * t,
                      REF.tau_hold + arm + 0.0 * t], axis=-1)


BATCH = dict(
    params=_stack([rover_jax.paper_params(K_F=k, mu=m)
                   for k, m in ((2.0e4, 0.5), (2.87e4, 0.9), (4.0e4, 1.2))]),
    terrain=terrain_lib.stack_terrains([terrain_lib.sine(0.03, 2.0, x_begin=-1.5),
                                        terrain_lib.sine(0.05, 1.5, x_begin=-1.5),
                                        terrain_lib.sine(0.02, 3.0, x_begin=-1.5)]),
    state0=_stack([rover_jax.initial_state(P, v) for v in (0.0, 0.5, 1.0)]),
    u=jnp.stack([_inputs(20.0, 30.0, 0.0), _inputs(150.0, 0.0, 5.0), _inputs(-20.0, 40.0, -3.0)]),
)
SINGLE = dict(params=P, terrain=terrain_lib.sine(0.04, 2.0, x_begin=-1.5),
              state0=rover_jax.initial_state(P, 0.8), u=_inputs(25.0, 25.0, 1.0))
ORDER = ("params", "terrain", "state0", "u")


@pytest.mark.parametrize("batched", [("params",), ("terrain",), ("state0", "u"), ORDER],
                         ids=["params", "terrain", "state_and_inputs", "all"])
def test_vmap_equals_python_loop(batched):
    args = [BATCH[k] if k in batched else SINGLE[k] for k in ORDER]
    in_axes = tuple(0 if k in batched else None for k in ORDER)
    out = jax.jit(jax.vmap(_final_state, in_axes=in_axes))(*args)
    loop = np.stack([np.asarray(rollout_final(*[_unstack(a, i) if ax == 0 else a
                                                 for a, ax in zip(args, in_axes)]))
                     for i in range(B)])
    assert out.shape == (B, 12)
    np.testing.assert_allclose(np.asarray(out), loop, rtol=1e-12, atol=1e-12)
    # The batch members really differ (a batching bug could not hide behind equal rows).
    assert np.abs(loop[0] - loop[1]).max() > 1e-6


def test_chunked_batch_equals_the_whole_batch():
    """rover_jax.devices.in_chunks: a batch run in chunks (here 2 chunks of 3) equals the same
    batch run at once, to the Newton tolerance at which the chunks' loops may stop apart."""
    from rover_jax.devices import in_chunks

    params = _stack([_unstack(BATCH["params"], i) for i in (0, 1, 2, 2, 1, 0)])
    params = dataclasses.replace(params, C_x=params.C_x * jnp.linspace(0.8, 1.2, 6))
    whole = jax.vmap(_final_state, in_axes=(0, None, None, None))
    seen = []  # the batch each traced call of the inner function gets

    def counted(p, *rest):
        seen.append(p.C_x.shape[0])
        return whole(p, *rest)

    args = (params, SINGLE["terrain"], SINGLE["state0"], SINGLE["u"])
    flags = (True, False, False, False)
    out, ref = jax.jit(in_chunks(counted, flags, chunk=3))(*args), jax.jit(whole)(*args)
    assert seen == [3]  # it really ran in chunks of 3
    assert out.shape == (6, 12)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-9, atol=1e-9)
    assert np.abs(np.asarray(ref[0] - ref[5])).max() > 1e-6  # the rows differ
    # A chunk that does not divide the batch leaves the function as it is.
    seen.clear()
    assert jax.eval_shape(in_chunks(counted, flags, chunk=4), *args).shape == (6, 12)
    assert seen == [6]


def test_jitted_rollout_traces_once_for_new_values():
    rollout_final(*[SINGLE[k] for k in ORDER])
    before = TRACES["rollout"]
    for scale in (1.1, 0.9):
        p = rover_jax.paper_params(K_F=2.87e4 * scale, C_x=1.5e4 * scale)
        s = rover_jax.initial_state(p, 0.3 * scale)
        out = rollout_final(p, SINGLE["terrain"], s, SINGLE["u"] * scale)
        assert np.all(np.isfinite(np.asarray(out)))
    assert TRACES["rollout"] == before
    assert TRACES["rollout"] == 1  # across the whole module: every call had the same shapes


def test_float32_agrees_with_float64():
    f32 = jnp.float32
    p32 = rover_jax.paper_params(dtype=f32)
    args32 = (p32, cast_tree(SINGLE["terrain"], f32),
              cast_tree(rover_jax.initial_state(p32, 0.8), f32), SINGLE["u"].astype(f32))
    out32 = jax.jit(_final_state)(*args32)
    out64 = rollout_final(*[SINGLE[k] for k in ORDER])
    assert out32.dtype == f32
    scale = np.maximum(np.abs(np.asarray(out64)), 1.0)
    err = np.max(np.abs(np.asarray(out32, dtype=np.float64) - np.asarray(out64)) / scale)
    print(f"\nfloat32 vs float64 after {K} steps: max scaled error {err:.1e}")
    assert err < 2e-5  # measured 2.6e-7 over 50 IMEX steps; float32 epsilon is 6e-8


def _python_in_subprocess(code, env_extra, drop=("XLA_FLAGS", "ROVER_JAX_CPU_DEVICES",
                                                   "ROVER_JAX_FAST_COMPILE")):
    """stdout of `code` in a fresh interpreter (JAX not started), with the variables in
    `drop` removed from this process's environment and env_extra added."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(env_extra, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout


def _devices_in_subprocess(env_extra):
    code = ("from rover_jax.devices import expose_cpu_cores, shard_if_divisible\n"
            "n = expose_cpu_cores()\n"
            "import jax, jax.numpy as jnp\n"
            "x = shard_if_divisible(jnp.arange(6.0), 6)\n"
            "print(n, len(jax.devices()), len(x.sharding.device_set))\n")
    return [int(v) for v in _python_in_subprocess(code, env_extra).split()]


def test_batch_commands_get_one_cpu_device_per_core_when_asked():
    assert _devices_in_subprocess({"ROVER_JAX_CPU_DEVICES": "3"}) == [3, 3, 3]
    assert _devices_in_subprocess({"ROVER_JAX_CPU_DEVICES": "1"}) == [1, 1, 1]
    # A device count the user already put in XLA_FLAGS wins.
    flags = {"ROVER_JAX_CPU_DEVICES": "3", "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert _devices_in_subprocess(flags) == [1, 2, 2]


def test_no_device_flag_once_jax_has_started(monkeypatch):
    from rover_jax.devices import expose_cpu_cores

    jax.devices()  # backends up (they are in any test process)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setenv("ROVER_JAX_CPU_DEVICES", "3")
    assert expose_cpu_cores() == 1
    assert "XLA_FLAGS" not in os.environ  # nothing leaks into subprocesses


def _preset_in_subprocess(env_extra, compile_bound=False):
    """(asked, XLA_FLAGS seen by the backend, a jitted value) in a fresh interpreter."""
    code = ("import os\n"
            "from rover_jax.devices import prefer_fast_compile\n"
            f"asked = prefer_fast_compile(compile_bound={compile_bound})\n"
            "import jax, jax.numpy as jnp\n"
            "v = float(jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.float32(0.5)))\n"
            "print(asked, v, sep='\\n')\n"
            "print(os.environ.get('XLA_FLAGS', ''))\n")
    asked, value, flags = _python_in_subprocess(code, env_extra).split("\n")[:3]
    return asked == "True", flags.strip(), float(value)


def test_commands_ask_for_the_fast_compile_preset_unless_told_otherwise():
    # The preset is set, and this XLA accepts it (an unknown flag would abort the process).
    asked, flags, value = _preset_in_subprocess({})
    assert asked and "--xla_cpu_opt_preset=FAST_COMPILE" in flags
    assert abs(value - 2.0 * np.sin(0.5)) < 1e-6
    # A preset the user already chose wins; ROVER_JAX_FAST_COMPILE=0 turns it off.
    asked, flags, _ = _preset_in_subprocess({"XLA_FLAGS": "--xla_cpu_opt_preset=FAST_RUNTIME"})
    assert not asked and flags == "--xla_cpu_opt_preset=FAST_RUNTIME"
    asked, flags, _ = _preset_in_subprocess({"ROVER_JAX_FAST_COMPILE": "0"})
    assert not asked and "opt_preset" not in flags


def test_compile_bound_commands_ask_for_the_older_loop_emitters():
    # Only a compile-bound job asks for them, and this XLA accepts the flag and computes right.
    asked, flags, value = _preset_in_subprocess({}, compile_bound=True)
    assert asked and "--xla_cpu_opt_preset=FAST_COMPILE" in flags
    assert "--xla_cpu_use_fusion_emitters=false" in flags
    assert abs(value - 2.0 * np.sin(0.5)) < 1e-6
    _, flags, _ = _preset_in_subprocess({})
    assert "fusion_emitters" not in flags
    # The user's own emitter choice wins; ROVER_JAX_FAST_COMPILE=0 turns both off.
    _, flags, _ = _preset_in_subprocess({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"},
                                        compile_bound=True)
    assert "--xla_cpu_use_fusion_emitters=false" not in flags
    assert "--xla_cpu_opt_preset=FAST_COMPILE" in flags
    asked, flags, _ = _preset_in_subprocess({"ROVER_JAX_FAST_COMPILE": "0"}, compile_bound=True)
    assert not asked and flags == ""


def test_only_compile_bound_commands_choose_the_older_emitters():
    from rover_jax import cli

    assert set(cli.COMPILE_BOUND_COMMANDS) == {"identify", "simulate", "reproduce", "design"}
    assert not {"bench", "tune", "sweep", "montecarlo"} & set(cli.COMPILE_BOUND_COMMANDS)
