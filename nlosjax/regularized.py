"""Regularised reconstruction methods (paper P3) for :func:`nlosjax.reconstruct`.

* ``gram-fista`` / ``gram-admm``: one backprojection, then ``min ½‖ρ_bp − Gρ‖² + Γ(ρ)`` with
  the Gram convolution — every iteration costs FFTs, never a backprojection;
* ``full-fista``: the same priors on the full operator, ``min ½‖i − Aρ‖² + Γ(ρ)`` (the slow
  reference: a forward model and a backprojection per iteration);
* ``full-poisson``: the photon-count data term ``Σ (Aρ + dark) − i·log(Aρ + dark)`` with dark
  counts, non-negativity and an optional L1 term, by EM (:class:`~nlosjax.solvers.MLEM`).

Prior weights are for the problem normalised so that ``max |b| = 1`` and ``‖G‖ = 1`` (``b``
the right-hand side, ``G`` the operator), so the same ``l1=0.01`` means the same thing on any
capture; ``info["objective"]`` is in those units too.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .deconv import (
    _check_positive,
    full_operators,
    gram_backprojection,
    gram_kernel,
    pair_mesh,
    wiener,
    wiener_lambda,
)
from .geometry import Scan, TimeAxis, VolumeGrid
from .gram import GramOperator
from .priors import make_prior
from .reconstruction import register_method
from .solvers import ADMM, FISTA, MLEM, LeastSquares, power_iteration, solve

__all__ = ["FullOperator", "PoissonProblem", "normalised_problem", "solve_regularised"]


class FullOperator(eqx.Module):
    """The full operator ``A`` (falloff on) as an object with ``__call__`` and ``adjoint``."""

    scan: Scan
    time: TimeAxis
    grid: VolumeGrid
    interp: str = eqx.field(static=True, default="linear")
    pair_chunk: int | None = eqx.field(static=True, default=None)
    mesh: object = eqx.field(static=True, default=None)  # pair-sharded on it when given
    pair_axis: str | None = eqx.field(static=True, default=None)

    def __call__(self, x):
        fwd, _, extra = full_operators(self.mesh, self.pair_axis)
        return fwd(self.scan, self.time, self.grid, x, falloff=True, interp=self.interp,
                   pair_chunk=self.pair_chunk, **extra)

    def adjoint(self, y):
        _, bp, extra = full_operators(self.mesh, self.pair_axis)
        return bp(self.scan, self.time, y, self.grid, falloff=True, interp=self.interp,
                  pair_chunk=self.pair_chunk, **extra)


class _Scaled(eqx.Module):
    op: eqx.Module
    s: jax.Array

    def __call__(self, x):
        return self.op(x) * self.s

    def adjoint(self, y):
        return self.op.adjoint(y) * self.s


class PoissonProblem(eqx.Module):
    """``Σ (A x + dark) − i·log(A x + dark) + Γ(x)`` (negative Poisson log-likelihood)."""

    op: eqx.Module
    b: jax.Array
    dark: jax.Array
    prior: object = None

    def data_term(self, x):
        m = self.op(x) + self.dark
        m = jnp.maximum(m, jnp.finfo(m.dtype).tiny)
        return jnp.sum(m - self.b * jnp.log(m))

    def gradient(self, x):
        return jax.grad(self.data_term)(x)

    def objective(self, x):
        v = self.data_term(x)
        return v if self.prior is None else v + self.prior.value(x)

    def prox(self, v, t):
        v = jnp.maximum(v, 0.0)  # the likelihood needs A x + dark > 0: keep x ≥ 0
        return v if self.prior is None else self.prior.prox(v, t)

    @property
    def x_shape(self):
        return jax.eval_shape(self.op.adjoint, self.b).shape


def normalised_problem(op, b, prior):
    """``(problem, unscale)``: the problem with ``max|b| = 1``, ``‖op‖ = 1``; ``unscale(x')``
    maps its solution back (``x = β x'/γ`` for ``b = β b'``, ``op = γ op'``)."""
    beta = jnp.max(jnp.abs(b))
    beta = jnp.where(beta > 0, beta, 1.0)
    gamma = jnp.sqrt(power_iteration(op, jax.eval_shape(op.adjoint, b).shape, b.dtype))
    gamma = jnp.where(gamma > 0, gamma, 1.0)
    if isinstance(op, GramOperator):  # ADMM needs the Gram operator itself: scale its kernel
        scaled = eqx.tree_at(lambda g: g.kernel_hat, op, op.kernel_hat / gamma)
    else:
        scaled = _Scaled(op, 1.0 / gamma)
    prob = LeastSquares(scaled, b / beta, prior)
    return prob, (lambda x: x * beta / gamma), (lambda x: x * gamma / beta)


def solve_regularised(op, b, prior, solver, x0=None):
    """Normalise, solve, unscale; returns ``(x, solution)``."""
    prob, unscale, scale = normalised_problem(op, b, prior)
    sol = solve(solver, prob, None if x0 is None else scale(x0))
    return unscale(sol.value), sol


# one compiled program per (operator, prior, solver) structure, reused across calls
_solve_regularised = jax.jit(solve_regularised)


def _prior(nonneg, l1, tv, tv_isotropic, tv_iterations):
    for name, v in (("l1", l1), ("tv", tv)):
        if float(v) < 0:
            raise ValueError(f"{name}: expected a non-negative weight, got {v}")
    return make_prior(nonneg=bool(nonneg), l1=float(l1), tv=float(tv),
                      tv_isotropic=bool(tv_isotropic), tv_iterations=int(tv_iterations))


def _sol_info(sol):
    hist = jnp.asarray(sol.objective)
    n = int(sol.iterations)
    return {"iterations": n, "converged": bool(sol.converged),
            "residual": float(sol.residual), "message": sol.message,
            "objective": [float(v) for v in hist[:n]]}


def _gram_setup(meas, grid, falloff, interp, kernel, kernel_options, pair_chunk, timer,
                fast_bp="auto"):
    bp, path = gram_backprojection(meas, grid, falloff=falloff, interp=interp,
                                   pair_chunk=pair_chunk, fast=fast_bp, timer=timer)
    k = timer("kernel", gram_kernel, meas, grid, kernel, falloff=falloff, interp=interp,
              kernel_options=kernel_options, pair_chunk=pair_chunk)
    G = k.operator(grid, dtype=bp.dtype)
    return bp.astype(G.kernel_hat.real.dtype), G, k, path


def _warm(G, b, warm_start, snr, timer):
    if warm_start is None:
        return None
    if warm_start != "wiener":
        raise ValueError(f"warm_start: expected None or 'wiener', got {warm_start!r}")
    return timer("warm_start", wiener, G, b, wiener_lambda(G, b, snr, timer))


def _gram_regularised(name, solver, meas, grid, falloff, interp, kernel, prior_opts, warm_start,
                      snr, kernel_options, pair_chunk, timer, extra, fast_bp):
    prior = _prior(*prior_opts)
    b, G, k, path = _gram_setup(meas, grid, falloff, interp, kernel, kernel_options, pair_chunk,
                                timer, fast_bp)
    x0 = _warm(G, b, warm_start, snr, timer)
    x, sol = timer("deconvolution", _solve_regularised, G, b, prior, solver, x0)
    info = _sol_info(sol)
    info["time_per_iteration_s"] = timer.times["time_deconvolution_s"] / max(info["iterations"], 1)
    nonneg, l1, tv, tv_isotropic, tv_iterations = prior_opts
    return x, {"options": dict(falloff=falloff, interp=interp, kernel=k.method, nonneg=nonneg,
                               l1=l1, tv=tv, tv_isotropic=tv_isotropic,
                               tv_iterations=tv_iterations, rtol=solver.rtol,
                               max_steps=solver.max_steps, warm_start=warm_start,
                               fast_bp=fast_bp, **extra),
               "backprojection": path, **info}


def prior_solver(method: str, opts) -> tuple:
    """``(prior, solver)`` of ``gram-fista`` / ``gram-admm`` from their options (a mapping
    with the methods' keywords): the one place both the eager run and the plan build them."""
    if method == "gram-fista":
        stepsize = opts["stepsize"]
        if stepsize not in ("power", "backtracking") and not isinstance(stepsize, int | float):
            raise ValueError(f"stepsize: expected 'power', 'backtracking' or a number, got "
                             f"{stepsize!r}")
        solver = FISTA(rtol=_check_positive("rtol", opts["rtol"]),
                       max_steps=int(opts["max_steps"]), stepsize=stepsize)
        tv_iterations = opts["tv_iterations"]
    elif method == "gram-admm":
        solver = ADMM(rtol=_check_positive("rtol", opts["rtol"]),
                      max_steps=int(opts["max_steps"]), mu=_check_positive("mu", opts["mu"]),
                      adapt=bool(opts["adapt"]))
        tv_iterations = 1  # ADMM's TV step is exact in its own splitting
    else:
        raise ValueError(f"method: expected 'gram-fista' or 'gram-admm', got {method!r}")
    prior = _prior(opts["nonneg"], opts["l1"], opts["tv"], opts["tv_isotropic"], tv_iterations)
    return prior, solver


@register_method("gram-fista")
def _gram_fista(meas, grid, *, falloff=False, interp="linear", kernel="sampled", nonneg=True,
                l1=0.0, tv=0.0, tv_isotropic=True, tv_iterations=30, rtol=1e-4, max_steps=200,
                stepsize="power", warm_start=None, snr="gcv", fast_bp="auto",
                kernel_options=None, pair_chunk=None, timer=None):
    """Regularised Gram deconvolution by FISTA (priors on the albedo exactly)."""
    _, solver = prior_solver("gram-fista", dict(
        stepsize=stepsize, rtol=rtol, max_steps=max_steps, tv_iterations=tv_iterations,
        nonneg=nonneg, l1=l1, tv=tv, tv_isotropic=tv_isotropic))
    return _gram_regularised("gram-fista", solver, meas, grid, falloff, interp, kernel,
                             (nonneg, l1, tv, tv_isotropic, tv_iterations), warm_start, snr,
                             kernel_options, pair_chunk, timer, {"stepsize": stepsize}, fast_bp)


@register_method("gram-admm")
def _gram_admm(meas, grid, *, falloff=False, interp="linear", kernel="sampled", nonneg=True,
               l1=0.0, tv=0.0, tv_isotropic=True, tv_iterations=30, rtol=1e-4, max_steps=1000,
               mu=0.05, adapt=True, warm_start=None, snr="gcv", fast_bp="auto",
               kernel_options=None, pair_chunk=None, timer=None):
    """Regularised Gram deconvolution by ADMM with the exact Fourier-domain x-update (priors
    act on the depth-weighted albedo ``u = d(z)ρ``; see :class:`nlosjax.solvers.ADMM`)."""
    _, solver = prior_solver("gram-admm", dict(
        rtol=rtol, max_steps=max_steps, mu=mu, adapt=adapt, nonneg=nonneg, l1=l1, tv=tv,
        tv_isotropic=tv_isotropic))
    return _gram_regularised("gram-admm", solver, meas, grid, falloff, interp, kernel,
                             (nonneg, l1, tv, tv_isotropic, 1), warm_start, snr,
                             kernel_options, pair_chunk, timer, {"mu": mu, "adapt": adapt},
                             fast_bp)


@register_method("full-fista")
def _full_fista(meas, grid, *, interp="linear", nonneg=True, l1=0.0, tv=0.0, tv_isotropic=True,
                tv_iterations=30, rtol=1e-4, max_steps=50, pair_chunk=None, timer=None):
    """The same priors on the full operator A (a forward model and a backprojection per step)."""
    prior = _prior(nonneg, l1, tv, tv_isotropic, tv_iterations)
    A = FullOperator(meas.scan, meas.time, grid, interp, pair_chunk, *pair_mesh(meas.data))
    solver = FISTA(rtol=_check_positive("rtol", rtol), max_steps=int(max_steps))
    x, sol = timer("solve", _solve_regularised, A, meas.data, prior, solver)
    return x, {"options": dict(falloff=True, interp=interp, nonneg=nonneg, l1=l1, tv=tv,
                               rtol=rtol, max_steps=int(max_steps)), **_sol_info(sol)}


@jax.jit
def _poisson_run(A, data, dark, prior, solver):
    # start from a flat volume whose expected total counts match the data
    ones = jnp.ones(A.grid.shape, data.dtype)
    s = (jnp.sum(data) - jnp.sum(dark * jnp.ones_like(data))) / jnp.maximum(
        jnp.sum(A(ones)), 1e-30)
    sol = solve(solver, PoissonProblem(A, data, dark, prior), ones * jnp.maximum(s, 1e-30))
    return sol.value, sol


@register_method("full-poisson")
def _full_poisson(meas, grid, *, interp="linear", dark=None, l1=0.0, rtol=1e-4, max_steps=50,
                  pair_chunk=None, timer=None):
    """Poisson likelihood with dark counts on the full operator, x ≥ 0, by EM (MLEM).

    ``dark``: expected dark + background counts per bin (scalar or (n_pairs, n_bins)); default
    ``1e-3`` of the mean count (at least 1e-6), a floor that keeps the likelihood finite.
    ``l1`` (absolute, in counts) adds a sparsity term by one-step-late EM.
    """
    data = meas.data
    if dark is None:
        dark = jnp.maximum(1e-3 * jnp.mean(data), 1e-6)
    dark = jnp.asarray(dark, data.dtype)
    if float(jnp.min(dark)) <= 0:
        raise ValueError("dark: expected positive dark counts per bin (the likelihood needs "
                         "a positive expected count)")
    if float(jnp.min(data)) < 0:
        raise ValueError("measurement.data: the Poisson data term needs counts >= 0")
    if float(l1) < 0:
        raise ValueError(f"l1: expected a non-negative weight, got {l1}")
    prior = make_prior(nonneg=True, l1=float(l1))
    A = FullOperator(meas.scan, meas.time, grid, interp, pair_chunk, *pair_mesh(meas.data))
    solver = MLEM(rtol=_check_positive("rtol", rtol), max_steps=int(max_steps))

    x, sol = timer("solve", _poisson_run, A, data, dark, prior, solver)
    return x, {"options": dict(falloff=True, interp=interp, dark=float(jnp.mean(dark)), l1=l1,
                               rtol=rtol, max_steps=int(max_steps)), **_sol_info(sol)}
