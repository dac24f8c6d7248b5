"""Priors Γ(ρ) for regularised reconstruction (paper P3): values and proximal operators.

Every prior is an immutable pytree with ``value(x)`` and ``prox(v, t)`` =
``argmin_x ½‖x − v‖² + t·Γ(x)``. The separable ones (non-negativity, (non-negative) L1, box,
support) have closed-form proxes and combine exactly in a :class:`Sum` (for 1-D convex terms,
the prox of a function plus an interval indicator is the projection of its prox). Total
variation has no closed form: its prox (alone or with separable terms) is computed by the
fast gradient projection on the dual (Beck & Teboulle 2009, FGP) with a fixed number of
iterations, so it is jit- and grad-friendly.

Weights (``weight`` fields) are ordinary array fields, so ``jax.grad`` reaches them (tuning).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["Prior", "NonNeg", "L1", "Box", "Support", "TV", "Sum", "gradient3", "divergence3",
           "make_prior"]


def gradient3(x):
    """Forward differences along x, y, z with a zero last difference (Neumann): (3, ...)."""
    dx = jnp.concatenate([x[1:] - x[:-1], jnp.zeros_like(x[:1])], axis=0)
    dy = jnp.concatenate([x[:, 1:] - x[:, :-1], jnp.zeros_like(x[:, :1])], axis=1)
    dz = jnp.concatenate([x[:, :, 1:] - x[:, :, :-1], jnp.zeros_like(x[:, :, :1])], axis=2)
    return jnp.stack([dx, dy, dz])


def divergence3(p):
    """Negative adjoint of :func:`gradient3`: ``<gradient3(x), p> = −<x, divergence3(p)>``."""
    def div(q, axis):
        n = q.shape[axis]
        if n == 1:
            return jnp.zeros_like(q)
        first = jax.lax.slice_in_dim(q, 0, 1, axis=axis)
        mid = (jax.lax.slice_in_dim(q, 1, n - 1, axis=axis)
               - jax.lax.slice_in_dim(q, 0, n - 2, axis=axis))
        last = -jax.lax.slice_in_dim(q, n - 2, n - 1, axis=axis)
        return jnp.concatenate([first, mid, last], axis=axis)

    return div(p[0], 0) + div(p[1], 1) + div(p[2], 2)


class Prior(eqx.Module):
    """A convex prior with a value and a proximal operator (abstract)."""

    def value(self, x):
        raise NotImplementedError

    def prox(self, v, t):
        raise NotImplementedError

    @property
    def separable(self) -> bool:
        return True


class NonNeg(Prior):
    """Indicator of ``x ≥ 0``."""

    def value(self, x):
        # the indicator's value: 0 when feasible (up to rounding), +inf otherwise
        return jnp.where(jnp.all(x >= -1e-12 * (1 + jnp.max(jnp.abs(x)))), 0.0, jnp.inf)

    def prox(self, v, t):
        return jnp.maximum(v, 0.0)


class L1(Prior):
    """``weight · ‖x‖₁`` (``nonneg=True``: plus the indicator of ``x ≥ 0``)."""

    weight: Float[Array, ""]
    nonneg: bool = eqx.field(static=True, default=False)

    def __init__(self, weight, nonneg: bool = False):
        self.weight = jnp.asarray(weight)
        self.nonneg = bool(nonneg)

    def value(self, x):
        v = self.weight * jnp.sum(jnp.abs(x))
        return v + NonNeg().value(x) if self.nonneg else v

    def prox(self, v, t):
        k = jnp.asarray(t * self.weight, v.dtype)  # weights are float64 under x64: keep v's dtype
        if self.nonneg:
            return jnp.maximum(v - k, 0.0)
        return jnp.sign(v) * jnp.maximum(jnp.abs(v) - k, 0.0)


class Box(Prior):
    """Indicator of ``lo ≤ x ≤ hi``."""

    lo: Float[Array, ""]
    hi: Float[Array, ""]

    def __init__(self, lo=0.0, hi=1.0):
        self.lo, self.hi = jnp.asarray(lo), jnp.asarray(hi)

    def value(self, x):
        tol = 1e-12 * (1 + jnp.max(jnp.abs(x)))
        return jnp.where(jnp.all((x >= self.lo - tol) & (x <= self.hi + tol)), 0.0, jnp.inf)

    def prox(self, v, t):
        return jnp.clip(v, self.lo.astype(v.dtype), self.hi.astype(v.dtype))


class Support(Prior):
    """Indicator of ``x = 0`` outside a boolean ``mask`` (the known support)."""

    mask: Array

    def __init__(self, mask):
        self.mask = jnp.asarray(mask, bool)

    def value(self, x):
        return jnp.where(jnp.all(jnp.where(self.mask, True, x == 0)), 0.0, jnp.inf)

    def prox(self, v, t):
        return jnp.where(self.mask, v, 0.0)


class TV(Prior):
    """3-D total variation ``weight · Σ ‖∇x‖`` (isotropic: 2-norm over the 3 differences;
    anisotropic: 1-norm).

    ``prox`` runs ``iterations`` steps of FGP on the dual; ``inner`` (a separable prior or
    ``None``) is folded into the same prox exactly (its prox is the FGP's primal map).
    """

    weight: Float[Array, ""]
    isotropic: bool = eqx.field(static=True, default=True)
    iterations: int = eqx.field(static=True, default=50)

    def __init__(self, weight, isotropic: bool = True, iterations: int = 50):
        self.weight = jnp.asarray(weight)
        self.isotropic = bool(isotropic)
        self.iterations = int(iterations)

    @property
    def separable(self) -> bool:
        return False

    def value(self, x):
        g = gradient3(x)
        if self.isotropic:
            return self.weight * jnp.sum(jnp.sqrt(jnp.sum(g**2, axis=0)))
        return self.weight * jnp.sum(jnp.abs(g))

    def _project(self, p):
        if self.isotropic:
            n = jnp.sqrt(jnp.sum(p**2, axis=0, keepdims=True))
            return p / jnp.maximum(n, 1.0)
        return jnp.clip(p, -1.0, 1.0)

    def prox(self, v, t, inner: Prior | None = None):
        lam = jnp.asarray(t * self.weight, v.dtype)
        primal = (lambda y: y) if inner is None else (lambda y: inner.prox(y, t))
        # FGP: dual variable p with |p| ≤ 1, x(p) = P(v + λ div p); step 1/(12 λ) (‖∇‖² ≤ 12)
        safe = jnp.where(lam > 0, lam, 1.0)

        def body(_, state):
            p, q, s = state
            x = primal(v + safe * divergence3(q))
            p_new = self._project(q + gradient3(x) / (12.0 * safe))
            s_new = (1.0 + jnp.sqrt(1.0 + 4.0 * s**2)) / 2.0
            q_new = p_new + ((s - 1.0) / s_new) * (p_new - p)
            return p_new, q_new, s_new

        p0 = jnp.zeros((3,) + v.shape, v.dtype)
        p, _, _ = jax.lax.fori_loop(0, self.iterations, body, (p0, p0, jnp.asarray(1.0, v.dtype)))
        x = primal(v + safe * divergence3(p))
        return jnp.where(lam > 0, x, primal(v))


class Sum(Prior):
    """A sum of priors. Separable terms combine exactly; at most one TV term is allowed, and
    the separable terms are folded into its FGP prox."""

    terms: tuple

    def __init__(self, *terms):
        flat = []
        for t in terms:
            flat.extend(t.terms if isinstance(t, Sum) else [t])
        if sum(not t.separable for t in flat) > 1:
            raise ValueError("priors: at most one total-variation term in a Sum")
        self.terms = tuple(flat)

    @property
    def separable(self) -> bool:
        return all(t.separable for t in self.terms)

    def value(self, x):
        return sum((t.value(x) for t in self.terms), jnp.asarray(0.0, x.dtype))

    def _separable_prox(self, v, t):
        # order: the one non-indicator term (L1) first, then the interval projections
        seps = [p for p in self.terms if p.separable]
        shrink = [p for p in seps if isinstance(p, L1)]
        proj = [p for p in seps if not isinstance(p, L1)]
        if len(shrink) > 1:
            w = sum(p.weight for p in shrink)
            shrink = [L1(w, nonneg=any(p.nonneg for p in shrink))]
        for p in shrink + proj:
            v = p.prox(v, t)
        return v

    def prox(self, v, t):
        tv = [p for p in self.terms if not p.separable]
        if not tv:
            return self._separable_prox(v, t)
        seps = [p for p in self.terms if p.separable]
        return tv[0].prox(v, t, inner=Sum(*seps) if seps else None)


def make_prior(*, nonneg: bool = True, l1: float = 0.0, tv: float = 0.0,
               tv_isotropic: bool = True, tv_iterations: int = 50, box=None, support=None
               ) -> Prior | None:
    """The prior ``ι≥0 + l1·‖x‖₁ + tv·TV(x) (+ box, support)`` from keyword weights."""
    terms: list[Prior] = []
    for name, w in (("l1", l1), ("tv", tv)):
        if not (isinstance(w, jax.Array) or float(w) >= 0):
            raise ValueError(f"{name}: expected a non-negative weight, got {w}")
    if nonneg:
        terms.append(NonNeg())
    if isinstance(l1, jax.Array) or float(l1) > 0:
        terms.append(L1(l1))
    if isinstance(tv, jax.Array) or float(tv) > 0:
        terms.append(TV(tv, isotropic=tv_isotropic, iterations=tv_iterations))
    if box is not None:
        terms.append(Box(*box))
    if support is not None:
        terms.append(Support(support))
    if not terms:
        return None
    return terms[0] if len(terms) == 1 else Sum(*terms)
