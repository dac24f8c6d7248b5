"""gram-cg on the confocal 64×64 bare-point scan into 64³ (issue 14's target: warm ≤ 3× LCT warm,
converged at its default rtol), beside LCT and gram-wiener, all warm (another capture of the
same geometry), measured in one run.

Also times one Gram application (``G ρ`` and ``Gᵀ y``) on the grid it runs on now
(``apply_shape``: the smallest on which the cropped convolution is exact) against the
circulant grid of the Fourier solves (``fft_shape``), with the same kernel.

Run:  python benchmarks/bench_gram_cg.py
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_plan import bare_points  # benchmarks/ is the script's folder

import nlosjax as nj
from nlosjax._platform import describe
from nlosjax.kernels import sampled_kernel


def _timed(fn, *args, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return out, best


def _conv_on(G, shape):
    """``Gᵀ G ρ``'s two convolutions on a periodic grid of ``shape`` (zero-padded)."""
    k = jnp.fft.irfftn(G.apply_hat, s=G.apply_shape)[tuple(slice(0, s) for s in G.kernel_shape)]
    kh = jnp.fft.rfftn(k, s=shape)

    def run(x):
        pad = [(0, f - n) for f, n in zip(shape, x.shape, strict=True)]
        y = jnp.fft.irfftn(jnp.fft.rfftn(jnp.pad(x, pad)) * kh, s=shape)
        return jnp.fft.irfftn(jnp.fft.rfftn(y) * jnp.conj(kh), s=shape)[:x.shape[0], :x.shape[1],
                                                                          :x.shape[2]]
    return jax.jit(run)


def main():
    print(describe())
    m, grid = bare_points()
    rng = np.random.default_rng(1)
    d = np.asarray(m.data, np.float64)
    m = m.with_data(rng.poisson(d / d.max() * 200 + 0.5).astype(np.float32))
    other = m.with_data(rng.poisson(np.asarray(m.data)).astype(np.float32))
    rows = {}
    nj.reconstruct(m, grid, "lct")
    _, rows["lct"] = _timed(lambda mm: nj.reconstruct(mm, grid, "lct").albedo, other)
    for method in ("gram-wiener", "gram-cg"):
        p = nj.plan(m, grid, method)
        p(m)
        (x, aux), rows[method] = _timed(p.apply_with_info, other.data, other.time.t0,
                                        other.scan)
        if method == "gram-cg":
            print(f"gram-cg: {int(aux['iterations'])} LSMR steps, converged "
                  f"{bool(aux['converged'])}, relative residual "
                  f"{float(aux['relative_residual']):.3g} (rtol {p.options['rtol']})")
    for k, v in rows.items():
        print(f"  {k:12s} warm {v:7.3f} s  ({v / rows['lct']:5.2f}× LCT)")
    k = sampled_kernel(m.scan, m.time, grid, falloff=True)
    G = k.operator(grid, dtype=jnp.float32)
    x = jnp.asarray(rng.standard_normal(grid.shape), jnp.float32)
    _, t_apply = _timed(jax.jit(lambda v: G.adjoint(G(v))), x)
    _, t_circ = _timed(_conv_on(G, G.fft_shape), x)
    print(f"  GᵀG ρ on apply_shape {G.apply_shape}: {t_apply:.4f} s; on fft_shape "
          f"{G.fft_shape}: {t_circ:.4f} s ({t_circ / t_apply:.2f}×)")


if __name__ == "__main__":
    main()
