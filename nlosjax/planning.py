"""``nlosjax.planning``: ``nlosjax.plan`` decides once from the capture; the plan it returns
is applied as a pure function.

(The module is not called ``plan``: a submodule of that name would replace the function
``nlosjax.plan`` on the package as soon as it is imported.)

``plan(measurement, grid=None, method=None, **options)`` runs on the host with concrete values
and decides everything that depends on the capture's structure: the grid (when none is given),
the time bins the grid can reach, whether the scan is a lattice (inferred from its points),
which backprojection computes ``Aᵀi`` (the O(n³ log n) confocal one or the exact voxel-driven
one), which Gram kernel, the FFT sizes, and how ``λ`` is chosen. It returns a :class:`Plan`.

``plan(measurement)`` then returns the albedo. It is a pure function of the measurement's
arrays — data, ``time.t0`` and the scan points — with the plan's structure fixed, so it works
under ``jax.jit``, ``jax.grad`` and ``jax.vmap``, and another capture of the same shapes runs
the same compiled program (:meth:`Plan.apply`).

The planned methods are ``bp``, ``fbp``, ``gram-wiener``, ``gram-cg``, ``gram-fista`` and
``gram-admm`` (the iterative ones differentiated through their solution, not their iterations:
lineax for gram-cg, the root of the proximal-gradient map's preconditioned residual for the
priors, :func:`nlosjax.solvers.implicit_solve`), ``lct``, ``fk`` and ``phasor``;
``method=None`` picks ``gram-wiener`` (least squares at about the cost of one backprojection,
paper §4). The other registered methods (the full-operator solves) are planned too but applied
eagerly (``Plan.pure`` is False). :func:`reconstruct` is a plan and its apply.

This module sits above the core and the backends (:mod:`nlosjax.baselines`): it chooses the
backend, the core never does.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import os
import time as _time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _validate as V
from .geometry import Scan, VolumeGrid
from .grids import bin_data, find_wall_return, reachable_bins
from .lattice import find_lattice
from .measurement import Measurement
from .operators import backproject_data
from .reconstruction import Reconstruction, check_measurement, default_method
from .staged import _data_devices, check_memory_fits, run_method

__all__ = ["Plan", "plan", "reconstruct", "PURE_METHODS", "default_method"]

PURE_METHODS = ("bp", "fbp", "gram-wiener", "gram-cg", "gram-fista", "gram-admm", "lct", "fk",
                "phasor")
BACKPROJECTIONS = ("auto", "fast-confocal", "voxel")


# ---------------------------------------------------------------------------------------------
# traced-input helpers
# ---------------------------------------------------------------------------------------------
def _scan_arrays(scan: Scan):
    """The array leaves of a scan (points and normals), without its static fields."""
    return (scan.laser_points, scan.sensor_points, scan.laser_normals, scan.sensor_normals)


def _with_arrays(template: Scan, arrays) -> Scan:
    """``template`` with its points and normals replaced by ``arrays`` (traced or not)."""
    lp, sp, ln, sn = arrays
    return eqx.tree_at(lambda s: (s.laser_points, s.sensor_points, s.laser_normals,
                                  s.sensor_normals), template, (lp, sp, ln, sn),
                       is_leaf=lambda x: x is None)


def _refusing_derivative(message: str):
    """The identity, whose derivative (forward or reverse) raises ``ValueError(message)``."""

    @jax.custom_jvp
    def ident(x):
        return x

    @ident.defjvp
    def _jvp(primals, tangents):
        raise ValueError(message)

    return ident


_lattice_is_fixed = _refusing_derivative(
    "scan points: this plan's path (fast confocal backprojection, LCT, f-k or the phasor "
    "RSD) resamples the lattice fixed when planning and has no derivative with respect to "
    "the scan points; differentiate with respect to the data and t0 only "
    "(Plan.apply(data, t0, scan) with jax.grad(..., argnums=(0, 1))), or plan with "
    "backprojection='voxel' (phasor: propagation='backprojection') for the exact "
    "per-point derivative")


def _guard_points(arrays):
    """Raise under differentiation with respect to the scan points (lattice paths)."""
    for a in arrays:
        if a is not None:
            _lattice_is_fixed(a)


# ---------------------------------------------------------------------------------------------
# programs: (static config captured in a closure, array pytree passed as an argument)
# ---------------------------------------------------------------------------------------------
def _crop(data, t0, start, stop, w):
    return data[:, start:stop], t0 + start * w


def _time_at(time, t0, arrays):
    """The planned time axis with this capture's (traced) time origin."""
    return eqx.tree_at(lambda t: (t.t0, t.bin_width), time,
                       (jnp.asarray(t0, time.t0.dtype), arrays["bin_width"]))


def _template(scan: Scan) -> Scan:
    """The scan's structure only: another file's ``grid_shape`` hint must not change the
    compiled program."""
    return Scan(scan.kind, scan.laser_points, scan.sensor_points, scan.laser_normals,
                scan.sensor_normals, None)


def _voxel_bp(cfg, arrays, data, t0, scan_arrays):
    template, time, grid, opts = cfg
    scan = _with_arrays(template, scan_arrays)
    return backproject_data(scan, _time_at(time, t0, arrays), data, grid, **opts)


def _fast_bp(cfg, arrays, data, t0, scan_arrays):
    _guard_points(scan_arrays)
    # the planned ladder, read at the bins of this capture's time origin
    return arrays["fbp"].with_t0(t0)(data)


def _backprojection(kind, cfg, arrays, data, t0, scan_arrays):
    fn = _fast_bp if kind == "fast-confocal" else _voxel_bp
    return fn(cfg, arrays, data, t0, scan_arrays)


# every apply returns ``(albedo, aux)``: aux holds what the apply decided or measured on this
# capture (the GCV λ, the solver's iterations and flags) as arrays, for ``info``
def _apply_bp(cfg, arrays, data, t0, scan_arrays):
    kind, bcfg = cfg
    return _backprojection(kind, bcfg, arrays, data, t0, scan_arrays), {}


def _apply_fbp(cfg, arrays, data, t0, scan_arrays):
    from .filters import apply_filter

    kind, bcfg, grid, filt, fopts = cfg
    vol = _backprojection(kind, bcfg, arrays, data, t0, scan_arrays)
    # the grid is the plan's constant: its voxel size is read on the host (the filters'
    # kernels are built in numpy), not staged into the program
    with jax.ensure_compile_time_eval():
        return apply_filter(filt, vol, grid, **dict(fopts)), {}


def _lambda(rule, G, b, arrays):
    """The Wiener ``λ``: GCV on this backprojection (``"gcv"``) or the plan's fixed one."""
    if rule != "gcv":
        return arrays["lam"]
    from .gcv import choose_wiener_lambda

    # GCV picks λ from a discrete ladder: piecewise constant in the data, zero derivative
    return jax.lax.stop_gradient(choose_wiener_lambda(G, jax.lax.stop_gradient(b))[0])


def _gram_rhs(kind, bcfg, arrays, data, t0, scan_arrays):
    """``(G, b)``: the Gram operator and the backprojection in its dtype."""
    G = arrays["G"]
    b = _backprojection(kind, bcfg, arrays, data, t0, scan_arrays)
    return G, b.astype(G.kernel_hat.real.dtype)


def _gram_rhs_and_noise(kind, bcfg, arrays, data, t0, scan_arrays):
    """``(G, b, noise)``: :func:`_gram_rhs` and the backprojection of the photon noise's probe
    (:func:`nlosjax.gcv.poisson_noise_probe`), both in one batched backprojection (the pairs'
    geometry is computed once: measured on 2 cores, the two cost 1.0–1.4× one)."""
    from .gcv import poisson_noise_probe

    G = arrays["G"]
    probe = poisson_noise_probe(jax.lax.stop_gradient(data))
    both = jax.vmap(lambda d: _backprojection(kind, bcfg, arrays, d, t0, scan_arrays))(
        jnp.stack([data, probe.astype(data.dtype)]))
    dt = G.kernel_hat.real.dtype
    return G, both[0].astype(dt), jax.lax.stop_gradient(both[1]).astype(dt)


def _apply_wiener(cfg, arrays, data, t0, scan_arrays):
    kind, bcfg, rule, boundary, taper = cfg
    G, b = _gram_rhs(kind, bcfg, arrays, data, t0, scan_arrays)
    lam = _lambda(rule, G, b, arrays)
    return G.wiener(b, lam, boundary=boundary, taper=taper), {"lambda": lam}


def _apply_gram_cg(cfg, arrays, data, t0, scan_arrays):
    from .deconv import gram_cg, wiener

    kind, bcfg, rtol, max_steps, solver, warm = cfg
    G, b = _gram_rhs(kind, bcfg, arrays, data, t0, scan_arrays)
    x0, aux = None, {}
    if warm is not None:  # reconstruct's warm start: the Wiener solve, not differentiated
        aux["warm_start_lambda"] = _lambda(warm, G, b, arrays)
        x0 = jax.lax.stop_gradient(wiener(G, b, aux["warm_start_lambda"]))
    # lineax differentiates the solve through its solution (implicit), not its iterations
    x, info = gram_cg(G, b, rtol, max_steps, x0, solver)
    return x, {**aux, **info}


def _apply_gram_prior(cfg, arrays, data, t0, scan_arrays):
    from .regularized import auto_lambda, solve_prior_problem

    kind, bcfg, prior, solver, rule, factor, boundary, taper, warm = cfg
    aux = {}
    if rule == "auto":  # snr="auto": the photon noise's λ beside GCV's, on each capture
        G, b, noise = _gram_rhs_and_noise(kind, bcfg, arrays, data, t0, scan_arrays)
        lam, aux["lambda_gcv"], aux["lambda_noise"], aux["counts"] = auto_lambda(
            G, b, noise, data, boundary=boundary, taper=taper, gcv_scale=factor)
    else:
        G, b = _gram_rhs(kind, bcfg, arrays, data, t0, scan_arrays)
        lam = _lambda(rule, G, b, arrays) * factor
    x, sol = solve_prior_problem(G, b, lam, prior, solver, boundary=boundary, taper=taper,
                                 warm_start=warm)
    return x, {"lambda": lam, "solution": sol, **aux}


def _apply_lct(cfg, arrays, data, t0, scan_arrays):
    from .baselines.lct import _lct_core, source_edges

    st = cfg
    _guard_points(scan_arrays)
    src = source_edges(t0, arrays["bin_width"], st.k0, data.shape[1], jnp).astype(st.dt)
    _, v_edges, n0, w0, w1, inv = arrays["lct"]
    R = _lct_core(st.data(data), src, v_edges, n0, w0, w1, inv, st.shape, st.n, st.power)
    return st.finish(R, False), {}


def _apply_fk(cfg, arrays, data, t0, scan_arrays):
    from .baselines.fk import _fk_core

    st = cfg
    _guard_points(scan_arrays)
    # the planned sample grid, shifted by this capture's time origin (|phi| stays ~ds/2)
    phi = (t0 + (st.drop + 0.5) * arrays["bin_width"]) / 2 - st.n_pre * st.ds
    fx, fy, fs, fz, _ = arrays["fk"]
    phase = st.phase_for(phi, jnp).astype(st.cdt)
    vol = _fk_core(st.psi(data, phi), fx, fy, fs, fz, phase, st.shape, st.n, st.interp)
    return st.finish(vol, False), {}


def _apply_phasor(cfg, arrays, data, t0, scan_arrays):
    from .baselines.phasor import run_backprojection, run_rsd

    st, template, time = cfg
    if st.propagation == "rsd":
        _guard_points(scan_arrays)  # the sensor lattice (and the FFT sizes) are the plan's
        return run_rsd(st, data, t0), {}
    scan = _with_arrays(template, scan_arrays)
    return run_backprojection(st, scan, _time_at(time, t0, arrays), data), {}


_APPLY = {"bp": _apply_bp, "fbp": _apply_fbp, "gram-wiener": _apply_wiener,
          "gram-cg": _apply_gram_cg, "gram-fista": _apply_gram_prior,
          "gram-admm": _apply_gram_prior,
          "lct": _apply_lct, "fk": _apply_fk, "phasor": _apply_phasor}


# ---------------------------------------------------------------------------------------------
# the plan
# ---------------------------------------------------------------------------------------------
class Plan:
    """A reconstruction decided once for a capture: call it with a measurement.

    Attributes
    ----------
    method : str
    grid : VolumeGrid
    bins : (start, stop)
        The time bins kept (those the grid can reach).
    options : dict
        Every option of the method, defaults included.
    info : dict
        Each choice and why: ``method_reason``, ``grid_derived``, ``lattice``,
        ``backprojection`` and ``backprojection_reason``, the kernel and its predicted error
        (``kernel_error``: 1 − the share of the PSF energy one kernel captures), the
        ``lambda_rule``, ``fft_shape``, and ``time_plan_s``.
    pure : bool
        Whether :meth:`apply` is a pure, jittable function (the methods of
        :data:`PURE_METHODS`); otherwise calling the plan runs the method eagerly.
    """

    def __init__(self, method, grid, bins, n_bins, options, info, fn=None, arrays=None,
                 eager=None):
        self.method = method
        self.grid = grid
        self.bins = bins
        self.n_bins = n_bins
        self.options = options
        self.info = info
        self.pure = fn is not None
        self._fn = fn
        self._arrays = arrays
        self._eager = eager

    def __repr__(self):
        return (f"Plan(method={self.method!r}, grid={self.grid.shape}, bins={self.bins}, "
                f"backprojection={self.info.get('backprojection')!r}, pure={self.pure})")

    def _check(self, data, scan_arrays):
        if data.ndim != 2 or data.shape[1] != self.n_bins:
            raise ValueError(f"measurement.data: this plan was made for (n_pairs, n_bins) = "
                             f"(…, {self.n_bins}); got shape {tuple(data.shape)} (re-plan for "
                             "another time window)")
        n = scan_arrays[1].shape[0]
        if self.info["n_sensors"] != n:
            raise ValueError(f"measurement.scan: this plan was made for "
                             f"{self.info['n_sensors']} sensor points, got {n} (re-plan)")

    def apply(self, data, t0, scan: Scan):
        """The albedo ``(n_x, n_y, n_z)`` from the transients ``(n_pairs, n_bins)``, the time
        origin ``t0`` (m of path) and the scan (its points and normals; its static fields are
        not read). Pure: jit, grad and vmap it."""
        return self.apply_with_info(data, t0, scan)[0]

    def apply_with_info(self, data, t0, scan: Scan):
        """``(albedo, aux)``: :meth:`apply` and what it decided or measured on this capture,
        as arrays — ``lambda`` (gram-wiener's GCV choice), the solver's ``iterations``,
        ``converged``, residuals (gram-cg); ``{}`` for the other methods. Pure as
        :meth:`apply`."""
        if not self.pure:
            raise ValueError(f"method {self.method!r}: its plan is applied eagerly; call the "
                             "plan with a Measurement (or use nlosjax.reconstruct)")
        arrays = _scan_arrays(scan)
        self._check(data, arrays)
        # under a caller's jit the plan's arrays are closed-over constants: the barrier keeps
        # XLA from constant-folding the kernel spectrum's reductions (50 s instead of 2 s to
        # compile a jitted closure over a 64² plan)
        traced = not all(map(V.is_concrete, jax.tree.leaves((data, t0, arrays))))
        consts = jax.lax.optimization_barrier(self._arrays) if traced else self._arrays
        return self._fn(consts, data, jnp.asarray(t0, data.dtype), arrays)

    def __call__(self, measurement: Measurement):
        if not isinstance(measurement, Measurement):
            raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                             f"{type(measurement).__name__}")
        if not self.pure:
            return self._eager(measurement)
        return self.apply(measurement.data, measurement.time.t0, measurement.scan)


def _options_of(method, options):
    """The method's typed options (:mod:`nlosjax.options`): checked, defaults filled in."""
    from .reconstruction import options_of

    return options_of(method, options)


def _choose_backprojection(meas, grid, want, falloff, interp, cosines, lat):
    """``(kind, why)`` for the backprojection of this capture onto ``grid``."""
    if want not in BACKPROJECTIONS:
        raise ValueError(f"backprojection: expected one of {BACKPROJECTIONS}, got {want!r}")
    if want == "voxel":
        return "voxel", "asked for (backprojection='voxel')"
    reasons = []
    if meas.scan.kind != "confocal":
        reasons.append(f"the scan is {meas.scan.kind}, not confocal")
    if lat is None:
        reasons.append("the scan points form no regular lattice on a plane")
    if falloff:
        reasons.append("falloff=True (the fast path computes the alternative (A>0)ᵀi)")
    if cosines:
        reasons.append("cosines=True")
    if interp not in ("linear", "nearest"):
        reasons.append(f"interp={interp!r}")
    if not reasons:
        from .baselines import fast_backprojection_applies

        if not fast_backprojection_applies(meas.scan, grid):
            reasons.append("the grid is not in front of the wall plane")
    if reasons:
        if want == "fast-confocal":
            raise ValueError("backprojection: the fast confocal backprojection does not apply: "
                             + "; ".join(reasons))
        return "voxel", "exact voxel-driven backprojection: " + "; ".join(reasons)
    return "fast-confocal", ("confocal lattice on a planar wall: the O(n³ log n) backprojection "
                             "by a convolution in (x, y, z²), within ~1 % of the exact one")


def plan(measurement: Measurement, grid: VolumeGrid | None = None, method: str | None = None,
         *, crop_time: bool = True, max_shape=(128, 128, 128), backprojection: str = "auto",
         memory_limit=None, check_memory: bool = True, exclude_wall: bool = True,
         time_binning=1, _wall=None, **options) -> Plan:
    """Decide a reconstruction for this capture once; returns a :class:`Plan`.

    Parameters
    ----------
    measurement : Measurement
        The capture. Only its geometry and shapes are read, and its data only to choose a fixed
        ``λ`` by GCV (``lambda_rule="plan"``).
    grid : VolumeGrid, optional
        Voxel grid; derived from the capture when omitted (:func:`nlosjax.default_grid`).
    method : str, optional
        A registered method; ``None`` picks :func:`default_method` (``gram-wiener``).
    crop_time : bool
        Keep only the bins some voxel can reach.
    exclude_wall : bool
        Find the relay wall's direct return on this capture
        (:func:`nlosjax.grids.find_wall_return`) and zero it and its tail in every capture the
        plan is applied to (the same bins); a derived grid starts where the tail ends.
        ``info["wall_return"]`` says what was found.
    time_binning : int or "grid"
        As for :func:`nlosjax.reconstruct` (default 1: the bins as measured); the apply
        sums the bins after its crop. ``info["time_binning"]`` says what was done.
    max_shape : tuple
        Upper bound on a derived grid's shape.
    memory_limit, check_memory
        As for :func:`nlosjax.reconstruct`: the run's peak memory is estimated from the shapes
        (milliseconds) and a request that would not fit is refused before anything is built
        (:class:`nlosjax.memory.MemoryPlanError`, naming the remedies); ``info["memory"]``.
    backprojection : {"auto", "fast-confocal", "voxel"}
        For ``bp``, ``fbp`` and ``gram-wiener``: ``"auto"`` takes the fast confocal
        backprojection where it applies (confocal lattice on a planar wall, ``falloff=False``,
        no cosines), else the exact voxel-driven one; ``info`` says which and why.
    **options
        The method's options (as for :func:`nlosjax.reconstruct`). ``gram-wiener`` also takes
        ``lambda_rule``: ``"apply"`` (default with ``snr="gcv"``: GCV runs inside the apply,
        on each capture's backprojection, milliseconds) or ``"plan"`` (``λ`` chosen once on
        this capture and fixed).

    Returns
    -------
    Plan
    """
    from .reconstruction import (
        aligned_bins,
        check_method,
        derived_grid,
        with_time_binning,
        without_wall_return,
    )

    t_start = _time.perf_counter()
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    info = {}
    if method is None:
        method, why = default_method(measurement)
        info["method_reason"] = f"method=None: {why}"
    else:
        info["method_reason"] = "asked for"
    check_method(method)
    lambda_rule = options.pop("lambda_rule", None)
    opts = _options_of(method, options)
    if "fast_bp" in options:  # the gram-* methods' own switch, read as the plan's choice
        asked = {"auto": "auto", True: "fast-confocal", False: "voxel"}.get(options["fast_bp"])
        if asked is None:
            raise ValueError(f"fast_bp: expected 'auto', True or False, got "
                             f"{options['fast_bp']!r}")
        if backprojection not in ("auto", asked):
            raise ValueError(f"fast_bp={options['fast_bp']!r} contradicts "
                             f"backprojection={backprojection!r}")
        backprojection = asked
    scan, time = measurement.scan, measurement.time
    measurement, wall = without_wall_return(measurement, exclude_wall, _wall)
    info["wall_return"] = None if wall is None else wall.info()
    derived = grid is None
    info["grid_reason"] = "asked for"
    if derived:
        grid, info["grid_reason"] = derived_grid(measurement, wall, max_shape)
    elif not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid or None, got {type(grid).__name__}")
    bins = reachable_bins(scan, time, grid) if crop_time else (0, time.n_bins)
    if bins[1] <= bins[0]:
        raise ValueError("grid: no time bin of the measurement reaches this grid")
    bins = aligned_bins(bins, time, grid, time_binning)
    if not isinstance(check_memory, bool):
        raise ValueError(f"check_memory: expected True or False, got {check_memory!r}")
    if check_memory:
        info["memory"] = check_memory_fits(measurement, grid, bins, method, options,
                                           memory_limit, derived)
    lat = find_lattice(scan.sensor_points) if scan.kind == "confocal" else None
    info.update(method=method, grid_derived=derived, time_bins=bins,
                n_sensors=int(scan.sensor_points.shape[0]),
                lattice=None if lat is None else {"shape": tuple(lat.shape)})
    n_bins = time.n_bins
    if method not in PURE_METHODS:
        def eager(m):
            return reconstruct(m, grid, method, crop_time=crop_time, exclude_wall=exclude_wall,
                               time_binning=time_binning, **options).albedo

        info.update(pure=False, time_plan_s=_time.perf_counter() - t_start)
        return Plan(method, grid, bins, n_bins, opts, info, eager=eager)
    cropped = measurement if bins == (0, n_bins) else measurement.crop_time(*bins)
    cropped, info["time_binning"] = with_time_binning(cropped, grid, time_binning)
    factor = info["time_binning"]["factor"]
    start, stop = bins
    dt = measurement.data.dtype
    # the crop reads the capture's own bins; the methods were planned on the binned ones
    arrays = {"raw_bin_width": jnp.asarray(time.bin_width, dt),
              "bin_width": jnp.asarray(cropped.time.bin_width, dt)}
    if method in ("lct", "fk"):
        cfg = _plan_lattice_method(method, cropped, grid, opts, arrays, info)
    elif method == "phasor":
        cfg, wavelength = _plan_phasor(cropped, grid, opts, info)
        opts = opts.replace(wavelength=wavelength)
    else:
        falloff = bool(opts.get("falloff", False))
        kind, why = _choose_backprojection(cropped, grid, backprojection, falloff,
                                           opts.get("interp", "linear"),
                                           bool(opts.get("cosines", False)), lat)
        info.update(backprojection=kind, backprojection_reason=why)
        bcfg = _plan_backprojection(kind, cropped, grid, opts, arrays, dt)
        if method == "bp":
            cfg = (kind, bcfg)
        elif method == "fbp":
            from .reconstruction import filter_options

            fopts, sigma = filter_options(opts["filter"], opts["sigma"], grid)
            opts = opts.replace(sigma=sigma)
            cfg = (kind, bcfg, grid, opts["filter"], tuple(sorted(fopts.items())))
        elif method == "gram-wiener":
            cfg = _plan_wiener(kind, bcfg, cropped, grid, opts, arrays, info, lambda_rule)
        elif method == "gram-cg":
            cfg = _plan_gram_cg(kind, bcfg, cropped, grid, opts, arrays, info)
        else:
            cfg = _plan_gram_prior(method, kind, bcfg, cropped, grid, opts, arrays, info,
                                   lambda_rule)
    keep = None
    if wall is not None and wall.found:  # the same bins zeroed in every capture applied
        keep = (np.arange(start, stop)[None, :] >= wall.start[:, None])
        arrays["wall_keep"] = jnp.asarray(keep)
    fn = _compile(method, cfg, start, stop, keep is not None, factor)
    info.update(pure=True, options=opts, time_plan_s=_time.perf_counter() - t_start)
    return Plan(method, grid, bins, n_bins, opts, info, fn=fn, arrays=arrays)


def _compile(method, cfg, start, stop, mask_wall=False, factor=1):
    """The jitted apply: the bins the grid reaches (the wall return zeroed, ``factor`` bins
    summed), then the method (``cfg`` static)."""
    impl = _APPLY[method]

    def run(arrays, data, t0, scan_arrays):
        d, t0c = _crop(data, t0, start, stop, arrays["raw_bin_width"])
        if mask_wall:
            d = jnp.where(arrays["wall_keep"], d, jnp.zeros((), d.dtype))
        return impl(cfg, arrays, bin_data(d, factor), t0c, scan_arrays)

    return jax.jit(run)


def _plan_backprojection(kind, meas, grid, opts, arrays, dt):
    interp = opts.get("interp", "linear")
    if kind == "fast-confocal":
        from .baselines import fast_backprojector

        arrays["fbp"] = fast_backprojector(meas.scan, meas.time, grid, falloff=False,
                                           interp=interp, dtype=dt)
        return ()
    template = _template(meas.scan)
    bopts = dict(falloff=bool(opts.get("falloff", False)), interp=interp,
                 cosines=bool(opts.get("cosines", False)), pair_chunk=opts.get("pair_chunk"))
    return (template, meas.time, grid, bopts)


def _plan_wiener(kind, bcfg, meas, grid, opts, arrays, info, lambda_rule):
    """``meas``: the capture cropped to the plan's bins."""
    from .deconv import check_wiener_options

    boundary = opts["boundary"]
    check_wiener_options(boundary, opts["taper"])
    G = _plan_kernel(meas, grid, opts, arrays, info)
    rule = _plan_lambda(G, kind, bcfg, meas, opts, arrays, info, lambda_rule)
    return (kind, bcfg, rule, boundary, opts["taper"])


def _check_lambda_rule(lambda_rule):
    if lambda_rule not in (None, "apply", "plan"):
        raise ValueError(f"lambda_rule: expected 'apply' or 'plan', got {lambda_rule!r}")


def _plan_lambda(G, kind, bcfg, meas, opts, arrays, info, lambda_rule) -> str:
    """The Wiener ``λ``'s rule for the apply: ``"gcv"`` (GCV on each capture's
    backprojection, inside the apply) or ``"fixed"`` (``1/snr``, or GCV once on the planning
    capture with ``lambda_rule="plan"``; stored in ``arrays``). Says which in ``info``."""
    from .deconv import lambda_info

    _check_lambda_rule(lambda_rule)
    gcv = _is_gcv(opts["snr"])
    if gcv and lambda_rule != "plan":
        info["lambda_rule"] = "gcv on each capture's backprojection, inside the apply"
        return "gcv"
    b = None
    if gcv:
        full = jax.jit(functools.partial(_gram_rhs, kind, bcfg))
        b = full(arrays, meas.data, meas.time.t0, _scan_arrays(meas.scan))[1]
    lam = _fixed_lambda(G, b, opts["snr"], arrays)
    info["lambda_rule"] = "gcv on the planning capture, fixed" if gcv else "1/snr, fixed"
    info.update(lambda_info(G, lam))
    return "fixed"


def _plan_auto_lambda(G, kind, bcfg, meas, opts, arrays, info, lambda_rule, factor):
    """``(rule, factor)`` of the priors' ``snr="auto"`` for the apply: ``"auto"`` (GCV's and
    the photon noise's λ on each capture, inside the apply) or, with ``lambda_rule="plan"``,
    ``"fixed"`` (both once on the planning capture; the λ stored in ``arrays``, factor 1)."""
    from .deconv import lambda_info
    from .regularized import AUTO_RULE, auto_lambda, auto_lambda_info

    _check_lambda_rule(lambda_rule)
    scale = "" if factor == 1.0 else f" (gcv_scale {factor:g})"
    if lambda_rule != "plan":
        info["lambda_rule"] = AUTO_RULE + scale + "; on each capture, inside the apply"
        return "auto", factor

    def fixed(arrays, data, t0, scan_arrays):
        G, b, noise = _gram_rhs_and_noise(kind, bcfg, arrays, data, t0, scan_arrays)
        return auto_lambda(G, b, noise, data, boundary=opts["boundary"],
                           taper=float(opts["taper"]), gcv_scale=factor)

    lam, *parts = jax.jit(fixed)(arrays, meas.data, meas.time.t0, _scan_arrays(meas.scan))
    arrays["lam"] = jnp.asarray(lam, G.kernel_hat.real.dtype)
    info["lambda_rule"] = AUTO_RULE + scale + "; on the planning capture, fixed"
    info.update(lambda_info(G, float(lam)), **auto_lambda_info(lam, *parts))
    return "fixed", 1.0


def _is_gcv(snr) -> bool:
    return isinstance(snr, str) and snr == "gcv"


def _fixed_lambda(G, b, snr, arrays) -> float:
    """``λ`` by the methods' own rule (:func:`nlosjax.deconv.wiener_lambda`: ``1/snr``, or GCV
    on ``b``), stored in ``arrays`` for the apply."""
    from .deconv import wiener_lambda

    lam = wiener_lambda(G, b, snr, lambda _name, fn, *a: fn(*a))  # untimed
    arrays["lam"] = jnp.asarray(lam, G.kernel_hat.real.dtype)
    return lam


def _kernel_capture(meas, grid, opts, info):
    """The capture the sampled kernel is calibrated on: this one, or — for confocal points
    jittered around a lattice (one per node, each within half a pitch of it,
    :func:`nlosjax.lattice.nearest_lattice`) — that lattice, whose PSFs the fast confocal
    backprojection computes. Measured (``benchmarks/bench_jittered.py``, 32² points jittered
    by ±¼ and ±0.45 pitch, S and bunny at 10⁴ and 10⁶ photons, 2 cores): the lattice's
    kernel differs from the exact one by 3–4 % (its own convolutional error is ~18 %);
    gram-wiener's MIP IoU moved by −0.008…+0.014 and its depth RMSE by −1.5…+1.7 mm (as often
    better as worse; the same with the lattice centred as below), for 5–11× less calibration
    there; 64² points into 64³ planned and applied in 17 s on their first call (3.3× one
    backprojection; 21 s before the centring, ~6.5 minutes on the points themselves).
    ``kernel_options={"lattice_proxy": False}`` calibrates on the points themselves.

    The lattice is moved onto the grid's lateral centre when it sits within half a pitch of
    it (the footprint grid of jittered points is centred on their bounding box, not on their
    lattice), and a square lattice whose two pitches agree to 2 % gets their mean for both:
    then the calibration is mirror-symmetric and computes 9 PSFs of 27 (12 where the grid is
    not square: x and y mirrors only), for changes smaller than the jitter the proxy already
    stands in for."""
    from .lattice import nearest_lattice, proxy_nodes

    kopts = opts.get("kernel_options") or {}
    scan = meas.scan
    if (not isinstance(opts["kernel"], str) or opts["kernel"] != "sampled"
            or not kopts.get("lattice_proxy", True) or scan.kind != "confocal"
            or find_lattice(scan.sensor_points) is not None):
        return meas
    lat = nearest_lattice(scan.sensor_points)
    if lat is None:
        return meas
    centre = (np.asarray(grid.lo, np.float64) + np.asarray(grid.hi, np.float64))[:2] / 2
    nodes, pitch, move = proxy_nodes(lat, centre)
    proxy = Scan.confocal(nodes.astype(np.asarray(scan.sensor_points).dtype),
                          grid_shape=lat.shape)
    info["kernel_scan"] = {
        "lattice": tuple(lat.shape), "pitch_m": [float(v) for v in pitch],
        "max_deviation_m": lat.max_deviation,
        "max_deviation_pitches": lat.max_deviation / float(pitch.min()),
        "centred_by_m": [float(v) for v in move],
        "why": ("the points jitter around a lattice (each within half a pitch of its node): "
                "its kernel (fast PSFs) stands in for theirs, measured 3–4 % apart for "
                "jitter up to 0.45 pitch, reconstructions within 0.015 IoU; "
                "kernel_options={'lattice_proxy': False} calibrates on the points")}
    return Measurement(proxy, meas.time, meas.data)


def _plan_kernel(meas, grid, opts, arrays, info):
    from .backends import PLAN_KERNEL_OPTIONS, kernel_backend, psf_route
    from .deconv import gram_kernel, kernel_summary

    t = _time.perf_counter()
    kopts, windows = kernel_backend(opts.get("kernel_options"))
    capture = _kernel_capture(meas, grid, opts, info)
    if isinstance(opts["kernel"], str) and opts["kernel"] == "sampled":
        info["kernel_psfs"], info["kernel_psfs_reason"] = psf_route(
            capture.scan, capture.time,
            (opts.get("kernel_options") or {}).get("fast_bp", "auto"), bool(opts["falloff"]))
    k = gram_kernel(capture, grid, opts["kernel"],
                    falloff=bool(opts["falloff"]), interp=opts["interp"], kernel_options=kopts,
                    pair_chunk=opts.get("pair_chunk"), windows=windows,
                    plan_options=PLAN_KERNEL_OPTIONS)
    G = jax.block_until_ready(k.operator(grid, dtype=meas.data.dtype))
    info["time_kernel_s"] = _time.perf_counter() - t
    arrays["G"] = G
    energy = k.info.get("energy_fraction")
    info.update(kernel=k.method, fft_shape=G.fft_shape,
                kernel_error=None if energy is None else float(1.0 - energy),
                kernel_info=kernel_summary(k))
    return G


def _warm_start_rule(G, opts, arrays):
    """How the apply starts an iterative gram-* solve: ``None`` (from zero), or the Wiener
    solve with ``λ`` by GCV inside the apply (``"gcv"``) or fixed by ``snr`` (``"fixed"``,
    stored in ``arrays``)."""
    if opts["warm_start"] not in (None, "wiener"):
        raise ValueError(f"warm_start: expected None or 'wiener', got {opts['warm_start']!r}")
    if opts["warm_start"] is None:
        return None
    if _is_gcv(opts["snr"]):
        return "gcv"
    _fixed_lambda(G, None, opts["snr"], arrays)
    return "fixed"


def _plan_gram_cg(kind, bcfg, meas, grid, opts, arrays, info):
    from .deconv import check_cg_options

    rtol = check_cg_options(opts["rtol"], opts["solver"], opts["warm_start"])
    G = _plan_kernel(meas, grid, opts, arrays, info)
    warm = _warm_start_rule(G, opts, arrays)
    start = {None: "zero", "gcv": "the Wiener solution (λ by GCV)",
             "fixed": "the Wiener solution (λ = 1/snr)"}[warm]
    ke = info.get("kernel_error")
    vs = "" if ke is None else (f", {'under' if rtol < ke else 'not under'} the kernel's "
                                f"error {ke:.3g}")
    info["solver"] = (f"{opts['solver']} on the Gram operator (its exact adjoint), from {start}, "
                      f"rtol {rtol} (LSMR's backward error{vs}), at most "
                      f"{int(opts['max_steps'])} steps; gradients through the solution")
    return (kind, bcfg, rtol, int(opts["max_steps"]), opts["solver"], warm)


def _plan_gram_prior(method, kind, bcfg, meas, grid, opts, arrays, info, lambda_rule):
    from .regularized import check_snr, is_auto, lambda_factor, prior_solver, weights_of

    prior, solver = prior_solver(method, opts)
    G = _plan_kernel(meas, grid, opts, arrays, info)
    factor = lambda_factor(opts)
    if is_auto(check_snr(opts["snr"])):
        rule, factor = _plan_auto_lambda(G, kind, bcfg, meas, opts, arrays, info, lambda_rule,
                                         factor)
    else:
        rule = _plan_lambda(G, kind, bcfg, meas, opts, arrays, info, lambda_rule)
        if factor != 1.0:
            info["lambda_rule"] = f"{factor:g} × " + info["lambda_rule"]
    info["weights"] = weights_of(opts)
    how = ""
    if getattr(solver, "accelerate", False):
        how = " with momentum (fast ADMM with restart)"
    elif getattr(solver, "relax", 1.0) != 1.0:
        how = f" over-relaxed by {solver.relax:g}"
    info["solver"] = (f"{type(solver).__name__}{how} on the Wiener problem with priors, from "
                      f"{'the Wiener solution' if opts['warm_start'] else 'zero'}, rtol "
                      f"{solver.rtol}, at most {solver.max_steps} steps; gradients through "
                      f"the solution (implicit: the root of the proximal-gradient map's "
                      f"preconditioned residual)")
    if method == "gram-fista":  # what the converged flag will say, and why
        info["solver"] += ("; FISTA's rate on this problem is set by its condition number "
                           "(1 + λ)/λ, 10⁴–10⁸ here: of order its square root in steps, where "
                           "gram-admm (the u-update exact in the Fourier domain) takes tens")
    info["differentiable"] = True
    return (kind, bcfg, prior, solver, rule, factor, opts["boundary"], float(opts["taper"]),
            opts["warm_start"])


def _plan_phasor(meas, grid, opts, info):
    from .baselines.phasor import phasor_setup

    st = phasor_setup(meas.scan, meas.time, grid, wavelength=opts["wavelength"],
                      cycles=opts["cycles"], propagation=opts["propagation"],
                      output=opts["output"], dtype=opts.get("dtype"))
    pinfo = st.info()
    info.update(backprojection=None if st.propagation == "rsd" else "voxel",
                backprojection_reason=pinfo["propagation_reason"], phasor=pinfo)
    if "fft_shape" in pinfo:
        info["fft_shape"] = pinfo["fft_shape"]
    return (st, _template(meas.scan), meas.time), float(st.wavelength)


def _plan_lattice_method(method, meas, grid, opts, arrays, info):
    from .baselines.lct import _confocal_input, lct_setup

    if opts.get("nmo"):
        raise ValueError(f"nmo: a plan of {method} needs a confocal capture; convert with "
                         "nlosjax.baselines.nmo_to_confocal first, then plan")
    _, lat = _confocal_input(meas, False)
    info.update(backprojection=None, backprojection_reason=f"{method} resamples the lattice")
    if method == "lct":
        st = lct_setup(meas.scan, meas.time, lat, grid, snr=opts["snr"],
                       falloff=opts["falloff"], radiometric=opts["radiometric"],
                       interp=opts["interp"], n_v=opts["n_v"], dtype=opts.get("dtype"))
        arrays["lct"] = st.arrays()
        info["fft_shape"] = st.shape
        info["lct"] = st.info()
    else:
        from .baselines.fk import fk_setup

        st = fk_setup(meas.scan, meas.time, lat, grid, falloff=opts["falloff"],
                      interp=opts["interp"], dtype=opts.get("dtype"))
        arrays["fk"] = st.arrays()
        info["fft_shape"] = st.shape
        info["fk"] = st.info()
    return st


def reconstruct(measurement: Measurement, grid: VolumeGrid | None = None,
                method: str | None = None,
                *, crop_time: bool = True, max_shape=(128, 128, 128), memory_limit=None,
                check_memory: bool = True, exclude_wall: bool = True,
                time_binning=1, backprojection: str = "auto", **options) -> Reconstruction:
    """Reconstruct an albedo volume from a measurement: :func:`plan`, then its pure apply.

    For the methods of :data:`PURE_METHODS` this is ``plan(...)`` and the plan applied to the
    measurement (one compiled program; ``info`` is the plan's, with ``time_plan_s`` — the host
    side: kernel, setup — and ``time_apply_s``, compilation included on a first call). The
    other methods, and captures whose data are sharded over pairs (their sharded backends
    dispatch eagerly), run stage by stage (:func:`nlosjax.staged.run_method`, each
    stage timed).

    Parameters
    ----------
    measurement : Measurement
    grid : VolumeGrid, optional
        Voxel grid. Derived from the data when omitted (:func:`nlosjax.grids.default_grid`:
        the scan's lateral footprint, the depths the time window reaches, voxels of half a bin).
    method : str, optional
        One of ``nlosjax.reconstruction.METHODS`` (``"bp"``, ``"fbp"``, and the methods of the
        solver modules as they are imported). ``None`` (default): :func:`default_method`
        (``"gram-wiener"``); ``info["method_reason"]`` says why.
    crop_time : bool
        Drop the time bins that no voxel of the grid can reach before reconstructing.
    exclude_wall : bool
        Find the relay wall's direct return and zero it and its tail
        (:func:`nlosjax.grids.find_wall_return`; ``info["wall_return"]`` says what was found);
        a derived grid then starts where the tail ends.
    time_binning : int or "grid"
        Sum that many consecutive time bins after the crop (default 1: the bins as
        measured); ``"grid"`` sums as many as one voxel step of path spans — faster on
        captures binned far finer than the grid, at a measured cost in accuracy
        (:func:`nlosjax.grids.choose_time_binning`). ``info["time_binning"]`` says what was
        done.
    max_shape : tuple
        Upper bound on the derived grid's shape.
    memory_limit : int or str, optional
        Bytes the run may use on its device (``8e9``, ``"8GB"``, ``"512MiB"``); default
        :func:`nlosjax.memory.device_memory_limit` (``NLOSJAX_DEVICE_MEMORY``, else the
        device's limit, else the host's memory shared among its devices).
    check_memory : bool
        Estimate the run's peak memory first (:func:`nlosjax.budget.memory_budget`: shapes
        only, no compilation, milliseconds) and refuse it when it exceeds ``memory_limit``.
        ``False`` skips the check.
    backprojection : {"auto", "fast-confocal", "voxel"}
        For ``bp``, ``fbp`` and the gram-* methods: as for :func:`plan` (``"auto"``: the
        O(n³ log n) confocal backprojection where it applies, else the exact voxel-driven one;
        ``info["backprojection_reason"]`` says which and why).
    **options
        Method options (``falloff``, ``interp``, ``filter``, ...); unknown ones raise.

    Returns
    -------
    Reconstruction
        ``info["memory"]``: the estimate (``estimate_bytes``, ``limit_bytes``, the peak
        ``stage``) when the check ran.

    Raises
    ------
    nlosjax.memory.MemoryPlanError
        (a ``ValueError``) when the estimate exceeds the limit, before anything runs; its
        message names the need, the biggest arrays and the remedies that fit (a smaller
        grid, pair chunking, fewer bins, sharding over devices); ``.plan`` holds the estimate.
    ValueError
        For an unknown method or option, or an invalid value.
    """
    check_measurement(measurement)
    common = dict(crop_time=crop_time, max_shape=max_shape, memory_limit=memory_limit,
                  check_memory=check_memory, exclude_wall=exclude_wall,
                  time_binning=time_binning)
    name = default_method(measurement)[0] if method is None else method
    # nmo converts the scan before LCT/f-k (no plan of its own); sharded data dispatch to
    # their sharded backends eagerly
    eager = (name not in PURE_METHODS or _data_devices(measurement.data)[1] > 1
             or bool(options.get("nmo", False)))
    if eager:
        if backprojection not in BACKPROJECTIONS:
            raise ValueError(f"backprojection: expected one of {BACKPROJECTIONS}, got "
                             f"{backprojection!r}")
        if backprojection != "auto":  # the eager bp/fbp are voxel-driven; gram-* choose
            if name.startswith("gram-"):
                options = {**options, "fast_bp": backprojection == "fast-confocal"}
            elif name not in ("bp", "fbp") or backprojection == "fast-confocal":
                raise ValueError(f"backprojection={backprojection!r}: not available for "
                                 f"method {name!r} on this capture (sharded data run the "
                                 "voxel-driven backprojection)")
        return run_method(measurement, grid, method, **common, **options)
    if grid is not None and not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid or None, got {type(grid).__name__}")
    t_start = _time.perf_counter()
    wall = None
    if exclude_wall is True:  # found once: the plan's key and the plan both need it
        wall = find_wall_return(measurement.scan, measurement.time, measurement.data)
    key = _plan_key(measurement, grid, method, backprojection, common, options, wall)
    p = _PLANS.get(key)
    cached = p is not None
    if cached:
        _PLANS.move_to_end(key)
    else:
        p = plan(measurement, grid, method, backprojection=backprojection, _wall=wall,
                 **common, **options)
        if key is not None:
            _PLANS[key] = p
            while len(_PLANS) > _PLAN_CACHE_SIZE:
                _PLANS.popitem(last=False)
    t_plan = _time.perf_counter()
    albedo, aux = jax.block_until_ready(
        p.apply_with_info(measurement.data, measurement.time.t0, measurement.scan))
    t_end = _time.perf_counter()
    # the plan's info is shared by every result it gives: copy its nested entries
    own = {k: dict(v) if isinstance(v, dict) else v for k, v in p.info.items()}
    info = {**own, **_host_values(p, aux), "plan_reused": cached,
            "time_plan_s": t_plan - t_start, "time_apply_s": t_end - t_plan,
            "time_total_s": t_end - t_start}
    return Reconstruction(albedo=albedo, grid=p.grid, info=info)


# reconstruct keeps its last plans: another call on the same geometry with the same options
# (a warm call, a second capture of the same setup) applies the compiled program again instead
# of planning and compiling anew (each plan's apply is its own jitted function). Two: a plan
# holds its kernel spectrum and backprojector (hundreds of MB on a 128³ grid)
_PLAN_CACHE_SIZE = 2
_PLANS: collections.OrderedDict = collections.OrderedDict()


def _plain(v) -> bool:
    """Whether ``v`` is made of values whose repr identifies them (no arrays, no objects)."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return True
    if isinstance(v, (tuple, list)):
        return all(_plain(x) for x in v)
    if isinstance(v, dict):
        return all(isinstance(k, str) and _plain(x) for k, x in v.items())
    return False


def _plan_key(measurement, grid, method, backprojection, common, options, wall):
    """A digest of everything a plan depends on — the geometry (points, normals, time axis),
    the data's shape and dtype, the grid, the options and the wall return found in the data —
    or ``None`` when an option is not a plain value (a Kernel object, an array) or the plan
    would read the data themselves (``lambda_rule="plan"``)."""
    if not (_plain(options) and _plain(common)) or options.get("lambda_rule") == "plan":
        return None
    kopts = options.get("kernel_options") or {}
    if kopts.get("cache") is False or os.environ.get("NLOSJAX_NO_CACHE"):
        return None  # asked to calibrate afresh: no plan is reused either
    h = hashlib.sha256()
    scan, time = measurement.scan, measurement.time
    parts = [repr((method, backprojection, sorted(common.items()), sorted(options.items()),
                   scan.kind, scan.grid_shape, float(time.t0), float(time.bin_width),
                   time.n_bins, tuple(measurement.data.shape), str(measurement.data.dtype)))]
    if grid is not None:
        parts.append(repr((tuple(np.asarray(grid.lo).tolist()),
                           tuple(np.asarray(grid.hi).tolist()), tuple(grid.shape))))
    for s in parts:
        h.update(s.encode())
    for a in _scan_arrays(scan):
        h.update(b"-" if a is None else np.ascontiguousarray(np.asarray(a)).tobytes())
    if wall is not None:
        h.update(repr(wall.found).encode())
        h.update(np.ascontiguousarray(wall.start).tobytes())
    return h.hexdigest()


def _host_values(p: Plan, aux: dict) -> dict:
    """The apply's diagnostics as ``info`` entries (Python numbers)."""
    from .deconv import _info, lambda_info
    from .regularized import _sol_info

    out = {}
    # a fixed Wiener λ is the plan's (host) value; the priors' λ is scaled in the apply
    if "lambda" in aux and ("lambda" not in p.info or "solution" in aux):
        out.update(lambda_info(p._arrays["G"], float(aux["lambda"])))
    if "solution" in aux:  # the iterative priors: their Solution, less its value
        out.update(_sol_info(aux["solution"]))
    if "lambda_noise" in aux:  # the priors' snr="auto"
        from .regularized import auto_lambda_info

        out.update(auto_lambda_info(aux["lambda"], aux["lambda_gcv"], aux["lambda_noise"],
                                    aux["counts"]))
    solver = {k: v for k, v in aux.items()
              if k not in ("lambda", "warm_start_lambda", "solution", "lambda_gcv",
                           "lambda_noise", "counts")}
    if solver:
        out.update(_info(solver))
    if "warm_start_lambda" in aux:
        out["warm_start_lambda"] = float(aux["warm_start_lambda"])
    return out
