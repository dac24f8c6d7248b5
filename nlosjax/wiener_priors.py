"""The priors' problem of ``gram-fista`` / ``gram-admm``: the Wiener problem plus priors.

``gram-wiener`` solves ``min_u ‖C u − b̃‖² + λ max|f̂|² ‖u‖²`` exactly, with ``C`` the
circulant extension of the Gram convolution on the padded FFT grid, ``b̃`` the
backprojection continued past the volume's faces (:meth:`nlosjax.gram.GramOperator.extend`)
and ``u = d(z)·ρ`` on the volume (free in the pad): the albedo times the Gram's depth weight,
the quantity the convolution and the Tikhonov term act on. :class:`WienerPriorProblem` adds
priors on ``u`` to that same objective, normalised so that its weights mean one thing on every
capture::

    J(u) = 1/(2λ) ‖C′u − b′‖² + ½ ‖u‖² + Γ(u_vol)

* ``C′ = C / max|f̂|``; ``b′`` is scaled so that the Wiener solution's peak on the volume is 1;
  ``λ`` is the Wiener filter's (relative to ``max|f̂|²``: GCV by default);
* ``Γ`` acts on ``u_vol`` (non-negativity, ``l1·‖u‖₁``, ``tv·TV(u)``); dividing the data term
  by ``λ`` makes the Tikhonov term's weight 1, so ``l1`` and ``tv`` are relative to it at the
  scale of the peak: ``l1 = 0.1`` costs a voxel at 10 % of the peak as much as its Tikhonov
  term's slope there. Non-negativity of ``u`` is non-negativity of the albedo.
* The albedo is ``ρ = s · u_vol / d(z)`` (:meth:`WienerPriorProblem.albedo`).

Both solvers see exactly this problem (FISTA with the priors' prox, TV by FGP; ADMM with the
u-update exact in the Fourier domain and TV by its own split), so their solutions agree.
Without priors (or where they are inactive) the minimiser is the Wiener solution itself, which
is where both start: the priors only have to remove what the data do not support (negative
lobes, background), not re-derive the image from zero — the earlier formulation
(``min ½‖ρ_bp − Gρ‖² + Γ`` from zero, no quadratic term) came out blurrier than plain
backprojection on real captures after its 200 iterations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .gram import GramOperator, wiener_filter, wiener_floor
from .priors import TV, Prior, Sum

__all__ = ["WienerPriorProblem", "split_prior", "admm_form", "circular_gradient",
           "circular_gradient_t", "volume_masks", "laplacian_symbol"]


def split_prior(prior) -> tuple:
    """``(tv, separable)``: the prior's TV term (or None) and its separable terms as one
    :class:`~nlosjax.priors.Sum` (or None)."""
    terms = () if prior is None else (prior.terms if isinstance(prior, Sum) else (prior,))
    tv = [t for t in terms if isinstance(t, TV)]
    seps = [t for t in terms if t.separable]
    return (tv[0] if tv else None), (Sum(*seps) if seps else None)


def _rfft_weights(fft_shape, dtype):
    """Parseval weights of ``rfftn`` coefficients: ``‖v‖² = Σ w |v̂|² / N``."""
    fz = fft_shape[2]
    w = jnp.full((fz // 2 + 1,), 2.0, dtype).at[0].set(1.0)
    if fz % 2 == 0:
        w = w.at[-1].set(1.0)
    return w[None, None, :] / float(fft_shape[0] * fft_shape[1] * fz)


class WienerPriorProblem(eqx.Module):
    """``J(u) = 1/(2λ)‖C′u − b′‖² + ½‖u‖² + Γ(u_vol)`` on the padded grid (module docstring).

    Build it with :meth:`from_gram`. ``u`` has the FFT grid's shape ``fft_shape`` with the
    volume at the origin (``u[:nx, :ny, :nz]``); :meth:`albedo` maps it to ``ρ`` (the volume's
    shape, the capture's units).

    Attributes
    ----------
    kernel_hat : complex array
        ``rfftn`` of the kernel divided by ``max|f̂|``.
    b_hat : complex array
        ``rfftn`` of the normalised, extended right-hand side ``b′``.
    lam : scalar array
        ``λ`` relative to ``max|f̂|²`` (floored at ``eps``, as the Wiener solve).
    weight : (n_z,) array
        The Gram's depth weight ``d(z)``.
    scale : scalar array
        ``s``: ``ρ = s · u_vol / d``.
    prior : Prior or None
        Acts on ``u_vol``.
    """

    kernel_hat: Array
    b_hat: Array
    lam: Array
    weight: Array
    scale: Array
    prior: Prior | None
    vol_shape: tuple[int, int, int] = eqx.field(static=True)
    fft_shape: tuple[int, int, int] = eqx.field(static=True)

    @classmethod
    def from_gram(cls, G: GramOperator, b, lam, prior=None, *, boundary: str = "edge",
                  taper: float = 0.5) -> WienerPriorProblem:
        """The problem of backprojection ``b`` (volume shape) with Gram operator ``G`` and the
        Wiener ``λ`` (``boundary``/``taper`` as :func:`nlosjax.deconv.wiener`)."""
        f, n = G.fft_shape, G.vol_shape
        dtype = G.kernel_hat.real.dtype
        lam = jnp.maximum(jnp.asarray(lam, dtype), wiener_floor(dtype))
        spec = G.spectrum()
        kmax = jnp.max(jnp.abs(spec))
        kmax = jnp.where(kmax > 0, kmax, 1.0)
        bh = jnp.fft.rfftn(G.extend(b.astype(dtype), boundary, taper))
        # the Wiener solution fixes the units: its peak on the volume is 1
        u = jnp.fft.irfftn(wiener_filter(spec, lam) * bh, s=f)
        peak = jnp.max(u[:n[0], :n[1], :n[2]])
        peak = jnp.where(peak > 0, peak, jnp.max(jnp.abs(u)))
        peak = jnp.where(peak > 0, peak, 1.0)
        return cls(kernel_hat=spec / kmax, b_hat=bh / (kmax * peak), lam=lam,
                   weight=G.weight, scale=peak, prior=prior, vol_shape=tuple(n),
                   fft_shape=tuple(f))

    # -- the objective --------------------------------------------------------------------------
    def value_and_grad(self, u):
        """The data term ``1/(2λ)‖C′u − b′‖² + ½‖u‖²`` (Parseval on the ``rfftn``
        coefficients) and its gradient ``F⁻¹[((|K′|² + λ) û − K̄′b̂′)/λ]``: one FFT pair."""
        w = _rfft_weights(self.fft_shape, u.dtype)
        uh = jnp.fft.rfftn(u)
        r = self.kernel_hat * uh - self.b_hat
        val = 0.5 * jnp.sum(w * jnp.abs(r) ** 2) / self.lam + 0.5 * jnp.vdot(u, u).real
        g = jnp.fft.irfftn((jnp.conj(self.kernel_hat) * r) / self.lam + uh, s=self.fft_shape)
        return val, g

    def data_term(self, u):
        """The data term alone: one ``rfftn`` (the objective history needs no gradient)."""
        w = _rfft_weights(self.fft_shape, u.dtype)
        r = self.kernel_hat * jnp.fft.rfftn(u) - self.b_hat
        return 0.5 * jnp.sum(w * jnp.abs(r) ** 2) / self.lam + 0.5 * jnp.vdot(u, u).real

    def data_term_hat(self, uh):
        """:meth:`data_term` from ``u``'s ``rfftn`` coefficients ``uh`` (``½‖u‖²`` by
        Parseval): no FFT, for a solver that has them at hand."""
        w = _rfft_weights(self.fft_shape, uh.real.dtype)
        return 0.5 * jnp.sum(w * (jnp.abs(self.kernel_hat * uh - self.b_hat) ** 2 / self.lam
                                  + jnp.abs(uh) ** 2))

    def gradient(self, u):
        return self.value_and_grad(u)[1]

    def lipschitz(self):
        """``‖∇²J_data‖ = (1 + λ)/λ`` (``max|K′| = 1``)."""
        return (1.0 + self.lam) / self.lam

    def fixed_point_residual(self, u):
        """``(tH)⁻¹ (u − prox_{tΓ}(u − t∇J_data(u)))`` with ``t = 1/L``: zero exactly at the
        minimisers (the fixed points of the proximal-gradient map), the optimality condition
        its implicit derivative differentiates (:func:`nlosjax.solvers.implicit_solve`).

        ``H = |K′|²/λ + 1`` is the data term's Hessian, diagonal in the Fourier domain: the
        residual's Jacobian is then the identity wherever the priors are inactive (instead of
        ``tH``, whose condition number ``1/λ`` is 10⁴–10⁸ here), so the linear solve of the
        derivative converges in a few steps.
        """
        t = 1.0 / self.lipschitz()
        r = u - self.prox(u - t * self.gradient(u), t)
        h = t * (jnp.abs(self.kernel_hat) ** 2 / self.lam + 1.0)
        return jnp.fft.irfftn(jnp.fft.rfftn(r) / h, s=self.fft_shape)

    def volume(self, u):
        """``u`` on the volume (``u[:nx, :ny, :nz]``)."""
        n = self.vol_shape
        return u[:n[0], :n[1], :n[2]]

    def with_volume(self, u, v):
        """``u`` (padded) with its volume replaced by ``v`` (the inverse of :meth:`volume`)."""
        return jax.lax.dynamic_update_slice(u, v.astype(u.dtype), (0, 0, 0))

    def objective(self, u):
        v = self.data_term(u)
        return v if self.prior is None else v + self.prior.value(self.volume(u))

    def prox(self, v, t):
        """The prior's prox on the volume; the pad is free."""
        if self.prior is None:
            return v
        return self.with_volume(v, self.prior.prox(self.volume(v), t))

    @property
    def x_shape(self):
        return self.fft_shape

    @property
    def dtype(self):
        return self.weight.dtype

    # -- the start and the result ---------------------------------------------------------------
    def wiener(self):
        """The unconstrained minimiser (the Wiener solution), on the padded grid."""
        K = self.kernel_hat
        return jnp.fft.irfftn(jnp.conj(K) * self.b_hat / (jnp.abs(K) ** 2 + self.lam),
                              s=self.fft_shape)

    def albedo(self, u):
        """``ρ = s · u_vol / d(z)`` (the volume's shape, the capture's units; 0 where ``d``
        underflows, as the Wiener solve)."""
        w = self.weight[None, None, :]
        safe = w > jnp.finfo(w.dtype).tiny
        return jnp.where(safe, self.volume(u) * self.scale / jnp.where(safe, w, 1.0), 0.0)


# -- ADMM on J (nlosjax.solvers.ADMM takes this path for a WienerPriorProblem) ------------------
def circular_gradient(u):
    """Forward differences along x, y, z on the periodic (padded) grid: ``(3, ...)``."""
    return jnp.stack([jnp.roll(u, -1, axis=a) - u for a in range(3)])


def circular_gradient_t(p):
    """The transpose of :func:`circular_gradient`."""
    return sum(jnp.roll(p[a], 1, axis=a) - p[a] for a in range(3))


def volume_masks(fft_shape, vol_shape):
    """``(vol, inner)``: the volume at the origin of the padded grid, and the differences of
    :func:`circular_gradient` between neighbours inside it (Neumann, as priors.TV: those that
    reach into the pad stay free in a TV split)."""
    f, n = fft_shape, vol_shape
    vol = jnp.zeros(f, bool).at[:n[0], :n[1], :n[2]].set(True)
    inner = jnp.stack([vol & jnp.roll(vol, -1, axis=a) for a in range(3)])
    return vol, inner


def laplacian_symbol(fft_shape, dtype):
    """``rfftn`` symbol of ``circular_gradient_t ∘ circular_gradient`` (``Σ 2 − 2cos ω``)."""
    f = fft_shape
    w = [2.0 - 2.0 * jnp.cos(2 * jnp.pi * jnp.fft.fftfreq(f[0]))[:, None, None],
         2.0 - 2.0 * jnp.cos(2 * jnp.pi * jnp.fft.fftfreq(f[1]))[None, :, None],
         2.0 - 2.0 * jnp.cos(2 * jnp.pi * jnp.fft.rfftfreq(f[2]))[None, None, :]]
    return (w[0] + w[1] + w[2]).astype(dtype)  # fftfreq is float64 under x64


#: Accelerated ADMM's restart factor η (Goldstein et al. 2014, Alg. 8): momentum continues
#: while the combined residual falls below η times the previous one.
RESTART_ETA = 0.999
_SPLITS = ("z1", "y1", "z2", "y2")


def admm_form(has_tv: bool, accelerate: bool) -> str:
    """The form ``form="auto"`` of :func:`admm_init` picks: ``"spectral"``, except for TV with
    momentum (``"grid"``), whose extrapolation would need TV's split in the pad."""
    return "grid" if has_tv and accelerate else "spectral"


def admm_init(problem: WienerPriorProblem, u0, mu, accelerate: bool = False,
              form: str = "auto"):
    """ADMM's state for ``J`` (splits ``z₁ = u`` for the separable priors, ``z₂ = ∇u`` for
    TV); with ``accelerate``, also the extrapolated splits the next step starts from
    (``"h"`` + name), the momentum ``alpha`` and the last combined residual ``comb``.

    ``z₁`` lives on the padded grid and its scaled dual ``y₁`` on the volume only: in the pad
    the split is free (``z₁ = u``), so its dual stays exactly zero there.

    ``form``: ``"grid"`` keeps ``z₁`` (and its extrapolation) and TV's ``z₂``, ``y₂`` as
    padded arrays; ``"spectral"`` keeps the splits on the volume (TV's on the differences
    inside it) and the padded quantities a step needs as one ``rfftn`` spectrum
    (:func:`_spectral_step`); not for TV with ``accelerate`` (whose momentum would need the
    pad's differences too). ``"auto"``: spectral wherever it applies. The two forms run the
    same iteration (the same iterates up to rounding); :func:`admm_step` and
    :func:`admm_value` read the form from the state.
    """
    has_tv = split_prior(problem.prior)[0] is not None
    if form not in ("auto", "grid", "spectral"):
        raise ValueError(f"form: expected 'auto', 'grid' or 'spectral', got {form!r}")
    if form == "spectral" and admm_form(has_tv, accelerate) == "grid":
        raise ValueError("form: 'spectral' does not combine TV with accelerate=True (the "
                         "momentum would extrapolate TV's split in the pad); use form='grid' "
                         "or accelerate=False")
    common = {"res": jnp.asarray(jnp.inf, u0.dtype), "mu": jnp.asarray(mu, u0.dtype),
              "obj": jnp.asarray(jnp.nan, u0.dtype), "k": jnp.asarray(0)}
    y1 = jnp.zeros(problem.vol_shape, u0.dtype)
    if (admm_form(has_tv, accelerate) if form == "auto" else form) == "spectral":
        z1 = problem.volume(u0)
        w = jnp.fft.rfftn(u0)
        c = {"W": w, "z1": z1, "y1": y1, **common}
        if has_tv:  # z₂ = ∇u on the volume's inner differences, y₂ = 0: r = (1 + ∇ᵀ∇)u
            inner = _inner_volume(problem.vol_shape)
            c.update(z2=jnp.where(inner, circular_gradient(z1), 0.0),
                     y2=jnp.zeros((3,) + tuple(problem.vol_shape), u0.dtype),
                     P=w, d1=jnp.zeros_like(z1))
            c["W"] = w * (1.0 + laplacian_symbol(problem.fft_shape, u0.dtype))
        if accelerate:
            c.update(R=w, hz1=z1, hy1=y1, alpha=jnp.asarray(1.0, u0.dtype),
                     comb=jnp.asarray(jnp.inf, u0.dtype))
        return c
    z2 = circular_gradient(u0)
    c = {"u": u0, "z1": u0, "y1": y1, "z2": z2, "y2": jnp.zeros_like(z2), **common}
    if accelerate:
        c.update({"h" + n: c[n] for n in _moving_splits(problem)})
        c.update(alpha=jnp.asarray(1.0, u0.dtype), comb=jnp.asarray(jnp.inf, u0.dtype))
    return c


def _moving_splits(problem: WienerPriorProblem) -> tuple[str, ...]:
    """The splits an ADMM step updates: ``z₁, y₁``, and ``z₂, y₂`` only with TV (without it
    they stay put, and fast ADMM carries no extrapolated copies of them)."""
    return _SPLITS if split_prior(problem.prior)[0] is not None else _SPLITS[:2]


def admm_step(problem: WienerPriorProblem, c, adapt: bool, relax: float = 1.0,
              accelerate: bool = False):
    """One ADMM step on ``J``: the u-update ``((|K′|²/λ + 1) + μ(1 + ∇ᵀ∇)) u = …`` is exact and
    diagonal after one ``rfftn`` (one FFT pair per step, pruned to the volume in the spectral
    form); the z-updates are the priors' proxes
    (separable: per voxel; TV: shrinkage of the differences inside the volume).

    ``accelerate``: fast ADMM with restart (Goldstein, O'Donoghue, Setzer & Baraniuk 2014,
    Alg. 8; ``relax`` must be 1): the step starts from splits extrapolated along the last
    change with Nesterov's momentum, and restarts from the previous iterate whenever the
    combined primal–dual residual stops falling (by :data:`RESTART_ETA`). The stopping rule
    still compares consecutive iterates, not the extrapolated points.

    A state of the spectral form (:func:`admm_init`) takes :func:`_spectral_step`."""
    if "W" in c:
        return _spectral_step(problem, c, adapt, relax, accelerate)
    tv, seps = split_prior(problem.prior)
    lam, mu = problem.lam, c["mu"]
    f = problem.fft_shape
    K = problem.kernel_hat
    on_vol = problem.volume
    moving = _moving_splits(problem)
    start = {n: c["h" + n] if accelerate and n in moving else c[n] for n in _SPLITS}
    # the separable split's work is on the volume (a few % of the padded grid): in the pad
    # z₁ = u and y₁ = 0, so r = z₁ − y₁ differs from z₁ on the volume only
    r = problem.with_volume(start["z1"], on_vol(start["z1"]) - start["y1"])
    den = jnp.abs(K) ** 2 / lam + 1.0 + mu
    if tv is not None:
        r = r + circular_gradient_t(start["z2"] - start["y2"])
        den = den + mu * laplacian_symbol(f, r.dtype)
    uh = (jnp.conj(K) * problem.b_hat / lam + mu * jnp.fft.rfftn(r)) / den
    u = jnp.fft.irfftn(uh, s=f)
    # over-relaxation (Boyd et al. §3.4.3): the z- and dual updates see α·u + (1 − α)·z_prev
    ur = u if relax == 1.0 else relax * u + (1.0 - relax) * start["z1"]
    ur_vol = on_vol(ur)
    v1 = ur_vol + start["y1"]
    z1_vol = v1 if seps is None else seps.prox(v1, 1.0 / mu)
    z1 = problem.with_volume(ur, z1_vol)
    y1 = start["y1"] + ur_vol - z1_vol
    if tv is not None:
        _, inner = volume_masks(f, problem.vol_shape)
        gu = circular_gradient(u)
        gr = relax * gu + (1.0 - relax) * start["z2"]
        v2 = gr + start["y2"]
        z2 = jnp.where(inner, _tv_split(tv, v2, inner, mu), v2)
        y2 = start["y2"] + gr - z2
        split2 = jnp.linalg.norm(jnp.where(inner, gu - z2, 0.0))
    else:
        z2, y2, split2 = start["z2"], start["y2"], 0.0
    # stop when the image stops changing and the splits agree with it (relative, on the volume)
    nz = jnp.maximum(jnp.linalg.norm(z1_vol), jnp.finfo(u.dtype).tiny)
    change = jnp.linalg.norm(z1_vol - on_vol(c["z1"])) / nz
    split = jnp.sqrt(jnp.sum((on_vol(u) - z1_vol) ** 2) + split2 ** 2) / nz
    res = jnp.maximum(change, split)
    # the objective: the data term and ½‖u‖² by Parseval on the coefficients at hand, the
    # prior at the feasible split (no extra FFT)
    data = problem.data_term_hat(uh)
    obj = data if problem.prior is None else data + problem.prior.value(z1_vol)
    # Boyd et al. §3.4.1 on the split residual against the change
    new_mu = balance_penalty(c["k"], mu, split, change) if adapt else mu
    ratio = mu / new_mu  # scaled duals y = λ/μ follow the penalty
    out = {"u": u, "z1": z1, "y1": y1 * ratio, "z2": z2, "y2": y2 * ratio, "res": res,
           "mu": new_mu, "obj": obj.real.astype(u.dtype), "k": c["k"] + 1}
    if accelerate:
        out.update(_momentum(c, start, {"z1": z1, "y1": y1, "z2": z2, "y2": y2}, ratio,
                             mu != new_mu, moving))
    return out


def balance_penalty(k, mu, primal, dual):
    """Residual balancing (Boyd et al. §3.4.1) at step ``k``: the penalty ``mu`` doubles when
    the primal residual is 10× the dual one and halves in the opposite case, every 10th step
    of the first 500 (so that it settles and the usual convergence guarantee applies)."""
    go = (k % 10 == 9) & (k < 500)
    return jnp.where(go & (primal > 10 * dual), 2 * mu,
                     jnp.where(go & (dual > 10 * primal), mu / 2, mu))


def _restart(c, comb, mu_changed):
    """Fast ADMM's momentum rule (Goldstein et al. 2014, Alg. 8) from the combined residual
    ``comb``: ``(go, beta, state)``, ``go`` false to restart from the previous iterate,
    ``state`` the next ``alpha`` and ``comb``."""
    go = (comb < RESTART_ETA * c["comb"]) & ~mu_changed  # a new penalty restarts too
    alpha = (1.0 + jnp.sqrt(1.0 + 4.0 * c["alpha"] ** 2)) / 2.0
    beta = (c["alpha"] - 1.0) / alpha
    return go, beta, {
        "alpha": jnp.where(go, alpha, 1.0).astype(c["alpha"].dtype),
        "comb": jnp.where(go, comb, c["comb"] / RESTART_ETA).astype(c["comb"].dtype)}


def _momentum(c, start, new, ratio, mu_changed, names):
    """Fast ADMM's extrapolation or restart (Goldstein et al. 2014, Alg. 8) of the splits
    ``names``, from the step's start ``start``, its result ``new`` and the previous iterate
    in ``c``."""
    comb = sum(jnp.sum((new[n] - start[n]) ** 2) for n in names)
    go, beta, out = _restart(c, comb, mu_changed)
    for n in names:
        scale = ratio if n[0] == "y" else 1.0
        ahead = new[n] + beta * (new[n] - c[n])
        out["h" + n] = jnp.where(go, ahead, c[n]) * scale
    return out


def admm_value(problem: WienerPriorProblem, c):
    """``u`` from the feasible split ``z₁`` (the priors' constraints hold on it), on the
    padded grid (one inverse FFT for a state of the spectral form)."""
    f = problem.fft_shape
    if "P" in c:  # with TV: P = F(ur), and z₁ = ur in the pad
        return problem.with_volume(jnp.fft.irfftn(c["P"], s=f), c["z1"])
    if "W" in c:  # W = F(z₁ − y₁) with y₁ on the volume: the pad is z₁'s
        return problem.with_volume(jnp.fft.irfftn(c["W"], s=f), c["z1"])
    return c["z1"]


# -- the spectral form: ADMM's splits on the volume, the pad's part as a spectrum ---------------
# In the pad the splits are free: z₁ = ur there (ur = u, over-relaxed: α u + (1 − α) z₁,start)
# and TV's z₂ = ∇ur on the differences that reach into the pad, with zero duals. So the padded
# grid enters a step only through the u-update's right-hand side r = z₁ − y₁ + ∇ᵀ(z₂ − y₂),
# which is linear in the previous spectra and in volume-sized corrections. Kept as the
# spectrum W = F(r), a step needs one FFT of a volume-sized array into the padded spectrum and
# one inverse FFT of the spectrum back to the volume, each transforming only the lines that
# can be non-zero (or are kept), instead of a full rfftn/irfftn pair, and TV's shrinkage and
# differences run on the volume instead of three padded grids. The same iterates, in 0.68–0.90
# of the time without TV and 0.26–0.35 with it (simulations, data_s_u, the toy; 2 cores).
def _embed_rfftn(v, f):
    """``rfftn`` of ``v`` (a volume) zero-padded to ``f`` at the origin: z, then y, then x,
    each on the lines that hold the volume."""
    x = jnp.fft.rfft(v, n=f[2], axis=2)
    x = jnp.fft.fft(x, n=f[1], axis=1)
    return jnp.fft.fft(x, n=f[0], axis=0)


def _volume_irfftn(x, f, n):
    """``irfftn(x, s=f)[:n₀, :n₁, :n₂]``: x, y, z, each on the lines the volume keeps."""
    x = jnp.fft.ifft(x, axis=0)[:n[0]]
    x = jnp.fft.ifft(x, axis=1)[:, :n[1]]
    return jnp.fft.irfft(x, n=f[2], axis=2)[:, :, :n[2]]


def _inner_volume(n):
    """:func:`volume_masks`' ``inner`` on the volume: the differences between neighbours
    inside it (``(3,) + n``)."""
    return jnp.stack([(jnp.arange(n[a]) < n[a] - 1).reshape([-1 if i == a else 1
                                                             for i in range(3)])
                      & jnp.ones(n, bool) for a in range(3)])


def _tv_split(tv, v2, inner, mu):
    """TV's z₂-update on the differences inside the volume (``inner``): shrinkage by
    ``tv.weight/μ``, isotropic over the three axes or per axis."""
    k = jnp.asarray(tv.weight, v2.dtype) / mu
    if tv.isotropic:
        nrm = jnp.sqrt(jnp.sum(jnp.where(inner, v2, 0.0) ** 2, axis=0, keepdims=True))
        return v2 * jnp.maximum(1.0 - k / jnp.maximum(nrm, jnp.finfo(v2.dtype).tiny), 0.0)
    return jnp.sign(v2) * jnp.maximum(jnp.abs(v2) - k, 0.0)


def _spectral_step(problem: WienerPriorProblem, c, adapt, relax, accelerate):
    """:func:`admm_step` for a state of the spectral form: the u-update's right-hand side
    ``r = z₁ − y₁ + ∇ᵀ(z₂ − y₂)`` as the spectrum ``W`` (with ``accelerate``, its
    extrapolation ``R``, the next step's start); ``z₁``, ``y₁``, TV's ``z₂``, ``y₂`` (on the
    differences inside the volume) and their extrapolations live on the volume.

    In the pad (and on the differences that reach into it) the splits are free: ``z₁ = ur``,
    ``z₂ = ∇ur`` there with zero duals (``ur = α u + (1 − α) z₁,start``, over-relaxation α),
    so the next right-hand side is ``α(1 + ∇ᵀ∇)û + (1 − α)R`` plus the volume's corrections,
    all in one volume-sized FFT."""
    tv, seps = split_prior(problem.prior)
    lam, mu = problem.lam, c["mu"]
    f, n = problem.fft_shape, problem.vol_shape
    K = problem.kernel_hat
    r_hat, hz, hy = (c["R"], c["hz1"], c["hy1"]) if accelerate else (c["W"], c["z1"], c["y1"])
    den = jnp.abs(K) ** 2 / lam + 1.0 + mu
    if tv is not None:
        lap = laplacian_symbol(f, K.real.dtype)
        den = den + mu * lap
    uh = (jnp.conj(K) * problem.b_hat / lam + mu * r_hat) / den
    u = _volume_irfftn(uh, f, n)
    ur = u if relax == 1.0 else relax * u + (1.0 - relax) * hz
    v1 = ur + hy
    z1 = v1 if seps is None else seps.prox(v1, 1.0 / mu)
    y1 = hy + ur - z1
    nz = jnp.maximum(jnp.linalg.norm(z1), jnp.finfo(u.dtype).tiny)
    change = jnp.linalg.norm(z1 - c["z1"]) / nz
    split = jnp.sum((u - z1) ** 2)
    # W′ = F(ur + E(z₁ − ur − y₁)) with F(ur) = α û + (1 − α) F(z₁,start) and
    # F(z₁,start) = R − F(∇ᵀ(z₂ − y₂)start) + F(E(y₁,start)); with TV the same for ∇ᵀ(z₂ − y₂)
    corr = z1 - y1 - ur + (0.0 if relax == 1.0 else (1.0 - relax) * hy)
    w_new = uh if tv is None else (1.0 + lap) * uh
    if tv is not None:
        inner = _inner_volume(n)
        gu = jnp.where(inner, circular_gradient(u), 0.0)  # the volume's inner differences
        z2s, y2s = c["z2"], c["y2"]
        gr = gu if relax == 1.0 else relax * gu + (1.0 - relax) * z2s
        v2 = gr + y2s
        z2 = jnp.where(inner, _tv_split(tv, v2, inner, mu), 0.0)
        y2 = jnp.where(inner, y2s + gr - z2, 0.0)
        split = split + jnp.sum((gu - z2) ** 2)
        t = z2 - y2 - gr + (0.0 if relax == 1.0 else (1.0 - relax) * y2s)
        corr = corr + circular_gradient_t(t)  # t is zero off the inner differences
    if relax != 1.0:
        w_new = relax * w_new + (1.0 - relax) * r_hat
    w_new = w_new + _embed_rfftn(corr, f)
    split = jnp.sqrt(split) / nz
    data = problem.data_term_hat(uh)
    obj = data if problem.prior is None else data + problem.prior.value(z1)
    new_mu = balance_penalty(c["k"], mu, split, change) if adapt else mu
    ratio = mu / new_mu
    out = {"z1": z1, "y1": y1 * ratio, "res": jnp.maximum(change, split), "mu": new_mu,
           "obj": obj.real.astype(u.dtype), "k": c["k"] + 1}
    dual = y1 if tv is None else y1 + circular_gradient_t(y2)
    # W is stored with the duals as stored (scaled by the penalty's change)
    out["W"] = w_new if not adapt else w_new - _embed_rfftn(dual * (ratio - 1.0), f)
    if tv is not None:
        # z₁'s pad (the value's) is ur's; W mixes it with TV's split through ∇ᵀ, so with TV
        # the state carries F(ur) itself: û, or with over-relaxation α û + (1 − α) F(z₁,start)
        # where F(z₁,start) = F(ur,start) + F(E(z₁ − ur)start) (one more volume-sized FFT)
        p_new = uh if relax == 1.0 else (
            relax * uh + (1.0 - relax) * (c["P"] + _embed_rfftn(c["d1"], f)))
        out.update(z2=z2, y2=y2 * ratio, P=p_new, d1=z1 - ur)
    if not accelerate:
        return out
    # the combined residual ‖z₁ − hz₁‖² + ‖y₁ − hy₁‖² on the padded grid: z₁ − hz₁ is
    # W − R in the pad and (W − R) + (y₁ − hy₁) on the volume (Parseval for the whole grid)
    d = (z1 - y1) - (hz - hy)
    dy = y1 - hy
    whole = jnp.sum(_rfft_weights(f, u.dtype) * jnp.abs(w_new - r_hat) ** 2)
    comb = whole - jnp.sum(d**2) + jnp.sum((d + dy) ** 2) + jnp.sum(dy**2)
    go, beta, rest = _restart(c, comb, mu != new_mu)
    r_next = jnp.where(go, w_new + beta * (w_new - c["W"]), c["W"])
    if adapt:  # a restart after a new penalty: the previous duals, rescaled
        r_next = r_next - _embed_rfftn(jnp.where(go, 0.0, c["y1"] * (ratio - 1.0)), f)
    out.update(R=r_next, hz1=jnp.where(go, z1 + beta * (z1 - c["z1"]), c["z1"]),
               hy1=jnp.where(go, y1 + beta * (y1 - c["y1"]), c["y1"]) * ratio, **rest)
    return out
