"""Paper Fig. 3: the Gram kernel, its (Wiener) inverse and the Laplacian of FBP, as numbers.

For the setups of ``benchmarks/bench_gram.py`` (confocal 64×64 scan of a 0.5 m wall with 8 ps
bins into 64³ voxels; 5D 16²×16² with 16 ps bins into 32³ voxels, both over the box
[-0.15, 0.15]² × [0.2, 0.5] m) it takes the sampled kernel ``f`` of the alternative Gram
``(A>0)ᵀA`` (``nlosjax.kernels.sampled_kernel``, 27 PSFs, rank 1, cached on disk under
``$NLOSJAX_CACHE``), computes its Wiener inverse

    ĝ = conj(f̂) / (|f̂|² + λ·max|f̂|²)     on the FFT grid ``gram-wiener`` uses,

with ``λ`` by the rule of ``gram-wiener`` (GCV on the backprojection of the simulated S scene of
bench_gram; ``--lam`` fixes it), and prints 1-D slices through the centre along x, y and z of

* the kernel (normalised to its centre value),
* the inverse kernel (normalised to its centre value),
* the 7-point negated Laplacian stencil of FBP (centre 6, face neighbours −1, voxel units)
  scaled by the least-squares factor ``α = <g, L>/<L, L>``, in the inverse kernel's units,

then the similarity of ``g`` with ``αL``: the normalised correlation over the 3×3×3 and the
5×5×5 neighbourhood of the centre, and the share of ``g``'s energy (Σg² over the whole FFT grid)
outside the 3×3×3 stencil. The inverse ``g`` deconvolves ``f`` only; the depth weight ``z^-q``
of the Gram is a separate diagonal factor.

The scale point (paper §4.1): it repeats everything on the same box at half the resolution
(voxels twice as large) and prints, in millimetres, the half-width at half maximum of the
inverse kernel's central peak and the RMS distance of its side lobes (everything but the centre
voxel) beside the same figures of the Laplacian, which are fixed fractions of a voxel (0.43 and
0.58). Both with the GCV λ of each grid and with one λ held fixed (``--scale-lam``). Read the
side-lobe radius with care: the inverse's weak tails reach across the whole kernel support
(twice the box, fixed in mm), so the box bounds that radius as much as the physics does.

Outputs: the tables on stdout, and with ``--out DIR`` ``DIR/fig3_<setup>.png`` (three slice
plots, both resolutions; written atomically). Cold kernel cache: the half-resolution kernels
take about a minute each on 2 cores; reruns take seconds plus the simulation.

Run:  python benchmarks/fig3_inverse_kernel.py [--setups confocal,5d] [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

AXES = "xyz"


# ---------------------------------------------------------------------------------------------
# the numbers (pure numpy; tests/test_fig3.py calls these)
# ---------------------------------------------------------------------------------------------
def inverse_kernel(kernel, fft_shape, lam):
    """Wiener inverse of ``kernel`` (centre at ``shape // 2``) on the periodic ``fft_shape``.

    Returns ``(g, centre)``: ``g`` on ``fft_shape`` with its centre (the kernel centre's
    image) at index ``centre = fft_shape // 2``; ``λ`` relative to ``max |f̂|²`` as in
    :meth:`nlosjax.gram.GramOperator.wiener`.
    """
    f = np.asarray(kernel, np.float64)
    shape = tuple(int(s) for s in fft_shape)
    if any(s < k for s, k in zip(shape, f.shape, strict=True)):
        raise ValueError(f"fft_shape {shape} is smaller than the kernel {f.shape}")
    pad = np.zeros(shape)
    pad[:f.shape[0], :f.shape[1], :f.shape[2]] = f
    pad = np.roll(pad, [-(k // 2) for k in f.shape], axis=(0, 1, 2))  # centre -> origin
    F = np.fft.rfftn(pad)
    k2 = np.abs(F) ** 2
    g = np.fft.irfftn(np.conj(F) / (k2 + float(lam) * k2.max()), s=shape, axes=(0, 1, 2))
    return np.fft.fftshift(g), tuple(s // 2 for s in shape)


def laplacian_stencil(shape, centre):
    """Negated 7-point Laplacian in voxel units (+6 centre, −1 on the six face neighbours)."""
    L = np.zeros(shape)
    c = tuple(centre)
    L[c] = 6.0
    for a in range(3):
        for s in (-1, 1):
            i = list(c)
            i[a] += s
            L[tuple(i)] = -1.0
    return L


def ls_scale(g, L):
    """Least-squares ``α = argmin ‖g − αL‖²``."""
    return float(np.vdot(g, L) / np.vdot(L, L))


def _box(vol, centre, r):
    return vol[tuple(slice(c - r, c + r + 1) for c in centre)]


def _corr(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def similarity(g, centre):
    """Similarity of ``g`` with the Laplacian stencil ``L`` around ``centre``.

    ``corr_3``, ``corr_5``: normalised correlation of ``g`` and ``L`` over the 3×3×3 and 5×5×5
    boxes (dominated by the two centres); ``offcorr_3``, ``offcorr_5``: the same with the centre
    voxel left out (the shape of the side lobes alone: +1 when they are the Laplacian's, six
    equal negative face neighbours and nothing else); ``energy_outside_3``: share of ``Σg²``
    outside the 3×3×3 box; ``alpha``: the least-squares scale of ``L``.
    """
    L = laplacian_stencil(g.shape, centre)
    out = {}
    for r in (1, 2):
        a, b = _box(g, centre, r).copy(), _box(L, centre, r).copy()
        out[f"corr_{2 * r + 1}"] = _corr(a, b)
        a[(r,) * 3] = b[(r,) * 3] = 0.0
        out[f"offcorr_{2 * r + 1}"] = _corr(a, b)
    e = float(np.sum(g**2))
    out["energy_outside_3"] = 1.0 - float(np.sum(_box(g, centre, 1) ** 2)) / e
    out["alpha"] = ls_scale(g, L)
    return out


def axis_slice(vol, centre, axis):
    """The 1-D slice of ``vol`` through ``centre`` along ``axis``: (offsets in voxels, values)."""
    idx = list(centre)
    idx[axis] = slice(None)
    v = np.asarray(vol[tuple(idx)], np.float64)
    return np.arange(v.size) - centre[axis], v


def half_width(offsets, values, level=0.5):
    """Distance from the centre (offset 0) to where the slice first falls below ``level`` × its
    centre value, linearly interpolated, mean of both sides (units of ``offsets``); the
    half-width at half maximum for ``level = 0.5``."""
    offsets, values = np.asarray(offsets, np.float64), np.asarray(values, np.float64)
    c = int(np.argmin(np.abs(offsets)))
    v = values / values[c]
    out = []
    for step in (-1, 1):
        d, i = np.nan, c
        while 0 <= i + step < len(v):
            j = i + step
            if v[j] < level:
                t = (v[i] - level) / (v[i] - v[j])
                d = abs(offsets[i] + t * (offsets[j] - offsets[i]) - offsets[c])
                break
            i = j
        out.append(d)
    return float(np.nanmean(out))


def sidelobe_radius(g, centre, voxel):
    """Per-axis RMS distance of the off-centre part of ``g``: ``√(Σ x_a² g² / Σ g²)`` over every
    voxel but the centre, ``x_a`` the offset along axis ``a`` in the units of ``voxel`` (for the
    7-point Laplacian it is ``√(1/3)`` voxel on each axis)."""
    idx = np.indices(g.shape).reshape(3, -1).T - np.asarray(centre)
    w = np.asarray(g, np.float64).ravel() ** 2
    off = np.any(idx != 0, axis=1)
    w, idx = w[off], idx[off]
    return tuple(float(np.sqrt(np.sum((idx[:, a] * voxel[a]) ** 2 * w) / np.sum(w)))
                 for a in range(3))


def analyse(kernel, fft_shape, lam, voxel_mm):
    """Everything the figure needs for one kernel: slices, similarity, widths (mm)."""
    g, c = inverse_kernel(kernel, fft_shape, lam)
    f = np.asarray(kernel, np.float64)
    fc = tuple(k // 2 for k in f.shape)
    sim = similarity(g, c)
    L = sim["alpha"] * laplacian_stencil(g.shape, c)
    res = {"g": g, "centre": c, "sim": sim, "slices": {}, "hwhm_mm": {}, "voxel_mm": voxel_mm,
           "sidelobe_mm": dict(zip(AXES, sidelobe_radius(g, c, voxel_mm), strict=True)),
           "lap_hwhm_mm": {}, "lap_sidelobe_mm": dict(zip(AXES, sidelobe_radius(
               laplacian_stencil((5, 5, 5), (2, 2, 2)), (2, 2, 2), voxel_mm), strict=True))}
    for a in range(3):
        off_k, kv = axis_slice(f, fc, a)
        off, gv = axis_slice(g, c, a)
        _, lv = axis_slice(L, c, a)
        res["slices"][AXES[a]] = {"kernel": (off_k, kv / kv[fc[a]]),
                                  "inverse": (off, gv / g[c]), "laplacian": (off, lv / g[c])}
        res["hwhm_mm"][AXES[a]] = half_width(off, gv) * voxel_mm[a]
        res["lap_hwhm_mm"][AXES[a]] = half_width(off, lv) * voxel_mm[a]
    return res


# ---------------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------------
def kernel_and_lambda(meas, grid, lam=None):
    """The sampled kernel and the ``gram-wiener`` λ (GCV on the backprojection) for ``grid``."""
    import jax.numpy as jnp

    import nlosjax as nj
    from nlosjax.deconv import gram_backprojection, gram_kernel
    from nlosjax.tuning import choose_wiener_lambda

    m = meas.crop_time(*nj.reachable_bins(meas.scan, meas.time, grid))
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    t0 = time.perf_counter()
    k = gram_kernel(m, grid, "sampled", falloff=False, interp="linear")
    t_kernel = time.perf_counter() - t0
    G = k.operator(grid, dtype=jnp.float32)
    if lam is None:
        bp, _ = gram_backprojection(m, grid, falloff=False, interp="linear", pair_chunk=None,
                                    timer=lambda _name, fn, *a, **kw: fn(*a, **kw))
        lam = float(choose_wiener_lambda(G, jnp.asarray(bp, jnp.float32))[0])
    return k, G.fft_shape, float(lam), t_kernel


def slice_table(res, radius):
    h = res["voxel_mm"]
    head = f"{'off':>4} |" + "|".join(
        f"{a + ' mm':>8}{'kernel':>8}{'inverse':>9}{'α·lap':>8} " for a in AXES)
    lines = [head, "-" * len(head)]
    for o in range(-radius, radius + 1):
        row = f"{o:>4} |"
        for a in range(3):
            s = res["slices"][AXES[a]]
            ok, kv = s["kernel"]
            og, gv = s["inverse"]
            _, lv = s["laplacian"]
            k = kv[ok == o]
            g = gv[og == o]
            lap = lv[og == o]
            k, g, lap = (v[0] if v.size else np.nan for v in (k, g, lap))
            row += f"{o * h[a]:>8.1f}{k:>8.3f}{g:>9.3f}{lap:>8.3f} |"
        lines.append(row.rstrip("|"))
    return "\n".join(lines)


def similarity_line(res):
    s = res["sim"]
    c = res["centre"]
    sign = "+" if res["g"][c] > 0 else "-"
    nb = " ".join(f"{v:+.3f}" for i, a in enumerate(AXES) for v in
                  (res["slices"][a]["inverse"][1][c[i] - 1],
                   res["slices"][a]["inverse"][1][c[i] + 1]))
    return (f"inverse vs Laplacian: corr 3x3x3 {s['corr_3']:.3f}, 5x5x5 {s['corr_5']:.3f}; "
            f"without the centre voxel {s['offcorr_3']:+.3f}, {s['offcorr_5']:+.3f}; energy "
            f"outside 3x3x3 {100 * s['energy_outside_3']:.1f} %\n"
            f"centre {sign}; face neighbours / centre (x-, x+, y-, y+, z-, z+): {nb} "
            f"(Laplacian: -0.167 each)")


def plot(path, title, results):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from nlosjax._atomic import atomic_path

    fig = Figure(figsize=(13, 6.4))
    FigureCanvasAgg(fig)
    full = results[0]
    span = 10 * max(full["voxel_mm"])
    styles = [("-", "o"), ("--", "s")]
    for row in range(2):  # full range, then zoomed on the side lobes
        for a in range(3):
            ax = fig.add_subplot(2, 3, 3 * row + a + 1)
            for res, (ls, mk) in zip(results, styles, strict=False):
                h = res["voxel_mm"][a]
                s = res["slices"][AXES[a]]
                tag = f"{h:.1f} mm voxels"
                ok, kv = s["kernel"]
                og, gv = s["inverse"]
                _, lv = s["laplacian"]
                keep = np.abs(og * h) <= span
                if res is full:
                    sel = np.abs(ok * h) <= span
                    ax.plot(ok[sel] * h, kv[sel], "C0" + ls, lw=1.2, label=f"kernel ({tag})")
                ax.plot(og[keep] * h, gv[keep], "C1" + ls, lw=1.2,
                        label=f"inverse kernel ({tag})")
                near = np.abs(og) <= 2
                ax.plot(og[near] * h, lv[near], "k" + ls, marker=mk, ms=3, lw=0.8,
                        label=f"α·Laplacian ({tag})")
            ax.axhline(0.0, color="0.7", lw=0.6)
            if row == 0:
                ax.set_title(f"slice along {AXES[a]}, normalised to the centre", fontsize=9)
                if a == 0:
                    ax.legend(fontsize=6)
            else:
                ax.set_ylim(-0.2, 0.3)
                ax.set_title(f"along {AXES[a]}, zoomed on the side lobes", fontsize=9)
                ax.set_xlabel(f"offset along {AXES[a]} (mm)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def scale_table(name, rows):
    """Widths (mm) of the inverse kernel and the Laplacian per resolution and λ rule."""
    lines = [f"\nscale (paper §4.1), {name}: widths in mm of the inverse kernel (inv) and the "
             "7-point Laplacian (lap), per axis x/y/z",
             "  HWHM: half-width at half maximum of the central peak (1-D slice); side-lobe RMS:"
             " RMS distance of everything but the centre voxel (3-D)"]
    head = f"{'λ':<14}{'voxel':>7} |" + f"{'HWHM inv':>20}{'lap':>6} |" + \
        f"{'side-lobe RMS inv':>21}{'lap':>6}"
    lines += [head, "-" * len(head)]

    def fmt(d):
        return "/".join(f"{d[a]:.1f}" for a in AXES)

    for label, results in rows:
        for res in results:
            lines.append(f"{label:<14}{res['voxel_mm'][0]:>7.2f} |{fmt(res['hwhm_mm']):>20}"
                         f"{res['lap_hwhm_mm']['x']:>6.1f} |{fmt(res['sidelobe_mm']):>21}"
                         f"{res['lap_sidelobe_mm']['x']:>6.1f}")
        lo, hi = results

        def ratio(key, lo=lo, hi=hi):
            return "/".join(f"{hi[key][a] / lo[key][a]:.2f}" for a in AXES)

        lines.append(f"{'  coarse/fine':<14}{hi['voxel_mm'][0] / lo['voxel_mm'][0]:>7.2f} |"
                     f"{ratio('hwhm_mm'):>20}"
                     f"{hi['lap_hwhm_mm']['x'] / lo['lap_hwhm_mm']['x']:>6.2f} |"
                     f"{ratio('sidelobe_mm'):>21}"
                     f"{hi['lap_sidelobe_mm']['x'] / lo['lap_sidelobe_mm']['x']:>6.2f}")
    return "\n".join(lines)


def run_setup(name, args):
    import bench_gram as bg

    import nlosjax as nj
    from nlosjax.simulate import SpadNoise, simulate_measurement

    scan, t, grid = bg.setup(name, args.quick)
    t0 = time.perf_counter()
    meas = simulate_measurement(scan, t, bg.scene("s"), 50_000, seed=0,
                                noise=SpadNoise(photons=args.photons, dark=0.01, ambient=0.01,
                                                jitter_sigma=0.004))
    print(f"\n== {name}: {scan.n_pairs} pairs, {t.n_bins} bins of "
          f"{float(t.bin_width) * 1e3:.2f} mm path; S scene simulated in "
          f"{time.perf_counter() - t0:.1f} s (for the GCV λ)")
    results, fixed = [], []
    rule = "fixed" if args.lam is not None else "GCV"
    for factor in (1, 2):
        shape = tuple(max(2, s // factor) for s in grid.shape)
        g_r = nj.VolumeGrid(grid.lo, grid.hi, shape)
        k, fft_shape, lam, t_kernel = kernel_and_lambda(meas, g_r, args.lam)
        h_mm = tuple(float(v) * 1e3 for v in np.asarray(g_r.voxel_size))
        res = analyse(k.values, fft_shape, lam, h_mm)
        res.update(shape=shape, lam=lam, kernel_shape=tuple(np.shape(k.values)),
                   energy=k.info.get("energy_fraction"), cached=k.info.get("cached"))
        results.append(res)
        fixed.append(analyse(k.values, fft_shape, args.scale_lam, h_mm))
        when = "cached" if res["cached"] else f"computed in {t_kernel:.0f} s"
        print(f"\n-- grid {shape}, voxel {' x '.join(f'{v:.2f}' for v in h_mm)} mm, kernel "
              f"{res['kernel_shape']} (rank-1 energy {res['energy']:.3f}, {when}), FFT grid "
              f"{tuple(fft_shape)}, λ = {lam:.2e} ({rule}), α = {res['sim']['alpha']:.3g}")
        if factor == 1 or args.both_tables:
            print("kernel / its centre; inverse and α·Laplacian / the inverse's centre")
            print(slice_table(res, args.radius))
        print(similarity_line(res))
        if args.scale_lam is not None:
            print(f"at the fixed λ = {args.scale_lam:.0e}: " + similarity_line(fixed[-1]))
    rows = [(f"{rule} (per grid)", results)]
    if args.scale_lam is not None:
        rows.append((f"fixed {args.scale_lam:.0e}", fixed))
    print(scale_table(name, rows))
    if args.out is not None:
        path = args.out / f"fig3_{name}.png"
        plot(path, f"Fig. 3, {name}: sampled kernel, Wiener inverse (λ by {rule}) and "
                   "least-squares scaled 7-point Laplacian, two voxel sizes", results)
        print(f"wrote {path}")
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--setups", default="confocal,5d")
    ap.add_argument("--quick", action="store_true", help="bench_gram's --quick sizes")
    ap.add_argument("--lam", type=float, default=None,
                    help="fixed λ (relative to max|f̂|²) instead of GCV")
    ap.add_argument("--radius", type=int, default=4, help="table rows: offsets ±radius voxels")
    ap.add_argument("--scale-lam", type=float, default=1e-4,
                    help="a λ held fixed across both resolutions for the scale table")
    ap.add_argument("--both-tables", action="store_true",
                    help="print the slice table at half resolution too")
    ap.add_argument("--photons", type=float, default=1e7)
    ap.add_argument("--out", type=Path, default=None, help="folder for the PNGs")
    args = ap.parse_args()
    from nlosjax._platform import describe
    from nlosjax.kernels import cache_dir

    print(f"machine: {describe()}; kernel cache: {cache_dir()}")
    for name in args.setups.split(","):
        run_setup(name, args)


if __name__ == "__main__":
    main()
