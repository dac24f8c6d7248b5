"""Unsupervised choice of the Wiener ``λ``, exact and in milliseconds for the circulant model
(the Fourier spectra of the kernel and the backprojection).

* Generalised cross-validation (GCV, :func:`gcv_wiener`): gram-wiener's rule
  (:mod:`nlosjax.deconv`, the plan); :mod:`nlosjax.tuning` re-exports it.
* The photon noise's risk (:func:`noise_risk`, :func:`choose_prior_lambda`): the priors'
  ``snr="auto"`` takes the larger of GCV's λ and the one that minimises the Wiener
  solution's estimated error under the capture's Poisson noise, whose spectrum one more
  backprojection (of :func:`poisson_noise_probe`) measures.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .gram import GramOperator

__all__ = ["gcv_wiener", "choose_wiener_lambda", "noise_risk", "choose_prior_lambda",
           "poisson_noise_probe", "is_count_data"]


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


def _classes(G: GramOperator):
    """``(t, w)``: ``t = |f̂|²/max|f̂|²`` per ``rfftn`` coefficient of the padded grid and the
    coefficient's Parseval multiplicity ``w`` (``rfftn`` keeps half the last axis: interior
    frequencies count twice)."""
    k2 = jnp.abs(G.spectrum()) ** 2
    f_last = G.fft_shape[2]
    w = jnp.broadcast_to(jnp.ones(k2.shape[-1], k2.dtype).at[1:(f_last + 1) // 2].set(2.0),
                         k2.shape)
    return k2 / jnp.max(k2), w


def _pool(t, bins, *powers):
    """For each power: its sum over each of ``bins`` log-spaced classes of ``t`` (16 decades)
    and its own weighted mean ``t`` per class (first-order exact in the spread of ``t`` within
    a class); ``bins=None``: every coefficient its own class."""
    if bins is None:
        return [(v.ravel(), t.ravel()) for v in powers]
    lt = jnp.log10(jnp.maximum(t, 1e-16))
    idx = jnp.clip(jnp.floor((lt + 16.0) / 16.0 * bins), 0, bins - 1).astype(jnp.int32).ravel()
    out = []
    for v in powers:
        total = jax.ops.segment_sum(v.ravel(), idx, num_segments=bins)
        mean_t = jax.ops.segment_sum((v * t).ravel(), idx, num_segments=bins)
        out.append((total, mean_t / jnp.maximum(total, jnp.finfo(total.dtype).tiny)))
    return out


@eqx.filter_jit
def _gcv_scores(G, b, lams, bins):
    t, w = _classes(G)
    bh2 = jnp.abs(jnp.fft.rfftn(G._embed(b))) ** 2
    n = float(np.prod(G.fft_shape))
    (P, t_p), (W, t_w) = _pool(t, bins, w * bh2, w)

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


# -- the photon noise's rule (gram-fista / gram-admm's snr="auto") ----------------------------
def is_count_data(data):
    """Whether ``data`` look like photon counts (every value finite, ≥ 0 and an integer):
    what the Poisson noise rule assumes. A boolean array (traceable: a plan decides it inside
    its apply, so one plan serves counts and other data alike)."""
    return jnp.all(jnp.isfinite(data) & (data >= 0) & (data == jnp.round(data)))


def poisson_noise_probe(data, seed: int = 0):
    """``s·√max(y, 0)`` with fixed random signs ``s = ±1``: transients whose backprojection
    has, in expectation, the power spectrum of the backprojected photon noise (Poisson counts
    ``y`` have variance ``y``; independent signs keep only each bin's own variance). Pure
    (the same signs every call)."""
    s = jax.random.rademacher(jax.random.PRNGKey(seed), data.shape, data.dtype)
    return s * jnp.sqrt(jnp.maximum(data, 0))


def noise_risk(G: GramOperator, b, noise, lams, *, boundary: str = "edge", taper: float = 0.5,
               bins: int | None = 4096):
    """The expected squared error of the Wiener solution under the photon noise, estimated
    for each ``λ`` in ``lams`` up to a constant that does not depend on ``λ``.

    With ``t = |f̂|²/max|f̂|²`` and ``P``, ``N`` the powers of the (extended, as the solve
    extends it: ``boundary``, ``taper``) backprojection ``b`` and of the backprojected noise
    ``noise`` (:func:`poisson_noise_probe`'s backprojection) at one frequency, the Wiener
    estimate ``x̂ = f̂* b̂/(|f̂|² + λ max|f̂|²)`` errs by its bias ``λ/(t + λ)·ρ̂`` and its noise
    ``f̂* n̂/(…)``; with ``(P − N)/(t max|f̂|²)`` the unbiased estimate of ``|ρ̂|²``::

        R(λ) = Σ (λ/(t + λ))² (P − N)/t + t N/(t + λ)²          (÷ max|f̂|²)
             = Σ 2N/(t + λ) − (t + 2λ)/(t + λ)² P + const

    (the second form drops the λ-free ``Σ (P − N)/t``, which is enormous where ``t`` is
    tiny: in it, those frequencies weigh ``P`` and ``N`` and stay finite); its expectation is
    ``max|f̂|²·N_fft·E‖x̂_λ − ρ‖²`` plus that constant where the circulant model is exact
    (tested). It is the photon noise's risk in the reconstruction's domain, not the data's:
    unlike GCV (whose λ on the simulations of ``benchmarks/bench_priors.py`` does not move
    between 10⁴ and 10⁶ photons: the Gram model's own misfit sets it) it grows as the
    photons fall. Frequencies pooled
    into ``bins`` classes of ``t`` as in :func:`gcv_wiener` (``None``: exact sums).

    Parameters
    ----------
    G : GramOperator
    b, noise : (n_x, n_y, n_z) arrays
        The backprojection, and the backprojection of :func:`poisson_noise_probe`.
    lams : (n_λ,) array
        Relative regularisation weights.

    Returns
    -------
    (n_λ,) array
    """
    return _noise_risk(G, b, noise, jnp.asarray(lams), boundary, float(taper), bins)


@eqx.filter_jit
def _noise_risk(G, b, noise, lams, boundary, taper, bins):
    t, w = _classes(G)
    p = jnp.abs(jnp.fft.rfftn(G.extend(b.astype(t.dtype), boundary, taper))) ** 2
    q = jnp.abs(jnp.fft.rfftn(G.extend(noise.astype(t.dtype), boundary, taper))) ** 2
    (P, t_p), (Q, t_q) = _pool(t, bins, w * p, w * q)

    def one(lam):
        return jnp.sum(2 * Q / (t_q + lam)) - jnp.sum((t_p + 2 * lam) / (t_p + lam) ** 2 * P)

    return jax.lax.map(one, lams)


def choose_prior_lambda(G: GramOperator, b, noise, *, boundary: str = "edge",
                        taper: float = 0.5, gcv_scale: float = 1.0, lams=None):
    """``(λ, λ_gcv, λ_noise)``: the priors' Tikhonov weight of ``snr="auto"``, the larger of
    ``gcv_scale`` × GCV's λ (:func:`choose_wiener_lambda`: the Gram model's misfit) and the
    λ of ``lams`` (default 10⁻⁸ … 10⁰, 33 values) that minimises :func:`noise_risk` (the
    photon noise). Each rule alone misses what the other sees: GCV is blind to the photon
    budget, the risk to the model's misfit (on well-lit captures its minimum is the ladder's
    lowest rung)."""
    lams = jnp.logspace(-8, 0, 33) if lams is None else jnp.asarray(lams)
    lam_gcv = choose_wiener_lambda(G, b, lams)[0] * gcv_scale
    lam_noise = lams[jnp.argmin(noise_risk(G, b, noise, lams, boundary=boundary, taper=taper))]
    return jnp.maximum(lam_gcv, lam_noise), lam_gcv, lam_noise
