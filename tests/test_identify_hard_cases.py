"""Five of the benchmark's hard cases (benchmarks/identify_hard_cases.py), each fitted by
`rover-jax identify`: a spin-out without tyre forces and a log without a position, from
seeds the benchmark's held-out runs do not use, fitted from the preset and judged by the
benchmark's own strict rule (every identifiable estimate within tolerance with the truth in
its 95% interval, no tight interval on a parameter called not identifiable, no `converged`
far above the noise); two wheels-and-struts logs of earlier runs, 12031, which showed the
unlogged arm's mirror pose, and 19027, where the arm swung, judged the same way; and one,
20020, whose wheels both spin out, started at the truth, which must stay there."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from rover_jax.cli import main

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def hard_cases():
    # The repository keeps benchmarks/ beside tests/; CI runs the tests from a clone.
    assert (BENCHMARKS / "identify_hard_cases.py").is_file(), BENCHMARKS
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import identify_hard_cases
    finally:
        sys.path.remove(str(BENCHMARKS))
    return identify_hard_cases


def _assert_recovered(hard_cases, case, tmp_path):
    """Fits the case's log from the preset and judges it by the benchmark's rule."""
    path, terrain = hard_cases.make_log(case, str(tmp_path))
    out = tmp_path / "fit.json"
    assert main(["identify", path, "--terrain", terrain, "--json", str(out), "--no-plots",
                 "--quiet"]) == 0
    fit = json.loads(out.read_text())
    ok, failures = hard_cases.judge_case(case, fit)
    print(f"\n{case['channels']}, scale {case['scale']:.2f}, noise {case['noise']:.3f}:",
          {k: f"{v['value'] / case['truth'][k] - 1:+.2%}" for k, v in fit["parameters"].items()},
          failures)
    assert ok, failures
    assert fit["adequate"] and fit["converged"], fit["warnings"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7102, 7119])
def test_a_hard_case_is_recovered(hard_cases, seed, tmp_path):
    _assert_recovered(hard_cases, hard_cases.draw_case(seed), tmp_path)


@pytest.mark.slow
def test_an_unlogged_arm_is_brought_back_from_its_mirror_pose(hard_cases, tmp_path):
    """Wheel speeds and struts only: from the preset, the first states-only fit lets the
    unlogged arm (unstable at the servo's angle under its replayed torque) fall to the stable
    mirror pose, where the parameters then fit it (C_x -10%, K 0.4% off at 9 std). The fresh
    start of step 5 of identify/fit.py, at the fitted parameters, finds the arm again."""
    case = hard_cases.draw_case(12031)
    assert case["channels"] == "wheels and struts"
    _assert_recovered(hard_cases, case, tmp_path)


@pytest.mark.slow
def test_an_unlogged_arm_held_at_its_pose_while_the_parameters_first_move(hard_cases,
                                                                         tmp_path):
    """Wheel speeds and struts only, noise stated: free from the first stage, the unlogged
    arm swung to absorb what the preset left unexplained and the fit settled around it (K_F
    and K_R 0.3% low at 6 std, mu 0.3% high, `adequate: false`). Held at the servo's pose
    through the states-only fit and the continuation, it is released to the truth's basin."""
    case = hard_cases.draw_case(19027)
    assert case["channels"] == "wheels and struts" and case["metadata"]
    _assert_recovered(hard_cases, case, tmp_path)


@pytest.mark.slow
def test_a_wheels_and_struts_log_started_at_the_truth_stays_there(hard_cases, tmp_path):
    """Wheel speeds and struts only, both wheels spinning out from 3 s: the X guessed from
    the slower wheel runs 2.4 m ahead in every later segment. Started at the true parameters,
    the fit left them to absorb those segments (C_x 4900% off, residuals 6-10x the noise)
    until a segment the guesses leave far off is carried on from the one before it at the
    start values. The cost at the truth is the noise level."""
    case = hard_cases.draw_case(20020)
    assert case["channels"] == "wheels and struts" and case["metadata"]
    path, terrain = hard_cases.make_log(case, str(tmp_path))
    out = tmp_path / "fit.json"
    init = ",".join(f"{k}={v!r}" for k, v in case["truth"].items())
    assert main(["identify", path, "--terrain", terrain, "--init", init, "--json", str(out),
                 "--no-plots", "--quiet"]) == 0
    fit = json.loads(out.read_text())
    z = {k: np.log(p["value"] / case["truth"][k]) / (p["std"] / p["value"])
         for k, p in fit["parameters"].items()}
    print("\nerrors in std", {k: f"{v:+.2f}" for k, v in z.items()}, fit["warnings"])
    assert all(p["identifiable"] for p in fit["parameters"].values())
    assert max(abs(v) for v in z.values()) < 3.5, z
    assert all(0.9 < r < 1.1 for r in fit["level_ratio"].values()), fit["level_ratio"]
    assert fit["adequate"] and fit["converged"], fit["warnings"]
