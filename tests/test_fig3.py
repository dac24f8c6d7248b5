"""Paper Fig. 3 on a tiny geometry: the Wiener inverse of the Gram kernel is Laplacian-like.

Uses the helpers of ``benchmarks/fig3_inverse_kernel.py`` (loaded from its path) on a sampled
kernel of a 6×6 confocal scan into 5³ voxels (a few seconds).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.kernels import sampled_kernel

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "fig3_inverse_kernel.py"


@pytest.fixture(scope="module")
def fig3():
    spec = importlib.util.spec_from_file_location("fig3_inverse_kernel", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_kernel():
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.5, (6, 6)), grid_shape=(6, 6))
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], (5, 5, 5))
    time = nj.TimeAxis(0.0, 0.02, 100)
    k = sampled_kernel(scan, time, grid, cache=False)
    return np.asarray(k.values, np.float64), k.operator(grid).fft_shape


def test_laplacian_helpers(fig3):
    L = fig3.laplacian_stencil((5, 5, 5), (2, 2, 2))
    assert L.sum() == 0 and L[2, 2, 2] == 6 and L[1, 2, 2] == L[2, 2, 3] == -1
    s = fig3.similarity(3.0 * L, (2, 2, 2))
    assert s["corr_3"] == pytest.approx(1.0) and s["offcorr_5"] == pytest.approx(1.0)
    assert s["energy_outside_3"] == pytest.approx(0.0, abs=1e-12)
    assert s["alpha"] == pytest.approx(3.0)
    off, v = fig3.axis_slice(L, (2, 2, 2), 0)
    assert fig3.half_width(off, v) == pytest.approx(0.5 / (1 + 1 / 6))
    np.testing.assert_allclose(fig3.sidelobe_radius(L, (2, 2, 2), (1.0, 2.0, 1.0)),
                               np.sqrt(1 / 3) * np.array([1.0, 2.0, 1.0]))


def test_inverse_kernel_inverts_the_kernel(fig3, tiny_kernel):
    f, fft_shape = tiny_kernel
    g, c = fig3.inverse_kernel(f, fft_shape, 1e-8)
    # periodic convolution of f and g: the delta at the centre, up to the regularisation
    fp = np.zeros(fft_shape)
    fp[:f.shape[0], :f.shape[1], :f.shape[2]] = f
    fp = np.roll(fp, [-(k // 2) for k in f.shape], axis=(0, 1, 2))
    delta = np.fft.irfftn(np.fft.rfftn(fp) * np.fft.rfftn(np.fft.ifftshift(g)), s=fft_shape,
                          axes=(0, 1, 2))
    target = np.zeros(fft_shape)
    target[0, 0, 0] = 1.0
    assert np.linalg.norm(delta - target) < 0.05


def test_inverse_kernel_is_laplacian_like(fig3, tiny_kernel):
    f, fft_shape = tiny_kernel
    res = fig3.analyse(f, fft_shape, 1e-4, (40.0, 40.0, 40.0))
    g, c = res["g"], res["centre"]
    assert g[c] > 0
    for a in range(3):
        for s in (-1, 1):
            i = list(c)
            i[a] += s
            # negative face neighbours, clearly (not rounding noise): ≤ −3 % of the centre
            assert g[tuple(i)] < -0.03 * g[c], (a, s, g[tuple(i)] / g[c])
    sim = res["sim"]
    assert sim["corr_3"] > 0.9 and sim["offcorr_3"] > 0.5, sim
    assert sim["alpha"] > 0
    # the kernel itself is a positive blur, the opposite of the inverse
    fc = tuple(k // 2 for k in f.shape)
    assert f[fc] > 0 and f[fc[0] + 1, fc[1], fc[2]] > 0
