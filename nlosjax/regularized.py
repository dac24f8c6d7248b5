"""Regularised reconstruction methods (paper P3) for :func:`nlosjax.reconstruct`.

* ``gram-fista`` / ``gram-admm``: one backprojection, then the Wiener problem with priors
  (:mod:`nlosjax.wiener_priors`), from the Wiener solution — every iteration costs one FFT
  pair, never a backprojection;
* ``full-fista``: the same priors on the full operator, ``min ½‖i − Aρ‖² + Γ(ρ)`` (the slow
  reference: a forward model and a backprojection per iteration);
* ``full-poisson``: the photon-count data term ``Σ (Aρ + dark) − i·log(Aρ + dark)`` with dark
  counts, non-negativity and an optional L1 term, by EM (:class:`~nlosjax.solvers.MLEM`).

``full-fista``'s prior weights are for the problem normalised so that ``max |b| = 1`` and
``‖G‖ = 1`` (``b`` the right-hand side, ``G`` the operator); ``gram-fista`` / ``gram-admm``'s
are relative to the unit Tikhonov term at the Wiener solution's peak. Either way the same
``l1=0.01`` means the same thing on any capture; ``info["objective"]`` is in those units.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .deconv import (
    FullOptions,
    GramOptions,
    _check_positive,
    check_wiener_options,
    gram_stages,
    wiener_lambda,
)
from .geometry import Scan, TimeAxis, VolumeGrid
from .gram import GramOperator
from .operators import SINGLE_DEVICE, Operators
from .options import MethodOptions
from .priors import make_prior
from .reconstruction import register_method
from .solvers import ADMM, FISTA, MLEM, LeastSquares, implicit_solve, power_iteration, solve
from .typed import ExtendedFloat, PositiveInt
from .wiener_priors import WienerPriorProblem

__all__ = ["FullOperator", "PoissonProblem", "normalised_problem", "solve_regularised",
           "solve_prior_problem", "prior_solver"]


class FullOperator(eqx.Module):
    """The full operator ``A`` (falloff on) as an object with ``__call__`` and ``adjoint``."""

    scan: Scan
    time: TimeAxis
    grid: VolumeGrid
    interp: str = eqx.field(static=True, default="linear")
    pair_chunk: int | None = eqx.field(static=True, default=None)
    # the implementations (pair-sharded ones for data sharded over pairs), chosen above the core
    operators: Operators = eqx.field(static=True, default=SINGLE_DEVICE)

    def __call__(self, x):
        return self.operators.forward(self.scan, self.time, self.grid, x, falloff=True,
                                      interp=self.interp, pair_chunk=self.pair_chunk)

    def adjoint(self, y):
        return self.operators.backproject_data(self.scan, self.time, y, self.grid, falloff=True,
                                               interp=self.interp, pair_chunk=self.pair_chunk)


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
        scaled = op.scaled(1.0 / gamma)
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


def prior_solver(method: str, opts) -> tuple:
    """``(prior, solver)`` of ``gram-fista`` / ``gram-admm`` from their options (a mapping
    with the methods' keywords): the one place both the eager run and the plan build them."""
    if method == "gram-fista":
        stepsize = opts["stepsize"]
        if stepsize not in ("power", "backtracking") and not (
                isinstance(stepsize, int | float) and stepsize > 0):
            raise ValueError(f"stepsize: expected 'power', 'backtracking' or a positive number, "
                             f"got {stepsize!r}")
        solver = FISTA(rtol=_check_positive("rtol", opts["rtol"]),
                       max_steps=int(opts["max_steps"]), stepsize=stepsize)
        tv_iterations = opts["tv_iterations"]
    elif method == "gram-admm":
        accelerate, relax = admm_acceleration(opts)
        solver = ADMM(rtol=_check_positive("rtol", opts["rtol"]),
                      max_steps=int(opts["max_steps"]), mu=_check_positive("mu", opts["mu"]),
                      adapt=bool(opts["adapt"]), relax=relax, accelerate=accelerate)
        tv_iterations = 1  # ADMM's TV step is exact in its own splitting
    else:
        raise ValueError(f"method: expected 'gram-fista' or 'gram-admm', got {method!r}")
    if opts["warm_start"] not in (None, "wiener"):
        raise ValueError(f"warm_start: expected None or 'wiener', got {opts['warm_start']!r}")
    check_wiener_options(opts["boundary"], opts["taper"])
    prior = _prior(opts["nonneg"], opts["l1"], opts["tv"], opts["tv_isotropic"], tv_iterations)
    return prior, solver


def solve_prior_problem(G: GramOperator, b, lam, prior, solver, *, boundary="edge", taper=0.5,
                        warm_start="wiener"):
    """``(ρ, solution)``: ``gram-fista`` / ``gram-admm``'s solve of the Wiener problem with
    priors (:class:`~nlosjax.wiener_priors.WienerPriorProblem`), from its Wiener solution
    (``warm_start="wiener"``) or from zero (``None``). Pure: the eager run and the plan's
    apply both call it."""
    def make(theta):  # every traced value an argument: the implicit derivative closes over none
        gram, rhs, lam_ = theta
        return WienerPriorProblem.from_gram(gram, rhs, lam_, prior, boundary=boundary,
                                            taper=taper)

    theta = (G, b, jnp.asarray(lam, G.kernel_hat.real.dtype))
    problem = make(theta)
    x0 = problem.wiener() if warm_start == "wiener" else None
    # differentiable through the solution (implicit, not through the iterations)
    u, sol = implicit_solve(solver, make, theta, x0, return_solution=True)
    return problem.albedo(u), sol


_solve_prior_problem = jax.jit(solve_prior_problem,
                               static_argnames=("boundary", "taper", "warm_start"))


#: The factor on GCV's λ in the priors' rules (``snr="auto"`` and ``"gcv"``): 1, gram-wiener's
#: own λ. Measured (``benchmarks/bench_priors.py``, 2 cores): the supervised optimum of a λ
#: sweep of gram-admm sat at 1–300× GCV's λ on 8 noisy simulations (S and bunny, confocal 24²
#: and 5-D 6²×6², 10⁴ and 10⁶ photons), at ≤ 1× on a 16² confocal S at 10⁶ photons and below 1×
#: on the demo scene: no fixed factor is within 3× of the optimum on all of them. ``"auto"``
#: raises λ where the photon noise asks for it (3–6× at 10⁴ photons, :func:`auto_lambda`).
GCV_SCALE = 1.0


def admm_acceleration(opts) -> tuple[bool, float]:
    """gram-admm's ``(accelerate, relax)`` from its options: ``"auto"`` (the defaults) gives
    fast ADMM's momentum without TV and over-relaxation by 1.8 with it (measured in the
    method's docstring: with TV the momentum did not cut the steps and stopped farther from
    the solution)."""
    accelerate, relax = opts["accelerate"], opts["relax"]
    if isinstance(accelerate, str):
        if accelerate != "auto":
            raise ValueError(f"accelerate: expected True, False or 'auto', got {accelerate!r}")
        accelerate = float(opts["tv"]) == 0.0
    elif not isinstance(accelerate, bool | np.bool_):
        raise ValueError(f"accelerate: expected True, False or 'auto', got {accelerate!r}")
    if isinstance(relax, str):
        if relax != "auto":
            raise ValueError(f"relax: expected a number in (0, 2) or 'auto', got {relax!r}")
        relax = 1.0 if accelerate else 1.8
    relax = _check_positive("relax", relax)
    if relax >= 2:
        raise ValueError(f"relax: expected an over-relaxation in (0, 2), got {relax}")
    return bool(accelerate), relax


def is_auto(snr) -> bool:
    """Whether ``snr`` asks for the priors' own rule (``"auto"``, the default)."""
    return isinstance(snr, str) and snr == "auto"


def check_snr(snr):
    """``snr`` of gram-fista / gram-admm: ``"auto"``, ``"gcv"`` or a positive number."""
    if isinstance(snr, str) and snr not in ("auto", "gcv"):
        raise ValueError(f"snr: expected 'auto', 'gcv' or a positive number, got {snr!r}")
    if not isinstance(snr, str):
        _check_positive("snr", snr)
    return snr


def lambda_factor(opts) -> float:
    """The factor on GCV's λ: ``gcv_scale`` with ``snr="gcv"`` or ``"auto"``, else 1
    (``λ = 1/snr`` exactly)."""
    if not (isinstance(opts["snr"], str) and opts["snr"] in ("gcv", "auto")):
        return 1.0
    return _check_positive("gcv_scale", opts["gcv_scale"])


#: What ``info["lambda_rule"]`` says of ``snr="auto"``.
AUTO_RULE = ("auto: the larger of gcv_scale × GCV's lambda (the Gram model's misfit) and the "
             "lambda that minimises the Wiener solution's estimated error under the capture's "
             "photon noise (nlosjax.gcv.noise_risk: one more backprojection, of ±sqrt(counts)); "
             "GCV's alone where the data are not photon counts (integers >= 0)")


def auto_lambda_info(lam, lam_gcv, lam_noise, counts) -> dict:
    """``info`` entries of ``snr="auto"``'s choice (host values)."""
    lam, lam_gcv, lam_noise, counts = float(lam), float(lam_gcv), float(lam_noise), bool(counts)
    if not counts:
        by = "gcv (the data are not photon counts)"
    else:
        by = "the photon noise" if lam_noise > lam_gcv else "gcv"
    return {"lambda_gcv": lam_gcv, "lambda_noise": lam_noise if counts else None,
            "lambda_set_by": by}


def auto_lambda(G: GramOperator, b, noise, data, *, boundary, taper, gcv_scale):
    """``(λ, λ_gcv, λ_noise, counts)`` of ``snr="auto"`` (pure, not differentiated: λ is
    piecewise constant in the data): :func:`nlosjax.gcv.choose_prior_lambda` where ``data``
    are photon counts (integers ≥ 0, decided inside the program, so a plan serves both
    kinds of capture), GCV's λ times ``gcv_scale`` elsewhere. ``noise``: the
    backprojection of :func:`nlosjax.gcv.poisson_noise_probe` of ``data``."""
    from .gcv import choose_prior_lambda, is_count_data

    b, noise, data = (jax.lax.stop_gradient(v) for v in (b, noise, data))
    lam, lam_gcv, lam_noise = choose_prior_lambda(G, b, noise, boundary=boundary, taper=taper,
                                                  gcv_scale=gcv_scale)
    counts = is_count_data(data)
    return jax.lax.stop_gradient(jnp.where(counts, lam, lam_gcv)), lam_gcv, lam_noise, counts


def weights_of(opts) -> dict:
    """What ``info["weights"]`` says of the priors' weights (``opts``: the method's options)."""
    return {"nonneg": bool(opts["nonneg"]), "l1": float(opts["l1"]), "tv": float(opts["tv"]),
            "gcv_scale": lambda_factor(opts),
            "why": "the Tikhonov weight lambda by snr's rule (info['lambda_rule']): 'auto', "
                   "the larger of gcv_scale x GCV's lambda and the photon noise's, 'gcv' "
                   "(gram-wiener's rule) or 1/snr; l1 and tv as given, relative to the unit "
                   "Tikhonov term at the Wiener solution's peak (nlosjax.wiener_priors)"}


def _gram_regularised(method, meas, grid, opts, timer, operators):
    from .gcv import poisson_noise_probe

    prior, solver = prior_solver(method, opts)
    b, path, k = gram_stages(meas, grid, opts, timer, operators)
    G = k.operator(grid, dtype=b.dtype)
    b = b.astype(G.kernel_hat.real.dtype)
    snr = check_snr(opts["snr"])
    extra = {}
    if is_auto(snr):
        data = jnp.asarray(meas.data)
        noise = timer("noise_backprojection", operators.backproject,
                      meas.with_data(poisson_noise_probe(data.astype(b.dtype))), grid,
                      falloff=opts.falloff, interp=opts.interp, pair_chunk=opts.pair_chunk)
        lam, *parts = timer("lambda", auto_lambda, G, b, noise.astype(b.dtype), data,
                            boundary=opts["boundary"], taper=float(opts["taper"]),
                            gcv_scale=lambda_factor(opts))
        extra = auto_lambda_info(lam, *parts)
        rule = AUTO_RULE
    else:
        lam = wiener_lambda(G, b, snr, timer) * lambda_factor(opts)
        rule = "gcv on the backprojection" if isinstance(snr, str) else "1/snr"
        if lambda_factor(opts) != 1.0:
            rule = f"{lambda_factor(opts):g} × {rule}"
    x, sol = timer("deconvolution", _solve_prior_problem, G, b, lam, prior, solver,
                   boundary=opts["boundary"], taper=float(opts["taper"]),
                   warm_start=opts["warm_start"])
    info = _sol_info(sol)
    info["time_per_iteration_s"] = timer.times["time_deconvolution_s"] / max(info["iterations"], 1)
    return x, {"options": opts, "backprojection": path, "kernel": k.method,
               "lambda": float(lam), "lambda_rule": rule, **extra, "weights": weights_of(opts),
               **info}


_PRIOR_DOC = """

    Solves the Wiener problem with priors (:mod:`nlosjax.wiener_priors`)::

        min 1/(2λ)‖C′u − b′‖² + ½‖u‖² + ι(u ≥ 0) + l1·‖u‖₁ + tv·TV(u)

    on the padded grid, ``u`` the albedo times the Gram's depth weight (the priors act on it
    inside the volume; the pad is free).

    ``λ`` (``snr="auto"``, the default) is the larger of ``gcv_scale`` (default 1,
    :data:`GCV_SCALE`) times GCV's λ on the backprojection and the λ that minimises the
    Wiener solution's estimated error under the capture's photon noise
    (:func:`nlosjax.gcv.noise_risk`; GCV's alone where the data are not counts); ``"gcv"``
    takes GCV's alone, a number ``λ = 1/snr``; ``l1`` and ``tv`` are
    relative to the unit Tikhonov term at the Wiener solution's peak, so one weight means one
    thing in FISTA and ADMM and on any capture. Without priors (or where they are inactive)
    the solution is the Wiener solution at that λ; from there (``warm_start="wiener"``) the
    solver only removes what the data do not support. ``info`` reports ``lambda``, its rule,
    the weights, ``iterations``, ``converged`` and the objective history.
"""


@dataclasses.dataclass(frozen=True, eq=False)
class PriorTerms(MethodOptions):
    """The priors' options (:func:`nlosjax.priors.make_prior`): ``nonneg``, the weights
    ``l1`` and ``tv``, ``tv_isotropic`` and FISTA's TV iterations ``tv_iterations``."""

    nonneg: bool = True
    l1: float = 0.0
    tv: float = 0.0
    tv_isotropic: bool = True
    tv_iterations: PositiveInt = 30


@dataclasses.dataclass(frozen=True, eq=False)
class PriorOptions(GramOptions, PriorTerms):
    """Options gram-fista and gram-admm share: :class:`~nlosjax.deconv.GramOptions`, the
    priors (:class:`PriorTerms`; ``l1``, ``tv`` relative to the unit Tikhonov term at the
    Wiener solution's peak), the Tikhonov weight's rule (``snr``, ``gcv_scale``), the start
    (``warm_start``), the boundary (``boundary``, ``taper``) and the stopping rule (``rtol``,
    ``max_steps``)."""

    warm_start: Literal["wiener"] | None = "wiener"
    snr: ExtendedFloat | Literal["auto", "gcv"] = "auto"
    gcv_scale: float = GCV_SCALE
    boundary: Literal["edge", "reflect", "zero"] = "edge"
    taper: float = 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class FISTAOptions(PriorOptions):
    """Options of ``gram-fista``: :class:`PriorOptions` and FISTA's ``rtol``, ``max_steps``,
    ``stepsize`` (``"power"``, ``"backtracking"`` or a positive number)."""

    rtol: float = 1e-4
    max_steps: PositiveInt = 200
    stepsize: float | Literal["power", "backtracking"] = "power"


@dataclasses.dataclass(frozen=True, eq=False)
class ADMMOptions(PriorOptions):
    """Options of ``gram-admm``: :class:`PriorOptions` and ADMM's ``rtol``, ``max_steps``,
    ``mu`` (the penalty relative to the unit Tikhonov term), ``adapt`` (residual balancing),
    ``accelerate`` (fast ADMM with restart) and ``relax`` (over-relaxation in (0, 2), with
    ``accelerate=False`` only); ``"auto"`` (:func:`admm_acceleration`): the momentum without
    TV, over-relaxation by 1.8 with it."""

    rtol: float = 1e-3
    max_steps: PositiveInt = 300
    mu: float = 100.0
    adapt: bool = False
    accelerate: bool | Literal["auto"] = "auto"
    relax: float | Literal["auto"] = "auto"


@register_method("gram-fista", FISTAOptions)
def _gram_fista(meas, grid, opts: FISTAOptions, *, timer, operators=SINGLE_DEVICE):
    """Regularised Gram deconvolution by FISTA (the priors' prox exact, TV by FGP).

    FISTA steps ``λ/(1 + λ)`` on this problem (its curvature spans the Tikhonov term and the
    data term over ``λ``), so in ``max_steps`` it corrects the Wiener solution along the
    data-dominated directions only; ``gram-admm`` solves the same problem exactly per step.
    """
    return _gram_regularised("gram-fista", meas, grid, opts, timer, operators)


@register_method("gram-admm", ADMMOptions)
def _gram_admm(meas, grid, opts: ADMMOptions, *, timer, operators=SINGLE_DEVICE):
    """Regularised Gram deconvolution by ADMM: the u-update exact in the Fourier domain (one
    FFT pair per step, pruned to one volume-sized FFT each way: the pad's splits are kept as
    a spectrum, the priors' on the volume; TV with momentum keeps the padded grid), the
    separable priors' and TV's updates exact in their splits.

    ``mu``: the penalty relative to the unit Tikhonov term; ``accelerate``: fast ADMM with
    restart (Goldstein et al. 2014; :func:`nlosjax.wiener_priors.admm_step`); ``relax``:
    over-relaxation (Boyd et al. §3.4.3, with ``accelerate=False``); ``adapt``: residual
    balancing (§3.4.1).

    Why the defaults (``mu=100, rtol=1e-3``; ``"auto"``: momentum without TV, ``relax=1.8`` with
    it), measured on 2 cores with non-negativity, each against its solution at rtol 1e-6
    (114–243 steps): data_s_u on 32×32×48, the toy on 52³ and the demo scene took 59, 64 and 52
    steps and stopped 1.0, 3.2 and 2.2 % from it; plain ADMM over-relaxed by 1.8 (the previous
    default) took 63, 98 and 60 steps to 3.1, 4.0 and 3.7 %. On data_s_u's derived 128³ grid
    (FFT 384×384×256) the accelerated run converged in 133 steps (130 s), the over-relaxed one
    did not in 300 (252 s); these times predate the spectral form of the step
    (:func:`nlosjax.wiener_priors.admm_init`), which runs the same steps in 0.70–0.78 of the
    time without TV (data_s_u at 128³, the toy at 105³, the demo) and 0.26–0.35 with ``tv=0.1``
    (data_s_u at 64³, the toy at 52³, the demo, simulations). ``mu=50`` with ``rtol=2e-3`` did
    better on the three small cases (43, 62, 40 steps, 0.9–2.3 %) but took 247 steps on the 128³
    grid. Over-relaxation on top of the momentum helped less (relax 1.5: 37 and 81 steps to rtol
    1e-3 on the small data_s_u and the toy at ``mu=50``, against 47 and 66 with relax 1). With
    ``tv=0.1`` the momentum did not help: on the small data_s_u 85 steps either way, stopping
    9.6 % from the converged volume against 7.7 % over-relaxed; on the demo 74 steps to 8.3 %
    against 70 to 7.2 %.
    """
    return _gram_regularised("gram-admm", meas, grid, opts, timer, operators)


_gram_fista.__doc__ += _PRIOR_DOC
_gram_admm.__doc__ += _PRIOR_DOC


@dataclasses.dataclass(frozen=True, eq=False)
class FullFISTAOptions(FullOptions, PriorTerms):
    """Options of ``full-fista`` (the priors on A): :class:`~nlosjax.deconv.FullOptions` and
    the priors (:class:`PriorTerms`; ``l1`` and ``tv`` for the normalised problem)."""


@register_method("full-fista", FullFISTAOptions)
def _full_fista(meas, grid, opts: FullFISTAOptions, *, timer, operators=SINGLE_DEVICE):
    """The same priors on the full operator A (a forward model and a backprojection per step)."""
    prior = _prior(opts.nonneg, opts.l1, opts.tv, opts.tv_isotropic, opts.tv_iterations)
    A = FullOperator(meas.scan, meas.time, grid, opts.interp, opts.pair_chunk, operators)
    solver = FISTA(rtol=_check_positive("rtol", opts.rtol), max_steps=opts.max_steps)
    x, sol = timer("solve", _solve_regularised, A, meas.data, prior, solver)
    return x, {"options": opts, **_sol_info(sol)}


@jax.jit
def _poisson_run(A, data, dark, prior, solver):
    # start from a flat volume whose expected total counts match the data
    ones = jnp.ones(A.grid.shape, data.dtype)
    s = (jnp.sum(data) - jnp.sum(dark * jnp.ones_like(data))) / jnp.maximum(
        jnp.sum(A(ones)), 1e-30)
    sol = solve(solver, PoissonProblem(A, data, dark, prior), ones * jnp.maximum(s, 1e-30))
    return sol.value, sol


@dataclasses.dataclass(frozen=True, eq=False)
class PoissonOptions(FullOptions):
    """Options of ``full-poisson``: :class:`~nlosjax.deconv.FullOptions` (MLEM's ``rtol`` and
    ``max_steps``), ``dark`` (expected dark counts per bin: a number, an ``(n_pairs, n_bins)``
    array, or ``None``) and ``l1`` (counts)."""

    dark: Any = None
    l1: float = 0.0


@register_method("full-poisson", PoissonOptions)
def _full_poisson(meas, grid, opts: PoissonOptions, *, timer, operators=SINGLE_DEVICE):
    """Poisson likelihood with dark counts on the full operator, x ≥ 0, by EM (MLEM).

    ``dark``: expected dark + background counts per bin (scalar or (n_pairs, n_bins)); default
    ``1e-3`` of the mean count (at least 1e-6), a floor that keeps the likelihood finite.
    ``l1`` (absolute, in counts) adds a sparsity term by one-step-late EM.
    """
    data, dark, l1 = meas.data, opts.dark, opts.l1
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
    A = FullOperator(meas.scan, meas.time, grid, opts.interp, opts.pair_chunk, operators)
    solver = MLEM(rtol=_check_positive("rtol", opts.rtol), max_steps=opts.max_steps)

    x, sol = timer("solve", _poisson_run, A, data, dark, prior, solver)
    # the dark counts it ran with (the default resolved; an array by its mean)
    return x, {"options": opts.replace(dark=float(jnp.mean(dark))), **_sol_info(sol)}
