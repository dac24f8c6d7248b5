"""Unsupervised choice of the Wiener ``λ`` by generalised cross-validation (GCV), exact and
in milliseconds for the circulant model (the Fourier spectra of the kernel and the
backprojection). Core: gram-wiener's rule (:mod:`nlosjax.deconv`, the plan) uses it;
:mod:`nlosjax.tuning` re-exports it beside the tuning that needs the plan.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .gram import GramOperator

__all__ = ["gcv_wiener", "choose_wiener_lambda"]


def gcv_wiener(G: GramOperator, b, lams, *, bins: int | None = 4096):
    """Generalised cross-validation score of the Wiener filter for each ``λ`` in ``lams``.

    For the circulant model ``b̃ ≈ C u`` the influence matrix is diagonal in Fourier,
    ``h = |f̂|²/(|f̂|² + λ)``, so ``GCV(λ) = N‖(1 − h) b̂‖² / (Σ(1 − h))²`` exactly (Parseval).
    Needs no ground truth: use it on real data. ``λ`` relative to ``max|f̂|²``.

    Both sums depend on a frequency only through ``t = |f̂|²/max|f̂|²``, so with ``bins`` the
    frequencies are pooled once into ``bins`` log-spaced classes of ``t`` (16 decades; each
    class keeps its weighted mean ``t``) and every ``λ`` then costs ``O(bins)`` instead of a
    pass over the spectrum. The pooled score differs from the exact one by the spread of
    ``λ/(t + λ)`` within a class (< 0.9 % of ``t``, to second order with the class means):
    ~1e-6 relative, measured in the tests. ``bins=None`` evaluates the exact sums.

    Parameters
    ----------
    G : GramOperator
    b : (n_x, n_y, n_z) array
        The backprojection.
    lams : (n_λ,) array
        Relative regularisation weights.
    bins : int or None
        Number of classes of ``t`` (default 4096), or None for the exact sums.

    Returns
    -------
    (n_λ,) array
    """
    return _gcv_scores(G, b, jnp.asarray(lams), bins)


@eqx.filter_jit
def _gcv_scores(G, b, lams, bins):
    k2 = jnp.abs(G.spectrum()) ** 2
    t = k2 / jnp.max(k2)
    bh2 = jnp.abs(jnp.fft.rfftn(G._embed(b))) ** 2
    # rfftn keeps half the last axis: interior frequencies count twice
    f_last = G.fft_shape[2]
    w = jnp.broadcast_to(jnp.ones(k2.shape[-1], k2.dtype).at[1:(f_last + 1) // 2].set(2.0),
                         k2.shape)
    n = float(np.prod(G.fft_shape))
    p = w * bh2
    if bins is None:
        t_p, t_w, P, W = t, t, p, w
    else:
        lt = jnp.log10(jnp.maximum(t, 1e-16))
        idx = jnp.clip(jnp.floor((lt + 16.0) / 16.0 * bins), 0, bins - 1).astype(jnp.int32)
        idx = idx.ravel()

        def pool(v):
            return jax.ops.segment_sum(v.ravel(), idx, num_segments=bins)

        W, P = pool(w), pool(p)
        t_w = pool(w * t) / jnp.maximum(W, jnp.finfo(W.dtype).tiny)
        t_p = pool(p * t) / jnp.maximum(P, jnp.finfo(P.dtype).tiny)

    def one(lam):
        num = jnp.sum(P * (lam / (t_p + lam)) ** 2) / n
        den = (jnp.sum(W * (lam / (t_w + lam))) / n) ** 2
        return num / den

    # one λ at a time (vmapped, XLA kept every λ's terms alive at once)
    return jax.lax.map(one, lams)


def choose_wiener_lambda(G: GramOperator, b, lams=None):
    """The ``λ`` of ``lams`` (default 10⁻⁸ … 10⁰, 33 values) with the smallest GCV score."""
    lams = jnp.logspace(-8, 0, 33) if lams is None else jnp.asarray(lams)
    scores = gcv_wiener(G, b, lams)
    return lams[jnp.argmin(scores)], scores
