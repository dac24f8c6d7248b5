"""Typed method options: one frozen class per method, complete in ``info["options"]``, a
mapping that serialises to JSON, checked names and types; one meaning of ``falloff``."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import reconstruction
from nlosjax._json import to_jsonable
from nlosjax.baselines.lct import radiometric_power
from nlosjax.deconv import WienerOptions
from nlosjax.options import MethodOptions

SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (8, 8)))
TIME = nj.TimeAxis(0.0, 0.01, 140)
GRID = nj.VolumeGrid([-0.2, -0.2, 0.25], [0.2, 0.2, 0.45], (6, 6, 4))


def _capture():
    rho = np.zeros(GRID.shape, np.float32)
    rho[2, 3, 1] = 1.0
    return nj.Measurement(SCAN, TIME, nj.forward(SCAN, TIME, GRID, jnp.asarray(rho)))


def test_every_method_has_a_frozen_options_class_of_its_own():
    names = reconstruction.method_names()
    assert set(names) == set(reconstruction.OPTIONS)
    for name in names:
        cls = reconstruction.OPTIONS[name]
        assert issubclass(cls, MethodOptions) and cls.method == name
        opts = cls.of()
        assert dict(opts) == cls.defaults() and list(opts) == list(cls.names())
        with pytest.raises(AttributeError):  # frozen
            opts.__setattr__(cls.names()[0], None)
        json.dumps(opts.to_json())  # every default serialises


def test_options_read_as_a_mapping_and_check_what_they_are_given():
    o = WienerOptions.of(snr=1e3, kernel_options={"cache": False})
    assert o["snr"] == 1e3 and o.snr == 1e3 and o == {**WienerOptions.defaults(), "snr": 1e3,
                                                       "kernel_options": {"cache": False}}
    assert o.replace(taper=0.25)["taper"] == 0.25 and o["taper"] == 0.5
    assert WienerOptions.of(snr=np.float32(10)).snr == 10.0  # numpy numbers are numbers
    assert WienerOptions.of(snr=float("inf")).snr == float("inf")  # λ = 0 asked for
    with pytest.raises(ValueError, match=r"does not take \['snrr'\]"):
        WienerOptions.of(snrr=3)
    with pytest.raises(ValueError, match="gram-wiener.*boundary: expected one of 'edge'"):
        WienerOptions.of(boundary="mirror")
    with pytest.raises(ValueError, match="falloff: expected true or false"):
        WienerOptions.of(falloff=1)
    with pytest.raises(ValueError, match="taper"):
        o.replace(taper="wide")
    with pytest.raises(KeyError):
        o["nosuch"]


@pytest.mark.parametrize("option, takers", [
    ("pair_chunk", {"bp", "fbp", "gram-wiener", "gram-cg", "gram-admm", "full-cg"}),
    ("max_steps", {"gram-cg", "gram-fista", "gram-admm", "full-cg", "full-fista",
                   "full-poisson"}),
    ("tv_iterations", {"gram-fista", "gram-admm", "full-fista"})])
def test_a_count_below_one_is_refused_where_the_options_are_made(option, takers):
    """Chunk sizes and step counts are checked with the options, before any run: every method
    that takes one refuses 0 and −1 naming the option, whatever path the plan would take. (The
    fast confocal backprojection, which has no pair loop, had run with ``pair_chunk=-1``;
    ``gram-cg`` had run one step with ``max_steps=-1``; ``max_steps=0`` had raised an
    IndexError from the objective history.)"""
    found = {n for n in reconstruction.method_names()
             if option in reconstruction.OPTIONS[n].names()}
    assert takers <= found
    for name in found:
        cls = reconstruction.OPTIONS[name]
        assert cls.of(**{option: 7})[option] == 7
        for bad in (0, -1):
            with pytest.raises(ValueError, match=rf"{name}'?: {option}: expected a positive "
                                                 rf"integer, got {bad}"):
                cls.of(**{option: bad})
    method = {"pair_chunk": "bp", "max_steps": "gram-cg", "tv_iterations": "gram-admm"}[option]
    with pytest.raises(ValueError, match=f"{option}: expected a positive integer"):
        nj.reconstruct(_capture(), GRID, method, **{option: -1})


def test_fista_refuses_a_step_size_that_is_not_positive():
    with pytest.raises(ValueError, match="stepsize: expected 'power', 'backtracking' or a "
                                         "positive number, got -1.0"):
        nj.reconstruct(_capture(), GRID, "gram-fista", stepsize=-1.0)


def test_info_options_is_the_complete_options_instance():
    m = _capture()
    for method, given in (("bp", {}), ("fbp", {"filter": "log"}),
                          ("gram-wiener", {"kernel": "analytic", "snr": 100.0}),
                          ("full-cg", {"max_steps": 2})):
        r = nj.reconstruct(m, GRID, method, **given)
        opts = r.info["options"]
        assert isinstance(opts, reconstruction.OPTIONS[method]), method
        assert set(opts) == set(reconstruction.OPTIONS[method].names())
        assert all(opts[k] == v for k, v in given.items())
        json.dumps(to_jsonable(r.info))  # the whole info, options included
    # resolved values are reported: fbp's log filter scale (two voxels)
    r = nj.reconstruct(m, GRID, "fbp", filter="log")
    assert r.info["options"]["sigma"] == pytest.approx(2 * float(np.min(GRID.voxel_size)))
    with pytest.raises(ValueError, match="interp: expected one of 'nearest', 'linear'"):
        nj.reconstruct(m, GRID, "bp", interp="cubic")


def test_falloff_means_the_model_falloff_and_lct_scaling_has_its_own_keyword():
    assert radiometric_power(True) == 2 and radiometric_power(False) == 0
    assert radiometric_power(True, "retroreflective") == 1
    assert radiometric_power(False, "diffuse") == 2
    with pytest.raises(ValueError, match="radiometric='retroreflective'"):
        radiometric_power("retroreflective")
    with pytest.raises(ValueError, match="radiometric: expected"):
        radiometric_power(True, "shiny")
    opts = reconstruction.OPTIONS["lct"].of()
    assert opts.falloff is True and opts.radiometric == "auto"


def test_options_a_method_cannot_use_are_refused_naming_them():
    """A ``sigma`` for a filter without a scale, and ``kernel_options`` that the kernel's
    function does not take (or that the method sets itself), had raised TypeErrors from deep
    inside (``laplacian() got an unexpected keyword argument 'sigma'``)."""
    m = _capture()
    with pytest.raises(ValueError, match="sigma: only filter='log' takes a scale; "
                                         "filter='laplacian' has none"):
        nj.reconstruct(m, GRID, "fbp", sigma=0.02)
    with pytest.raises(ValueError, match="sigma: expected a positive scale in metres, got -1"):
        nj.reconstruct(m, GRID, "fbp", filter="log", sigma=-1.0)
    with pytest.raises(ValueError, match=r"kernel_options: the 'sampled' kernel does not take "
                                         r"\['bogus'\] there; it takes \['cache', .*'n_samples'"):
        nj.reconstruct(m, GRID, "gram-wiener", kernel_options={"bogus": 1})
    with pytest.raises(ValueError, match=r"does not take \['falloff'\] there.*the method's own"):
        nj.reconstruct(m, GRID, "gram-wiener", kernel_options={"falloff": True})
    with pytest.raises(ValueError, match=r"the 'fitted' kernel does not take \['n_samples'\]"):
        nj.reconstruct(m, GRID, "gram-wiener", kernel="fitted", kernel_options={"n_samples": 2})
    # the plan's own kernel options are named too (a typo of one is caught)
    with pytest.raises(ValueError, match=r"\['lattice_proxi'\].*the plan reads \['fast_bp', "
                                         r"'lattice_proxy'\]"):
        nj.reconstruct(m, GRID, "gram-wiener", kernel_options={"lattice_proxi": False})
    nj.reconstruct(m, GRID, "gram-wiener", kernel_options={"lattice_proxy": False})


@pytest.mark.parametrize("method", ["fk", "lct", "phasor"])
def test_fft_baselines_take_float32_or_float64_only(method):
    """``dtype`` names what the FFTs take (float16 had reached JAX's rfft, whose error names
    no option), and refuses integers."""
    m = _capture()
    for bad in ("float16", "bfloat16"):
        with pytest.raises(ValueError, match=f"dtype: expected float32 or float64 .*got {bad}"):
            nj.reconstruct(m, GRID, method, dtype=bad)
    with pytest.raises(ValueError, match="dtype: expected a floating dtype, got int32"):
        nj.reconstruct(m, GRID, method, dtype="int32")
    assert np.asarray(nj.reconstruct(m, GRID, method, dtype="float32").albedo).dtype == np.float32
