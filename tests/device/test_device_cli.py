"""``nlosjax acquire`` on the command line (emulated unit), and its output file."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax.device as dev
from nlosjax.cli import ExitCode, build_parser, main


def _load(path):
    import nlosjax as nj

    return nj.load(path)


def test_acquire_command_is_registered():
    args = build_parser().parse_args(["acquire", "--emulate", "--out", "x.h5"])
    assert args.func.__name__ == "acquire_command" and args.emulate


def test_emulated_acquire_writes_a_capture(tmp_path, capsys):
    out, raw = tmp_path / "cap.h5", tmp_path / "raw.ptu"
    rc = main(["acquire", "--emulate", "--grid", "8", "6", "--width", "0.8", "--photons", "2e4",
               "--bins", "256", "--binning", "4", "--seed", "3", "--out", str(out),
               "--ptu", str(raw), "--quiet"])
    assert rc == 0
    msg = capsys.readouterr().out
    assert "48/48 points" in msg
    m = _load(out)
    assert m.data.shape == (48, 256)
    # stored in float32: half an ulp
    np.testing.assert_allclose(float(m.time.bin_width), 4 * 8e-12 * dev.C,
                               rtol=float(np.finfo(np.float32).eps))
    # the capture holds exactly the photons of the recorded raw stream
    rec = dev.read_ptu(raw)
    h = dev.Histogrammer(48, 256, clock=dev.MarkerClock(start=1, end=4), binning=4)
    h.add(rec)
    np.testing.assert_array_equal(np.asarray(m.data), h.counts)
    assert h.counts.sum() > 15_000
    # the peak of the simulated point target sits where its path says
    target = np.array([0.1, -0.05, 0.6])
    pts = np.asarray(m.scan.sensors)
    path = 2 * np.linalg.norm(pts - target, axis=1)
    peak_bin = np.argmax(np.asarray(m.data), axis=1)
    centre = float(m.time.t0) + (peak_bin + 0.5) * float(m.time.bin_width)
    assert np.median(np.abs(centre - path)) < 2 * float(m.time.bin_width)


def test_fault_ends_with_an_error_and_keeps_the_partial_capture(tmp_path, capsys):
    out = tmp_path / "part.h5"
    rc = main(["acquire", "--emulate", "--grid", "8", "8", "--photons", "2e4", "--out",
               str(out), "--fault", "unplug@40001", "--quiet"])
    assert rc == ExitCode.UNAVAILABLE  # a device fault; what arrived is written
    err = capsys.readouterr().err
    assert "DeviceDisconnectedError" in err and "40001 bytes" in err
    m = _load(out)
    assert 0 < float(m.data.sum()) < 2e4
    assert m.metadata["complete"] == "False"
    assert m.metadata["error"].startswith("DeviceDisconnectedError")


def test_fallback_writer_when_nlosjax_save_is_missing(tmp_path, monkeypatch):
    import h5py

    import nlosjax as nj
    import nlosjax.io
    from nlosjax.device.cli import save_capture

    monkeypatch.delattr(nlosjax.io, "save", raising=False)
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 1.0, (2, 3)), grid_shape=(2, 3))
    m = nj.Measurement(scan, nj.TimeAxis(0.1, 0.01, 5), np.arange(30.0).reshape(6, 5),
                       {"who": "test"})
    assert save_capture(tmp_path / "f.h5", m) == "hdf5-fallback"
    with h5py.File(tmp_path / "f.h5") as f:
        np.testing.assert_array_equal(f["data"][()], np.arange(30.0).reshape(6, 5))
        np.testing.assert_allclose(f["sensor_points"][()], np.asarray(scan.sensors))
        assert f.attrs["n_bins"] == 5 and f.attrs["meta_who"] == "test"
        np.testing.assert_allclose([f.attrs["t0"], f.attrs["bin_width"]], [0.1, 0.01])


def test_replay_a_ptu_file_from_the_command_line(tmp_path):
    raw = tmp_path / "r.ptu"
    assert main(["acquire", "--emulate", "--grid", "4", "4", "--photons", "5e3", "--out",
                 str(tmp_path / "a.h5"), "--ptu", str(raw), "--quiet"]) == 0
    assert main(["acquire", "--from-ptu", str(raw), "--grid", "4", "4", "--out",
                 str(tmp_path / "b.h5"), "--quiet"]) == 0
    np.testing.assert_array_equal(np.asarray(_load(tmp_path / "a.h5").data),
                                  np.asarray(_load(tmp_path / "b.h5").data))


def test_conflicting_sources_are_an_error(tmp_path, capsys):
    rc = main(["acquire", "--emulate", "--from-ptu", "x.ptu", "--out", str(tmp_path / "x.h5")])
    assert rc == ExitCode.USAGE and "choose one source" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["acquire", "--emulate"])  # --out is required


def test_missing_unit_is_a_clear_error(tmp_path, capsys):
    # no unit with this id: "not found" (with libusb) or "no libusb found" (without)
    rc = main(["acquire", "--vid", "0x1209", "--pid", "0xfffe", "--out", str(tmp_path / "n.h5")])
    err = capsys.readouterr().err
    assert rc == ExitCode.UNAVAILABLE
    assert "no USB time tagger 1209:fffe found" in err or "no libusb" in err
    assert not (tmp_path / "n.h5").exists()
