"""Regularised least squares ``min_x ½‖b − G x‖² + Γ(x)`` (paper P3): FISTA and ADMM.

The interface follows optimistix: a solver is an immutable module with ``init`` / ``step`` /
``terminate``; :func:`solve` drives it with ``lax.while_loop`` (or a fixed-length
``lax.scan`` when ``unroll=True``, which reverse-mode autodiff can go through) and returns a
:class:`Solution` that says whether it converged, after how many iterations, with the
objective history. No jaxopt type appears in this API.

* :class:`FISTA`: jaxopt's ``ProximalGradient`` with acceleration, stepping ``1/L`` where
  ``L = ‖GᵀG‖`` is estimated by power iteration (never hard-coded), or by backtracking.
  Works with any operator that has ``__call__`` and ``adjoint`` (the Gram operator or the
  full operator A); priors act on ``x`` exactly.
* :class:`ADMM`: for a :class:`~nlosjax.gram.GramOperator`. On the padded grid every operator
  is a circular convolution, so the x-update ``(μ₀CᵀC + μ₁I + μ₂ΣDᵢᵀDᵢ)u = r`` is solved
  exactly by one ``rfftn`` pair. Its unknown is ``u = d(z)·x`` (the quantity the convolution
  acts on); separable priors (non-negativity, L1, box, support) still act on ``x`` exactly
  (their prox is rescaled per voxel), while TV acts on ``u``; the solution is returned as
  ``x = u/d``. With ``d ≡ 1``, or without TV, both solvers solve the same problem.
"""

from __future__ import annotations

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .gram import GramOperator
from .linsolve import _norm
from .priors import Prior, Sum
from .wiener_priors import (
    WienerPriorProblem,
    admm_init,
    admm_step,
    admm_value,
    balance_penalty,
    circular_gradient,
    circular_gradient_t,
    laplacian_symbol,
    split_prior,
    volume_masks,
)

__all__ = ["Solution", "LeastSquares", "FISTA", "ADMM", "MLEM", "solve", "power_iteration",
           "implicit_solve"]


def _jaxopt():
    # jaxopt is unmaintained and warns on import; keep the warning here, behind this module
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt
    return jaxopt


class Solution(eqx.Module):
    """Result of :func:`solve`.

    Attributes
    ----------
    value : array
        The solution.
    converged : bool array
        Whether the stopping rule was met within ``max_steps``.
    iterations : int array
    objective : (max_steps,) array
        ``½‖b − Gx‖² + Γ(x)`` after each iteration; NaN past the last one.
    residual : array
        The final value of the quantity the stopping rule tests (relative).
    """

    value: Array
    converged: Array
    iterations: Array
    objective: Array
    residual: Array

    @property
    def message(self) -> str:
        if bool(self.converged):
            return f"converged in {int(self.iterations)} iterations"
        return (f"not converged after {int(self.iterations)} iterations (relative residual "
                f"{float(self.residual):.3g}): raise max_steps or rtol, or check the step size")


class LeastSquares(eqx.Module):
    """``½‖b − G x‖² + Γ(x)``; ``op`` has ``__call__`` (G) and ``adjoint`` (Gᵀ)."""

    op: eqx.Module
    b: Array
    prior: Prior | None = None

    def data_term(self, x):
        r = self.op(x) - self.b
        return 0.5 * jnp.vdot(r, r).real

    def gradient(self, x):
        return self.op.adjoint(self.op(x) - self.b)

    def objective(self, x):
        v = self.data_term(x)
        return v if self.prior is None else v + self.prior.value(x)

    def prox(self, v, t):
        return v if self.prior is None else self.prior.prox(v, t)

    @property
    def x_shape(self):
        return jax.eval_shape(self.op.adjoint, self.b).shape


def power_iteration(op, shape, dtype, iterations: int = 30, key=None):
    """Largest eigenvalue of ``GᵀG`` (an estimate from below, within a few %)."""
    key = jax.random.PRNGKey(0) if key is None else key
    v = jax.random.normal(key, shape, dtype)
    v = v / jnp.linalg.norm(v)

    def body(_, vl):
        v, _ = vl
        w = op.adjoint(op(v))
        n = _norm(w)
        return w / jnp.where(n > 0, n, 1.0), n

    _, lam = jax.lax.fori_loop(0, iterations, body, (v, jnp.asarray(0.0, dtype)))
    return lam


def _rel(a, b):
    na = jnp.linalg.norm(a)
    return na / jnp.maximum(jnp.linalg.norm(b), jnp.finfo(na.dtype).tiny)


class FISTA(eqx.Module):
    """Accelerated proximal gradient (jaxopt ``ProximalGradient`` steps).

    Parameters
    ----------
    rtol : float
        Stop when ``‖x_{k+1} − x_k‖ ≤ rtol·‖x_{k+1}‖``.
    max_steps : int
    stepsize : "power" | "backtracking" | float
        ``"power"``: ``1/(1.02·L)`` with ``L`` from :func:`power_iteration` (the margin covers
        the estimate's shortfall); ``"backtracking"``: jaxopt's line search; a float: fixed.
    """

    rtol: float = 1e-4
    max_steps: int = eqx.field(static=True, default=200)
    stepsize: str | float = eqx.field(static=True, default="power")

    def _pg(self, problem, step):
        jaxopt = _jaxopt()

        vg = hasattr(problem, "value_and_grad")  # value and gradient from one FFT pair

        def fun(x, problem):
            return problem.value_and_grad(x) if vg else problem.data_term(x)

        def prox(v, problem, scaling=1.0):
            return problem.prox(v, scaling)

        return jaxopt.ProximalGradient(fun=fun, prox=prox, stepsize=step, acceleration=True,
                                       maxiter=self.max_steps, tol=0.0, jit=True,
                                       value_and_grad=vg)

    def init(self, problem: LeastSquares, x0):
        if self.stepsize == "power" and hasattr(problem, "lipschitz"):
            step = 1.0 / (1.02 * problem.lipschitz())  # known in closed form
        elif self.stepsize == "power":
            L = power_iteration(problem.op, x0.shape, x0.dtype)
            step = 1.0 / (1.02 * jnp.maximum(L, jnp.finfo(x0.dtype).tiny))
        elif self.stepsize == "backtracking":
            step = 0.0
        else:
            step = jnp.asarray(float(self.stepsize), x0.dtype)
        pg = self._pg(problem, step if self.stepsize != "power" else 1.0)
        state = pg.init_state(x0, problem, problem)
        return {"x": x0, "state": state, "step": step, "res": jnp.asarray(jnp.inf, x0.dtype)}

    def step(self, problem: LeastSquares, carry):
        step = carry["step"]
        if self.stepsize == "power":
            # jaxopt takes a float or a callable stepsize: the estimate rides in as a callable
            pg = self._pg(problem, lambda _: step)
        else:
            pg = self._pg(problem, step if self.stepsize != "backtracking" else 0.0)
        out = pg.update(carry["x"], carry["state"], problem, problem)
        res = _rel(out.params - carry["x"], out.params)
        return {"x": out.params, "state": out.state, "step": step, "res": res}

    def terminate(self, problem, carry):
        return carry["res"] <= self.rtol

    def value(self, carry):
        return carry["x"]


class ADMM(eqx.Module):
    """ADMM for ``½‖b − G x‖² + Γ`` with ``G`` a :class:`GramOperator`; exact FFT x-update.

    Splits ``z₀ = C u`` (data, cropped to the volume), ``z₁ = u`` (separable priors and the
    volume support), ``z₂ = ∇u`` (TV, circular differences on the padded grid). Stopping rule
    (Boyd et al. §3.3): primal and dual residuals below ``rtol`` relative to the iterates.

    Parameters
    ----------
    mu : float, optional
        Initial penalty: for a :class:`LeastSquares` problem scaled so that ``max |f̂| = 1``
        (default 0.05); for a :class:`~nlosjax.wiener_priors.WienerPriorProblem`, relative to
        its unit Tikhonov term (default 100; the step counts measured for other values are in
        the ``gram-admm`` method's docstring, :mod:`nlosjax.regularized`).
    adapt : bool
        Residual balancing (Boyd et al. §3.4.1): ``mu`` doubles when the primal residual is 10×
        the dual one and halves in the opposite case (scaled duals rescaled to match).
    relax : float
        Over-relaxation α ∈ (0, 2) (Boyd et al. §3.4.3), for a
        :class:`~nlosjax.wiener_priors.WienerPriorProblem` (with ``mu=100``, 1.8 cut the
        steps to rtol 1e-3 from 62–77 to 48–60 on four simulations and from 144 to 86 on the
        SU capture).
    accelerate : bool
        Fast ADMM with restart (Goldstein et al. 2014) for a
        :class:`~nlosjax.wiener_priors.WienerPriorProblem`, with ``relax=1``
        (:func:`~nlosjax.wiener_priors.admm_step`); ``gram-admm`` runs it.
    """

    rtol: float = 1e-4
    max_steps: int = eqx.field(static=True, default=500)
    mu: float | None = None
    adapt: bool = eqx.field(static=True, default=True)
    relax: float = eqx.field(static=True, default=1.0)
    accelerate: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.accelerate and self.relax != 1.0:
            raise ValueError(f"relax: over-relaxation does not combine with accelerate=True "
                             f"(fast ADMM's momentum); got relax={self.relax}: pass relax=1 "
                             "or accelerate=False")

    def _mu(self, problem):
        if self.mu is not None:
            return self.mu
        return 100.0 if isinstance(problem, WienerPriorProblem) else 0.05

    _parts = staticmethod(split_prior)

    def _setup(self, problem):
        G = problem.op
        if not isinstance(G, GramOperator):
            raise ValueError("ADMM: problem.op must be a nlosjax.gram.GramOperator (its x-update "
                             "is solved in the Fourier domain); use FISTA for other operators")
        spec = G.spectrum()
        kmax = jnp.max(jnp.abs(spec))
        kmax = jnp.where(kmax > 0, kmax, 1.0)
        K = spec / kmax  # scaled problem: b/kmax, same minimiser in u
        f, n = G.fft_shape, G.vol_shape
        dtd = laplacian_symbol(f, problem.b.dtype)
        support, inner = volume_masks(f, n)  # TV's free differences: as priors.TV (Neumann)
        window = G._embed(jnp.ones(n, bool))
        b = G._embed(problem.b) / kmax
        return G, K, dtd, (support, inner), window, b, kmax

    @staticmethod
    def _diag_solve(r, den, f):
        """``r ↦ F⁻¹(F(r)/den)``: the exact x-update (a hook for the sharded ADMM)."""
        return jnp.fft.irfftn(jnp.fft.rfftn(r) / den, s=f)

    @staticmethod
    def _conv(K, u, conj=False, shape=None):
        k = jnp.conj(K) if conj else K
        return jnp.fft.irfftn(jnp.fft.rfftn(u) * k, s=shape)

    _grad = staticmethod(circular_gradient)
    _grad_t = staticmethod(circular_gradient_t)

    def init(self, problem: LeastSquares, x0):
        if isinstance(problem, WienerPriorProblem):
            return admm_init(problem, x0, self._mu(problem), self.accelerate)
        if self.relax != 1.0 or self.accelerate:
            raise ValueError("relax, accelerate: over-relaxation and acceleration are "
                             "implemented for a WienerPriorProblem only; use relax=1 and "
                             "accelerate=False on a LeastSquares problem")
        G, K, dtd, _, window, b, kmax = self._setup(problem)
        f = G.fft_shape
        u = G._pad_origin(x0 * G.weight[None, None, :])
        z0 = self._conv(K, u, shape=f)
        z2 = self._grad(u)
        return {"u": u, "z0": z0, "z1": u, "z2": z2, "y0": jnp.zeros_like(z0),
                "y1": jnp.zeros_like(u), "y2": jnp.zeros_like(z2),
                "res": jnp.asarray(jnp.inf, u.dtype),
                "mu": jnp.asarray(self._mu(problem), u.dtype),
                "k": jnp.asarray(0)}

    def step(self, problem: LeastSquares, c):
        if isinstance(problem, WienerPriorProblem):
            return admm_step(problem, c, self.adapt, self.relax, self.accelerate)
        G, K, dtd, (support, inner), window, b, kmax = self._setup(problem)
        tv, seps = self._parts(problem.prior)
        f = G.fft_shape
        mu = c["mu"]
        mu2 = mu if tv is not None else 0.0
        # x-update: exact, diagonal after rfftn
        r = (mu * self._conv(K, c["z0"] - c["y0"], conj=True, shape=f) + mu * (c["z1"] - c["y1"]))
        if tv is not None:
            r = r + mu2 * self._grad_t(c["z2"] - c["y2"])
        den = mu * jnp.abs(K) ** 2 + mu + mu2 * dtd
        u = self._diag_solve(r, den, f)
        Cu = self._conv(K, u, shape=f)
        # z0: ½‖E z₀ − b‖² + μ/2‖z₀ − v‖², elementwise
        v0 = Cu + c["y0"]
        z0 = jnp.where(window, (b + mu * v0) / (1.0 + mu), v0)
        # z1: separable priors (scaled by 1/kmax² through the data scaling) and the support
        v1 = u + c["y1"]
        t1 = 1.0 / (mu * kmax**2)
        # separable priors act on x = u/d exactly: argmin_z ½‖z − v‖² + tΓ(z/d) is, per voxel,
        # z = d·prox_{(t/d²)Γ}(v/d)
        if seps is not None:
            n = G.vol_shape
            d = jnp.ones(f, u.dtype).at[:n[0], :n[1], :n[2]].set(
                jnp.broadcast_to(G.weight[None, None, :], n))
            z1 = d * seps.prox(v1 / d, t1 / d**2)
        else:
            z1 = v1
        z1 = jnp.where(support, z1, 0.0)
        # z2: TV shrinkage
        gu = self._grad(u)
        if tv is not None:
            v2 = gu + c["y2"]
            k = jnp.asarray(tv.weight / (mu2 * kmax**2), u.dtype)
            if tv.isotropic:
                nrm = jnp.sqrt(jnp.sum(jnp.where(inner, v2, 0.0) ** 2, axis=0, keepdims=True))
                z2 = v2 * jnp.maximum(1.0 - k / jnp.maximum(nrm, 1e-30), 0.0)
            else:
                z2 = jnp.sign(v2) * jnp.maximum(jnp.abs(v2) - k, 0.0)
            z2 = jnp.where(inner, z2, v2)
        else:
            z2 = c["z2"]
        y0 = c["y0"] + Cu - z0
        y1 = c["y1"] + u - z1
        y2 = c["y2"] + (gu - z2 if tv is not None else 0.0)
        # Boyd et al. §3.3.1: r = Ax − z, s = μ Aᵀ(z − z_prev), A = [C; I; ∇]
        def At(p0, p1, p2):
            out = self._conv(K, p0, conj=True, shape=f) + p1
            return out + self._grad_t(p2) if tv is not None else out

        def nrm(*xs):
            return jnp.sqrt(sum(jnp.sum(x**2) for x in xs))

        has_tv = tv is not None
        prim = nrm(Cu - z0, u - z1, *((gu - z2,) if has_tv else ()))
        dual = mu * nrm(At(z0 - c["z0"], z1 - c["z1"], z2 - c["z2"]))
        tiny = jnp.finfo(u.dtype).tiny
        scale_p = jnp.maximum(jnp.maximum(nrm(Cu, u, *((gu,) if has_tv else ())),
                                          nrm(z0, z1, *((z2,) if has_tv else ()))), tiny)
        # Boyd scale the dual residual by ‖Aᵀy‖, but here every term sits in a split, so
        # Aᵀy → 0 at the optimum; the stacked multipliers ‖μ y‖ stay finite and set the scale
        scale_d = jnp.maximum(mu * nrm(y0, y1, *((y2,) if has_tv else ())), tiny)
        rp, rd = prim / scale_p, dual / scale_d
        res = jnp.maximum(rp, rd)
        new_mu = balance_penalty(c["k"], mu, rp, rd) if self.adapt else mu  # on the raw residuals
        ratio = mu / new_mu  # scaled duals y = λ/μ follow the penalty
        return {"u": u, "z0": z0, "z1": z1, "z2": z2, "y0": y0 * ratio, "y1": y1 * ratio,
                "y2": y2 * ratio, "res": res, "mu": new_mu, "k": c["k"] + 1}

    def terminate(self, problem, c):
        return c["res"] <= self.rtol

    def value(self, c, problem=None):
        if isinstance(problem, WienerPriorProblem):
            return admm_value(problem, c)
        G = problem.op
        n = G.vol_shape
        u = c["z1"][:n[0], :n[1], :n[2]]  # the feasible split (support and priors hold)
        w = G.weight[None, None, :]
        safe = w > jnp.finfo(w.dtype).tiny
        return jnp.where(safe, u / jnp.where(safe, w, 1.0), 0.0)


class MLEM(eqx.Module):
    """EM for the Poisson likelihood (Richardson–Lucy), with an L1 term by one-step-late.

    For ``Σ (Ax + dark) − i·log(Ax + dark) + λ‖x‖₁`` with ``x ≥ 0``:
    ``x ← x · Aᵀ(i / (Ax + dark)) / (Aᵀ1 + λ)``. Monotone in the likelihood, no step size,
    positivity kept by construction (so ``x0`` must be positive where the object may be).
    The problem's prior may only hold :class:`~nlosjax.priors.L1` / non-negativity terms.
    Stops when ``‖x_{k+1} − x_k‖ ≤ rtol·‖x_{k+1}‖``.
    """

    rtol: float = 1e-4
    max_steps: int = eqx.field(static=True, default=100)

    @staticmethod
    def _l1(prior):
        from .priors import L1, NonNeg

        terms = () if prior is None else (prior.terms if isinstance(prior, Sum) else (prior,))
        lam = 0.0
        for t in terms:
            if isinstance(t, L1):
                lam = lam + t.weight
            elif not isinstance(t, NonNeg):
                raise ValueError(f"prior: the Poisson EM solver takes L1 and non-negativity "
                                 f"only, got {type(t).__name__}")
        return lam

    def init(self, problem, x0):
        sens = problem.op.adjoint(jnp.ones_like(problem.b))
        return {"x": jnp.maximum(x0, 0.0), "sens": sens, "res": jnp.asarray(jnp.inf, x0.dtype)}

    def step(self, problem, c):
        lam = self._l1(problem.prior)
        m = problem.op(c["x"]) + problem.dark
        ratio = problem.b / jnp.maximum(m, jnp.finfo(m.dtype).tiny)
        den = jnp.maximum(c["sens"] + lam, jnp.finfo(m.dtype).tiny)
        x = c["x"] * problem.op.adjoint(ratio) / den
        return {"x": x, "sens": c["sens"], "res": _rel(x - c["x"], x)}

    def terminate(self, problem, c):
        return c["res"] <= self.rtol

    def value(self, c):
        return c["x"]


def _value(solver, carry, problem):
    return solver.value(carry, problem) if isinstance(solver, ADMM) else solver.value(carry)


def _objective(solver, problem, x):
    if isinstance(solver, ADMM) and not isinstance(problem, WienerPriorProblem):
        # ADMM's TV acts on u = d·x, its separable terms on x
        G = problem.op
        tv, seps = ADMM._parts(problem.prior)
        v = problem.data_term(x)
        if seps is not None:
            v = v + seps.value(x)
        if tv is not None:
            v = v + tv.value(x * G.weight[None, None, :])
        return v
    return problem.objective(x)


@eqx.filter_jit
def solve(solver, problem: LeastSquares, x0=None, *, unroll: bool = False) -> Solution:
    """Run ``solver`` on ``problem`` from ``x0`` (zeros by default).

    ``unroll=False``: ``lax.while_loop`` (stops at the rule; forward-mode and implicit
    differentiation only). ``unroll=True``: ``lax.scan`` over ``max_steps`` with the updates
    frozen once the rule is met, so reverse-mode autodiff runs through every iteration.

    Compiled once per structure of ``(solver, problem, x0)`` (``equinox.filter_jit``: arrays
    traced, everything else static), so a sweep of weights or right-hand sides called eagerly
    reuses one program; an eager loop would be traced and compiled again on every call.
    """
    dtype = problem.dtype if isinstance(problem, WienerPriorProblem) else problem.b.dtype
    x0 = jnp.zeros(problem.x_shape, dtype) if x0 is None else x0
    carry0 = solver.init(problem, x0)
    n = solver.max_steps
    hist0 = jnp.full((n,), jnp.nan, x0.dtype)

    def body(state):
        k, carry, hist = state
        new = solver.step(problem, carry)
        # a solver that has the objective at hand carries it (ADMM on J: no extra FFT)
        obj = new["obj"] if "obj" in new else _objective(solver, problem,
                                                         _value(solver, new, problem))
        return k + 1, new, hist.at[k].set(obj.astype(hist.dtype))

    if unroll:
        def scan_body(state, _):
            k, carry, hist = state
            done = solver.terminate(problem, carry)
            k2, new, hist2 = body(state)
            pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
            return (jnp.where(done, k, k2), jax.tree_util.tree_map(pick, carry, new),
                    jnp.where(done, hist, hist2)), None

        (k, carry, hist), _ = jax.lax.scan(scan_body, (jnp.asarray(0), carry0, hist0), None,
                                           length=n)
    else:
        def cond(state):
            k, carry, _ = state
            return (k < n) & ~solver.terminate(problem, carry)

        k, carry, hist = jax.lax.while_loop(cond, body, (jnp.asarray(0), carry0, hist0))
    return Solution(value=_value(solver, carry, problem),
                    converged=solver.terminate(problem, carry), iterations=k, objective=hist,
                    residual=carry["res"])


def implicit_solve(solver, make_problem, theta, x0=None, *, return_solution=False):
    """Solve ``make_problem(theta)`` and differentiate the solution w.r.t. ``theta`` implicitly.

    The solution is characterised as the fixed point of the proximal-gradient map
    ``T(x, θ) = prox_{tΓθ}(x − t∇f_θ(x))``; jaxopt supplies the implicit-function-theorem
    derivative (a linear solve), so gradients do not depend on how many iterations the
    forward solve took. A problem with a ``fixed_point_residual`` (the preconditioned
    optimality condition of :class:`~nlosjax.wiener_priors.WienerPriorProblem`) is
    differentiated through that residual's root, its linear solve by GMRES; the others
    through ``T``'s fixed point (normal-equations CG).

    Returns the solution's value, and with ``return_solution`` also the :class:`Solution`
    (its ``value`` left out: iterations, convergence, objective; not differentiated).
    """
    jaxopt = _jaxopt()
    prob = make_problem(theta)
    x_init = jnp.zeros(prob.x_shape, prob.b.dtype if hasattr(prob, "b") else prob.dtype) \
        if x0 is None else x0

    if hasattr(prob, "fixed_point_residual"):
        def residual(x, theta):
            return make_problem(theta).fixed_point_residual(x)

        tol = float(jnp.finfo(x_init.dtype).eps) ** 0.5
        lin = functools.partial(jaxopt.linear_solve.solve_gmres, tol=tol, restart=30,
                                maxiter=20)
        decorate = jaxopt.implicit_diff.custom_root(residual, has_aux=True, solve=lin)
    else:
        def T(x, theta):
            p = make_problem(theta)
            step = 1.0 / (1.02 * power_iteration(p.op, x.shape, x.dtype))
            return p.prox(x - step * p.gradient(x), step)

        decorate = jaxopt.implicit_diff.custom_fixed_point(T, has_aux=True)

    @decorate
    def run(x_init, theta):
        sol = solve(solver, make_problem(theta), x_init)
        return sol.value, eqx.tree_at(lambda s_: s_.value, sol, None)

    value, sol = run(jax.lax.stop_gradient(x_init), theta)
    return (value, sol) if return_solution else value
