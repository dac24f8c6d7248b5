"""The depth-map PNG beside the MIPs."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.io.figures import depth_figure, depth_image, write_depth_png

GRID = nj.VolumeGrid((-0.2, -0.2, 0.2), (0.2, 0.2, 0.6), (4, 4, 8))  # z centres 0.225 ... 0.575


def _volume():
    a = np.zeros(GRID.shape, np.float32)
    a[0, 0, 2] = 1.0   # bright: z = 0.325
    a[1, 2, 6] = 0.5   # bright: z = 0.525
    a[3, 3, 1] = 0.05  # below 20 % of the maximum: masked
    a[2, 1, :] = -1.0  # negative only: masked
    return a


def test_depth_image_values():
    d = depth_image(_volume(), GRID, threshold=0.2)
    assert d.shape == (4, 4)
    assert d[0, 0] == pytest.approx(0.325) and d[1, 2] == pytest.approx(0.525)
    assert np.isnan(d[3, 3]) and np.isnan(d[2, 1])
    assert np.sum(np.isfinite(d)) == 2
    d = depth_image(_volume(), GRID, threshold=0.04)
    assert d[3, 3] == pytest.approx(0.275)
    assert np.all(np.isnan(depth_image(-np.ones(GRID.shape), GRID)))


def test_depth_image_errors():
    with pytest.raises(ValueError, match=r"threshold: expected a fraction"):
        depth_image(_volume(), GRID, threshold=0.0)
    with pytest.raises(ValueError, match=r"albedo: expected shape grid.shape"):
        depth_image(np.zeros((4, 4, 7)), GRID)
    with pytest.raises(ValueError, match="grid: expected a nlosjax.VolumeGrid"):
        depth_image(_volume(), None)
    with pytest.raises(ValueError, match="unit: expected 'auto', 'cm' or 'm'"):
        write_depth_png("/nonexistent/x.png", _volume(), GRID, unit="mm")


@pytest.mark.parametrize("unit", ["auto", "m"])
def test_depth_png_is_an_image_with_the_umask_mode(tmp_path, unit):
    import matplotlib.image as mpimg

    old = os.umask(0o022)
    try:
        p = write_depth_png(tmp_path / "figs" / "depth.png", _volume(), GRID, title="bp",
                            unit=unit)
    finally:
        os.umask(old)
    img = mpimg.imread(p)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.shape[0] > 100
    assert stat.S_IMODE(p.stat().st_mode) == 0o644
    assert [f.name for f in p.parent.iterdir()] == ["depth.png"]  # no temporary left
    # the image is not blank: the colour bar and the two coloured columns are there
    assert np.unique(img.reshape(-1, img.shape[2]), axis=0).shape[0] > 50


def test_colour_bar_is_labelled_in_cm_or_m():
    def bar(fig):
        ax_img, ax_bar = fig.axes
        return ax_bar.get_ylabel(), ax_img.images[0].get_clim()

    label, clim = bar(depth_figure(_volume(), GRID))  # 0.4 m deep grid: cm
    assert label == "depth z (cm)" and clim == pytest.approx((20.0, 60.0))
    label, clim = bar(depth_figure(_volume(), GRID, unit="m"))
    assert label == "depth z (m)" and clim == pytest.approx((0.2, 0.6))
    deep = nj.VolumeGrid((-1, -1, 0.5), (1, 1, 3.5), (4, 4, 8))
    assert bar(depth_figure(_volume(), deep))[0] == "depth z (m)"
    img = depth_figure(_volume(), GRID).axes[0].images[0].get_array()
    assert img.mask.sum() == 14 and img[0, 0] == pytest.approx(32.5)  # [y, x], in cm
