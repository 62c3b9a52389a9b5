"""The finite-difference baseline of the benchmark: the fit of `identify.fit.fit_logs`
solved by `scipy.optimize.least_squares` (method 'trf', jac='2-point') instead of
Levenberg-Marquardt on the autodiff Jacobian.

Same problem, by construction: `fit_logs` itself runs (same segments, chain cuts, noise
weights, train / validation split, unknowns = log-parameters and segment initial states,
continuation on the continuity weight, noise second pass when the log states no noise, the
states-only validation refit and the Gauss-Newton uncertainty), with only its solver
replaced (`fit_logs(..., solver=...)`). The replacement evaluates the residual vector through
the same compiled JAX forward model (`Problem.residual`: residuals only, no autodiff) and lets
SciPy difference it:

- `jac="dense"`: one residual evaluation per free unknown per Jacobian (what a user gets by
  default);
- `jac="sparse"`: `jac_sparsity` with the block structure of multiple shooting (every
  parameter touches every row, a segment's state only its own samples and its two
  continuity links), so SciPy groups structurally orthogonal columns (Curtis-Powell-Reid)
  and needs about P + 2 * (state size) evaluations per Jacobian (the fair baseline).

Both use x_scale='jac' (the analogue of the Marquardt diagonal scaling of our solver) and
our solver's tolerances (ftol 1e-6 on the relative cost change, xtol 1e-9).

Known behaviour (measured, see tests/test_identify_baseline.py): on a 3 s synthetic log the
sparse variant stops (ftol, or xtol with SciPy's default tolerances; also with tighter lsmr
tolerances or x_scale=1) at a cost well above the optimum our solver reaches (2631 and 2362
against 2329.58), with the parameters several standard deviations away; the optimum itself
is the same (our optimum is stationary for the finite-difference problem).

Jacobian accuracy (measured at that optimum): the autodiff Jacobian of `Problem` disagrees
with finite differences of the same residual by 13% (relative column norm) in the C_x column,
and by 1.1% in one state column (the pitch of the first segment). Both are steady over steps
of 1.5e-8 to 1e-4, so the differences are right and the autodiff tangent is not. Other
columns agree to 1e-5 to 1e-3. This probably explains why our LM needs many iterations.
It may also be why it stops above the dense baseline's cost on the 6 s benchmark slice. The continuation
stages keep their iteration budgets (max_nfev = the stage's max_iter); the final stage runs
until SciPy's own tests stop it (max_nfev=None, SciPy's default 100 n), so the baseline is
not cut short of the optimum. `max_seconds` bounds a whole fit: past it the fit stops and
returns its partial state (the last accepted iterate), marked `finished=False`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from identify import fit as fit_mod
from identify.solvers import SolveResult

# Our solver's stopping tests (identify.solvers.levenberg_marquardt); gtol is SciPy's default.
# SciPy's defaults (ftol = xtol = 1e-8) do not change the outcome on the 3 s test log: trf
# with the sparse (lsmr) subproblem solver stops on xtol instead, at the same point.
FTOL, XTOL, GTOL = 1e-6, 1e-9, 1e-8


@dataclasses.dataclass
class BaselineResult:
    """A fit by the SciPy baseline: the same kind of numbers as `FitResult` (which is
    `fit`, None when the fit did not finish), plus evaluation counts."""

    jac: str  # "dense" or "sparse"
    names: tuple[str, ...]
    values: np.ndarray  # fitted parameters (at the partial state when not finished)
    x: np.ndarray  # all unknowns
    iterations: int  # accepted trust-region steps, all stages (SciPy's nit)
    njev: int  # finite-difference Jacobians
    nfev: int  # residual evaluations for the steps (SciPy's nfev)
    n_residual_evals: int  # every residual evaluation, finite differences included
    seconds: float  # wall time of the fit
    finished: bool
    message: str
    fit: object | None  # the FitResult when finished
    stage_log: list  # (stage, continuity weight, nit, nfev, njev, cost, status)


class _Deadline(Exception):
    pass


class _Stopped(Exception):
    def __init__(self, x):
        super().__init__("time limit")
        self.x = x


def _problem_of(fn, depth: int = 3):
    """The `Problem` behind one of fit_logs' residual-and-Jacobian functions, found through
    the closures (the Huber wrapper closes over the plain function)."""
    for cell in getattr(fn, "__closure__", None) or ():
        try:
            obj = cell.cell_contents
        except ValueError:
            continue
        if hasattr(obj, "residual") and hasattr(obj, "residual_and_jacobian") and hasattr(obj, "P"):
            return obj
        if callable(obj) and depth > 0:
            try:
                return _problem_of(obj, depth - 1)
            except RuntimeError:
                continue
    raise RuntimeError("bench.identify_baseline: cannot find the Problem behind fit_logs' "
                       "residual function (fit.py changed?)")


def jacobian_sparsity(problem, rows, free):
    """Structural non-zeros of d r[rows] / d x[free] for a multiple-shooting `Problem`:
    parameters touch every row; the state of segment j touches its own data rows and the
    continuity links that start (its end state) or end (its start state) at j."""
    from scipy.sparse import lil_matrix

    P, S = problem.P, problem.S
    n_data = problem.data_rows()
    rows_per_seg = n_data // S
    nx = np.asarray(problem.seg.state_guess).reshape(S, -1).shape[1]
    n_cont = len(problem.valid_next) * nx
    full = lil_matrix((n_data + n_cont, P + nx * S), dtype=bool)
    full[:, :P] = True
    for j in range(S):
        full[j * rows_per_seg:(j + 1) * rows_per_seg, P + nx * j:P + nx * (j + 1)] = True
    for k, (j, nxt) in enumerate(zip(problem.valid_next, problem.next_index)):
        r = slice(n_data + nx * k, n_data + nx * (k + 1))
        full[r, P + nx * j:P + nx * (j + 1)] = True
        full[r, P + nx * nxt:P + nx * (nxt + 1)] = True
    return full.tocsr()[np.asarray(rows)][:, np.asarray(free)]


class _ScipySolver:
    """Stands in for `levenberg_marquardt` inside fit_logs (same call signature)."""

    def __init__(self, jac, deadline, progress, final_max_nfev, tols, extra):
        self.tols = tols
        self.extra = extra
        self.jac = jac
        self.deadline = deadline
        self.progress = progress
        self.final_max_nfev = final_max_nfev
        self.calls = 0
        self.problem = None
        self.nit = self.njev = self.nfev = self.evals = 0
        self.stage_log = []
        self.last_x = None
        self._stage_nit = 0

    def __call__(self, rj, residual, x0, free, rows=None, max_iter=50, progress=None, **_):
        from scipy.optimize import least_squares

        self.calls += 1
        problem = _problem_of(rj)
        self.problem = problem
        x_full = np.array(x0, dtype=float)
        free = np.asarray(free)
        rows = np.arange(len(residual(x_full))) if rows is None else np.asarray(rows)
        self.last_x = x_full.copy()  # the full unknown vector of the last solve
        if time.perf_counter() > self.deadline:
            raise _Stopped(self.last_x)

        def fun(z):
            if time.perf_counter() > self.deadline:
                raise _Deadline
            x = x_full.copy()
            x[free] = z
            self.evals += 1
            r = residual(x)[rows]  # fit_logs' own: Huber-weighted in its robust stages
            return np.where(np.isfinite(r), r, 1e10)  # a diverged trial point: a huge cost

        self._stage_nit = 0

        def callback(intermediate_result):
            self._stage_nit = int(intermediate_result.nit)
            x = x_full.copy()
            x[free] = intermediate_result.x
            self.last_x = x
            if self.progress is not None:
                self.progress(self.nit + int(intermediate_result.nit),
                              float(intermediate_result.cost))

        # The continuation stages (weight < 1) keep their budget; the final stage and the
        # validation refit run to SciPy's own convergence tests.
        final = problem.continuity_weight >= 1.0
        max_nfev = (self.final_max_nfev if final else int(max_iter))
        kw = dict(jac="2-point", method="trf", x_scale="jac", max_nfev=max_nfev,
                  callback=callback, **self.tols)
        kw.update(self.extra)
        if self.jac == "sparse":
            kw["jac_sparsity"] = jacobian_sparsity(problem, rows, free)
        try:
            out = least_squares(fun, x_full[free], **kw)
        except _Deadline:
            raise _Stopped(self.last_x) from None
        x = x_full.copy()
        x[free] = out.x
        self.last_x = x
        nit = self._stage_nit
        self.nit += nit
        self.njev += int(out.njev or 0)
        self.nfev += int(out.nfev)
        J = out.jac.toarray() if hasattr(out.jac, "toarray") else np.asarray(out.jac)
        self.stage_log.append((self.calls, float(problem.continuity_weight),
                               nit, int(out.nfev),
                               int(out.njev or 0), float(out.cost), int(out.status)))
        return SolveResult(x=x, cost=float(out.cost), iterations=nit,
                           converged=bool(out.status > 0), message=str(out.message),
                           history=[(self.calls, float(out.cost), 0.0)],
                           jacobian=J, residual=np.asarray(out.fun))


def fit_logs_scipy(logs, jac: str = "sparse", max_seconds: float | None = None,
                   final_max_nfev: int | None = None, progress=None, ftol: float = FTOL,
                   xtol: float = XTOL, gtol: float = GTOL, least_squares_options=None,
                   **fit_kwargs
                   ) -> BaselineResult:
    """`fit_logs(logs, **fit_kwargs)` with every Levenberg-Marquardt solve replaced by
    `scipy.optimize.least_squares(method='trf', jac='2-point')`, dense or with
    `jac_sparsity`. `fit_kwargs` are those of fit_logs (method must be 'lm', the default)."""
    if jac not in ("dense", "sparse"):
        raise ValueError(f"jac must be 'dense' or 'sparse', not {jac!r}")
    if fit_kwargs.get("method", "lm") != "lm":
        raise ValueError("the baseline replaces the 'lm' solver")
    t0 = time.perf_counter()
    deadline = t0 + max_seconds if max_seconds is not None else float("inf")
    solver = _ScipySolver(jac, deadline, progress, final_max_nfev,
                          dict(ftol=ftol, xtol=xtol, gtol=gtol), dict(least_squares_options or {}))
    fit_kwargs.pop("progress", None)
    result, finished, message = None, True, "finished"
    try:
        result = fit_mod.fit_logs(logs, progress=None, solver=solver, **fit_kwargs)
    except _Stopped as stop:
        finished = False
        message = f"did not finish in {max_seconds:g} s"
        x = stop.x
    seconds = time.perf_counter() - t0
    if solver.calls == 0:
        raise RuntimeError("bench.identify_baseline: fit_logs never called the replaced solver "
                           "(fit.py changed?): the result would not be a SciPy fit")
    problem = solver.problem
    if finished:
        x = result.x
        values = np.asarray(result.values)
        names = tuple(result.names)
    else:
        values = problem.values(x[:problem.P])
        names = tuple(problem.names)
    return BaselineResult(jac=jac, names=names, values=values, x=x, iterations=solver.nit,
                          njev=solver.njev, nfev=solver.nfev, n_residual_evals=solver.evals,
                          seconds=seconds, finished=finished, message=message, fit=result,
                          stage_log=solver.stage_log)


# -- the default fit, as `rover-jax identify` runs it with no arguments ------------------------

def default_fit_kwargs() -> dict:
    """fit_logs keyword arguments of `rover-jax identify` with no options."""
    from identify.fit import COMMAND_DEFAULTS
    from rover_jax.planar import PLANAR

    return dict(COMMAND_DEFAULTS, fit=PLANAR.identification.default_fit, overrides={}, init={})


def example_log(seconds: float | None = None):
    """The example log shipped with the package, optionally only its first `seconds`."""
    from rover_jax.logs import Log, example_log_path, read_log

    log = read_log(example_log_path())
    if seconds is None:
        return log
    keep = log.t <= log.t[0] + seconds + 1e-9
    return Log(columns={k: v[keep] for k, v in log.columns.items()}, meta=log.meta,
               path=f"{log.path}[:{seconds:g}s]")


def bench_identify() -> float:
    """Wall time [s] of the default fit of the example log (`rover-jax identify` with no
    argument), compilation included; `rover-jax bench` reports it as identify_s."""
    logs = [example_log()]
    kwargs = default_fit_kwargs()
    t0 = time.perf_counter()
    fit_mod.fit_logs(logs, **kwargs)
    return time.perf_counter() - t0
