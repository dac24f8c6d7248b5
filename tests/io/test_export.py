"""Exports for viewers, read back with their own libraries: TIFF (tifffile) and NIfTI (nibabel)."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.io import export_nifti, export_tiff
from nlosjax.reconstruction import Reconstruction

LO, HI, SHAPE = (-0.3, -0.2, 0.1), (0.3, 0.2, 0.5), (6, 4, 8)  # voxels 0.1 x 0.1 x 0.05 m


@pytest.fixture
def recon():
    grid = nj.VolumeGrid(LO, HI, SHAPE)
    a = np.random.default_rng(3).random(SHAPE).astype(np.float32)
    a[1, 2, 3] = 5.0  # one marked voxel to check the axis order
    return Reconstruction(a, grid, {"method": "fbp"})


def test_tiff_stack_with_voxel_size(tmp_path, recon):
    import tifffile

    p = export_tiff(tmp_path / "vol.tif", recon)
    stack = tifffile.imread(p)
    assert stack.shape == (8, 4, 6) and stack.dtype == np.float32  # (Z, Y, X)
    np.testing.assert_array_equal(stack, np.asarray(recon.albedo).transpose(2, 1, 0))
    assert stack[3, 2, 1] == 5.0
    with tifffile.TiffFile(p) as tf:
        assert tf.is_imagej and tf.series[0].axes == "ZYX"
        ij = tf.imagej_metadata
        assert ij["unit"] == "mm" and ij["slices"] == 8
        assert ij["spacing"] == pytest.approx(50.0, rel=1e-5)  # z step in mm
        # ImageJ origin (pixels): lower face of voxel 0 at lo
        assert ij["xorigin"] == pytest.approx(3.0, rel=1e-5)
        assert ij["yorigin"] == pytest.approx(2.0, rel=1e-5)
        assert ij["zorigin"] == pytest.approx(-2.0, rel=1e-5)
        tags = tf.pages[0].tags
        xr, yr = tags["XResolution"].value, tags["YResolution"].value
        assert xr[0] / xr[1] == pytest.approx(0.01, rel=1e-5)  # pixels per mm: 1 / 100 mm
        assert yr[0] / yr[1] == pytest.approx(0.01, rel=1e-5)
        assert tags["ResolutionUnit"].value == 1  # NONE: the unit is ImageJ's


def test_tiff_units(tmp_path, recon):
    import tifffile

    p = export_tiff(tmp_path / "cm.tif", recon, unit="cm")
    with tifffile.TiffFile(p) as tf:
        assert tf.imagej_metadata["unit"] == "cm"
        assert tf.imagej_metadata["spacing"] == pytest.approx(5.0, rel=1e-5)
        xr = tf.pages[0].tags["XResolution"].value
        assert xr[0] / xr[1] == pytest.approx(0.1, rel=1e-5)
        assert tf.pages[0].tags["ResolutionUnit"].value == 3  # CENTIMETER for plain readers
    p = export_tiff(tmp_path / "um.tif", recon, unit="um")
    with tifffile.TiffFile(p) as tf:
        assert tf.imagej_metadata["spacing"] == pytest.approx(50_000.0, rel=1e-5)
    with pytest.raises(ValueError, match="unit: expected one of"):
        export_tiff(tmp_path / "x.tif", recon, unit="inch")
    assert not (tmp_path / "x.tif").exists()


@pytest.mark.parametrize("name", ["vol.nii", "vol.nii.gz"])
def test_nifti_affine_and_data(tmp_path, recon, name):
    import nibabel as nib

    p = export_nifti(tmp_path / name, recon)
    img = nib.load(p)
    data = np.asarray(img.dataobj)
    assert data.shape == SHAPE and data.dtype == np.float32
    np.testing.assert_array_equal(data, np.asarray(recon.albedo))
    assert img.header.get_xyzt_units()[0] == "mm"
    want = np.array([[100.0, 0, 0, -250.0], [0, 100.0, 0, -150.0], [0, 0, 50.0, 125.0],
                     [0, 0, 0, 1]])
    np.testing.assert_allclose(img.affine, want, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(img.get_qform(), want, rtol=1e-5, atol=1e-4)
    assert int(img.header["sform_code"]) == 2 and int(img.header["qform_code"]) == 2
    # the affine takes voxel [1, 2, 3] to its centre in the world frame (mm)
    centre = np.asarray(recon.grid.centers())[1, 2, 3] * 1e3
    np.testing.assert_allclose(img.affine @ [1, 2, 3, 1], [*centre, 1], rtol=1e-5, atol=1e-3)
    assert name.endswith(".gz") == (p.read_bytes()[:2] == b"\x1f\x8b")


def test_nifti_in_metres_and_bad_names(tmp_path, recon):
    import nibabel as nib

    img = nib.load(export_nifti(tmp_path / "m.nii", recon, unit="m"))
    assert img.header.get_xyzt_units()[0] == "meter"
    np.testing.assert_allclose(np.diag(img.affine)[:3], [0.1, 0.1, 0.05], rtol=1e-5)
    with pytest.raises(ValueError, match=r"path: expected a .nii or .nii.gz"):
        export_nifti(tmp_path / "vol.h5", recon)
    with pytest.raises(ValueError, match="unit: expected one of"):
        export_nifti(tmp_path / "v.nii", recon, unit="cm")
    with pytest.raises(ValueError, match="reconstruction: expected a nlosjax.Reconstruction"):
        export_nifti(tmp_path / "v.nii", np.zeros(SHAPE))
