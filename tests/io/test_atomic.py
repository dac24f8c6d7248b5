"""nlosjax's one atomic writer: new files get ``0o666 & ~umask``, failures leave nothing."""

from __future__ import annotations

import builtins
import os
import stat

import numpy as np
import pytest

import nlosjax as nj
from nlosjax import _atomic
from nlosjax import device as dev
from nlosjax.io import atomic, export_nifti, export_tiff
from nlosjax.io.figures import save_png, write_depth_png
from nlosjax.reconstruction import Reconstruction

#: umask -> (mode of a new file, mode of a new folder), as open() and mkdir() give them
UMASKS = {0o022: (0o644, 0o755), 0o077: (0o600, 0o700), 0o002: (0o664, 0o775)}


@pytest.fixture(params=sorted(UMASKS), ids=lambda u: f"umask{u:03o}")
def umasked(request):
    """Run the test under a umask; yields the modes a new file and folder must get."""
    old = os.umask(request.param)
    try:
        yield UMASKS[request.param]
    finally:
        os.umask(old)


@pytest.fixture
def umask(umasked):
    """The mode a new file must get under the test's umask."""
    return umasked[0]


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _no_temp_files(folder):
    return [p.name for p in folder.rglob("*") if _atomic.is_temp_name(p.name)]


def _reconstruction(dtype=np.float32):
    grid = nj.VolumeGrid([-0.2, -0.1, 0.1], [0.2, 0.1, 0.5], (4, 3, 5))
    albedo = np.random.default_rng(1).random(grid.shape).astype(dtype)
    return Reconstruction(albedo, grid, {"method": "fbp", "options": {"filter": "laplacian"}})


def _measurement():
    s = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.4, (3, 2)), grid_shape=(3, 2))
    data = np.random.default_rng(2).random((s.n_pairs, 6)).astype(np.float32)
    return nj.Measurement(s, nj.TimeAxis(0.2, 0.01, 6), data)


def _png(path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1], [1, 0])
    return save_png(fig, path, dpi=20)


def _depth_png(path):
    r = _reconstruction()
    return write_depth_png(path, r.albedo, r.grid, dpi=30)


WRITERS = {
    "hdf5": lambda p: atomic.write_hdf5_atomic(p / "a.h5", {"x": np.arange(3)}, {"u": "m"}),
    "text": lambda p: atomic.write_text_atomic(p / "a.json", "{}\n"),
    "npz": lambda p: atomic.save_npz_atomic(p / "a.npz", x=np.arange(3)),
    "bytes": lambda p: atomic.write_bytes_atomic(p / "a.bin", [b"ab", b"cd"]),
    "png": lambda p: _png(p / "a.png"),
    "depth_png": lambda p: _depth_png(p / "d.png"),
    "tal": lambda p: nj.save(p / "m.hdf5", _measurement()),
    "reconstruction": lambda p: nj.save(p / "r.h5", _reconstruction()),
    "tiff": lambda p: export_tiff(p / "r.tif", _reconstruction()),
    "nifti": lambda p: export_nifti(p / "r.nii.gz", _reconstruction()),
    "ptu": lambda p: dev.write_ptu(p / "x.ptu", np.arange(8, dtype=np.uint32), "GenericT3",
                                   resolution=4e-12, global_resolution=2.5e-8),
    "phu": lambda p: dev.write_phu(p / "x.phu", np.ones((2, 4), np.uint32), resolution=4e-12),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_new_files_get_the_umask_mode(tmp_path, umask, kind):
    path = WRITERS[kind](tmp_path)
    assert path.is_file() and path.stat().st_size > 0
    assert _mode(path) == umask, f"{kind}: {oct(_mode(path))}, expected {oct(umask)}"
    assert not _no_temp_files(tmp_path)


def test_existing_target_mode_is_not_kept(tmp_path, umask):
    # a rewritten file is a new file: 0o666 & ~umask, as open() gives a new file
    target = tmp_path / "t.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    atomic.write_text_atomic(target, "new")
    assert target.read_text() == "new" and _mode(target) == umask


def test_kernel_cache_and_exr_folder_modes(tmp_path, umasked):
    from nlosjax.io import read_exr, write_exr

    umask, dir_mode = umasked
    folder = write_exr(tmp_path / "stack", _measurement(), multipart=False)
    assert folder.is_dir()
    assert _mode(folder) == dir_mode  # not mkdtemp's 0o700
    assert {_mode(f) for f in folder.iterdir()} == {umask}
    np.testing.assert_array_equal(np.asarray(read_exr(folder).data),
                                  np.asarray(_measurement().data))
    _atomic.save_npz_atomic(tmp_path / "cache" / "k.npz", h=np.ones(2))
    assert _mode(tmp_path / "cache" / "k.npz") == umask


def test_umask_is_read_without_changing_it(monkeypatch):
    old = os.umask(0o027)
    try:
        assert _atomic.current_umask() == 0o027
        assert _atomic.file_mode() == 0o640 and _atomic.file_mode(directory=True) == 0o750
        # without /proc (macOS, BSD): the os.umask fallback, which restores the value
        real_open = builtins.open

        def no_proc(file, *a, **k):
            if str(file).startswith("/proc/"):
                raise FileNotFoundError(file)
            return real_open(file, *a, **k)

        monkeypatch.setattr(builtins, "open", no_proc)
        assert _atomic.current_umask() == 0o027
        monkeypatch.undo()
        assert os.umask(0o027) == 0o027  # still set after the fallback
    finally:
        os.umask(old)


class Boom(RuntimeError):
    pass


def _failing_writers(monkeypatch):
    def text(p):
        with atomic.atomic_path(p) as tmp:
            tmp.write_text("half")
            raise Boom("disk full")

    def hdf5(p):
        import h5py

        with atomic.atomic_path(p, suffix=".h5.tmp") as tmp, h5py.File(tmp, "w") as f:
            f.create_dataset("x", data=np.arange(3))
            raise Boom("disk full")

    def png(p):
        from matplotlib.figure import Figure

        fig = Figure()
        fig.add_subplot().plot([0, 1])

        def savefig(tmp, **kw):
            with open(tmp, "wb") as fh:
                fh.write(b"\x89PNG partial")
            raise Boom("disk full")

        fig.savefig = savefig
        save_png(fig, p)

    def npz(p):
        class Bad:
            def __array__(self, *a, **k):
                raise Boom("not an array")

        atomic.save_npz_atomic(p, good=np.ones(3), bad=Bad())

    def interrupted(p):
        def blocks():
            yield b"first block"
            raise KeyboardInterrupt

        atomic.write_bytes_atomic(p, blocks())

    def tiff(p):
        import tifffile

        def imwrite(tmp, *a, **k):
            with open(tmp, "wb") as fh:
                fh.write(b"II*\x00 partial")
            raise Boom("disk full")

        monkeypatch.setattr(tifffile, "imwrite", imwrite)
        export_tiff(p, _reconstruction())

    return {"text": text, "hdf5": hdf5, "png": png, "npz": npz, "interrupted": interrupted,
            "tiff": tiff}


@pytest.mark.parametrize("kind", ["text", "hdf5", "png", "npz", "interrupted", "tiff"])
def test_failing_write_leaves_no_temp_and_no_target(tmp_path, monkeypatch, kind):
    writer = _failing_writers(monkeypatch)[kind]
    target = tmp_path / "out" / f"target.{kind}"
    with pytest.raises((Boom, KeyboardInterrupt)):
        writer(target)
    assert not target.exists()
    assert not _no_temp_files(tmp_path)


def test_failing_write_keeps_the_old_target(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("old")
    with pytest.raises(Boom), atomic.atomic_path(target) as tmp:
        tmp.write_text("new, half")
        raise Boom
    assert target.read_text() == "old" and not _no_temp_files(tmp_path)


def test_failing_exr_folder_leaves_nothing(tmp_path, monkeypatch):
    import OpenEXR

    from nlosjax.io import write_exr

    calls = []
    real = OpenEXR.File

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) > 1:
            raise Boom("disk full")
        return real(*a, **k)

    monkeypatch.setattr(OpenEXR, "File", flaky)
    with pytest.raises(Boom):
        write_exr(tmp_path / "stack", _measurement(), multipart=False)
    assert not (tmp_path / "stack").exists() and list(tmp_path.iterdir()) == []


def test_ptu_writer_abort_and_temp_names(tmp_path, umask):
    w = dev.PtuWriter(tmp_path / "rec.ptu", "GenericT3", resolution=5e-12,
                      global_resolution=1e-7)
    temps = _no_temp_files(tmp_path)
    assert len(temps) == 1 and temps[0].startswith(".rec.ptu.")
    assert _mode(tmp_path / temps[0]) == umask
    w.write(np.arange(4, dtype="<u4"))
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_temp_names_are_hidden_and_marked(tmp_path):
    for suffix in (None, ".h5.tmp", ".nii.gz", ".png"):
        tmp = _atomic.temp_file(tmp_path / "sub" / "vol.nii.gz", suffix)
        assert tmp.parent == tmp_path / "sub" and _atomic.is_temp_name(tmp.name)
        assert tmp.name.startswith(".vol.nii.gz.")
        if suffix:
            assert tmp.name.endswith(suffix)
        _atomic.discard(tmp)
    assert list((tmp_path / "sub").iterdir()) == []


def test_atomic_module_is_stdlib_only():
    import ast
    import sys
    from pathlib import Path

    tree = ast.parse(Path(_atomic.__file__).read_text(encoding="utf-8"))
    top = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            top |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            top.add(node.module.split(".")[0])
    # numpy and h5py only inside the helpers that need them (imported lazily)
    assert top - set(sys.stdlib_module_names) <= {"numpy", "h5py"}
    module_level = {a.name.split(".")[0] for n in tree.body if isinstance(n, ast.Import)
                    for a in n.names}
    assert module_level <= set(sys.stdlib_module_names)
