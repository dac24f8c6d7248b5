"""Autodiff doing real work: tuning regularisation weights and calibrating geometry.

* Supervised tuning on simulations with ground truth: the gradient of a validation loss with
  respect to the prior weights through the solver, by unrolling (:func:`hypergradient`,
  ``mode="unrolled"``) or by implicit differentiation of the solution's fixed point
  (``mode="implicit"``); the Wiener ``λ`` in closed form (:func:`tune_wiener`).
* Unsupervised choice for real data: generalised cross-validation of the Wiener filter in the
  backprojected-data domain (:func:`gcv_wiener`), exact for the circulant model.
* Calibration: a global time offset ``t0`` and an intensity scale by Gauss–Newton on
  ``‖s·A(t0)ρ − i‖²`` for a scene of known geometry (:func:`calibrate_time_offset`).
* Self-calibration of real captures: a global time offset (and a bin-width scale) that
  maximises the focus of the plan's reconstruction (:func:`autofocus`), by a coarse search and
  the focus measure's gradient through the plan's pure apply.

The GCV rule lives in the core (:mod:`nlosjax.gcv`, re-exported here); this module sits above
the core beside the planner (:func:`autofocus` plans).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .gcv import choose_wiener_lambda, gcv_wiener
from .geometry import VolumeGrid
from .gram import GramOperator
from .measurement import Measurement
from .operators import forward
from .solvers import implicit_solve, solve

__all__ = ["scale_invariant_error", "hypergradient", "tune_wiener", "gcv_wiener",
           "choose_wiener_lambda", "calibrate_time_offset", "focus_measure", "warp_time",
           "autofocus", "AutofocusError", "wall_time_shift", "offset_sensitivity"]


def scale_invariant_error(x, gt):
    """``min_α ‖α x − gt‖² / ‖gt‖²`` (reconstructions have an arbitrary global scale)."""
    xx = jnp.vdot(x, x)
    alpha = jnp.vdot(x, gt) / jnp.where(xx > 0, xx, 1.0)
    r = alpha * x - gt
    return jnp.vdot(r, r) / jnp.vdot(gt, gt)


def hypergradient(solver, make_problem, theta, gt, *, mode: str = "implicit", x0=None):
    """Validation loss ``scale_invariant_error(x*(θ), gt)`` and its gradient in ``θ``.

    Parameters
    ----------
    solver : FISTA or ADMM
    make_problem : callable
        ``θ ↦ LeastSquares`` (θ a pytree of weights, e.g. ``{"l1": …, "tv": …}``).
    mode : {"implicit", "unrolled"}
        ``"unrolled"`` differentiates through every iteration (``solve(..., unroll=True)``);
        ``"implicit"`` differentiates the fixed point of the proximal-gradient map (jaxopt's
        ``custom_fixed_point``), independent of the iteration count.

    The loss and its gradient are compiled as one program, once per ``solver``,
    ``make_problem`` (the same callable object) and ``mode``, and the shapes of ``θ``, ``gt``
    and ``x0``: a tuning loop that calls it again with new weights reuses it.
    """
    if mode not in ("implicit", "unrolled"):
        raise ValueError(f"mode: expected 'implicit' or 'unrolled', got {mode!r}")
    # weights as arrays: a Python float would be a static argument, compiled once per value
    theta = jax.tree.map(jnp.asarray, theta)
    return _hypergradient(solver, make_problem, theta, jnp.asarray(gt), mode,
                          None if x0 is None else jnp.asarray(x0))


@eqx.filter_jit
def _hypergradient(solver, make_problem, theta, gt, mode, x0):
    # Eagerly, the backward pass's linear solve and the prox-gradient map's derivative ran op
    # by op: 6.6 s for the first call on a 6×6×4 problem and 1.0 s for each one after it,
    # against 1.7 s and 0.01 s compiled as one program.
    if mode == "unrolled":
        def loss(th):
            return scale_invariant_error(solve(solver, make_problem(th), x0, unroll=True).value,
                                         gt)
    else:
        def loss(th):
            return scale_invariant_error(implicit_solve(solver, make_problem, th, x0), gt)
    return jax.value_and_grad(loss)(theta)


def tune_wiener(G: GramOperator, b, gt, *, log_lam0: float = -4.0, max_steps: int = 50):
    """Supervised Wiener ``λ`` (relative to ``max|f̂|²``) minimising the validation error.

    Minimises over ``log₁₀ λ`` with optimistix BFGS, gradients by autodiff through the
    Fourier-domain solve. Returns ``(lam, error)``.
    """
    import optimistix as optx

    def loss(p, _):
        return scale_invariant_error(G.wiener(b, 10.0 ** p[0]), gt)

    sol = optx.minimise(loss, optx.BFGS(rtol=1e-6, atol=1e-8), jnp.asarray([log_lam0]),
                        max_steps=max_steps, throw=False)
    lam = 10.0 ** sol.value[0]
    return lam, loss(sol.value, None)


def calibrate_time_offset(meas: Measurement, grid: VolumeGrid, albedo, *, t0_init=None,
                          fit_scale: bool = True, interp: str = "linear", max_steps: int = 30):
    """Fit a global time offset (and an intensity scale) for a scene of known albedo.

    Minimises ``‖s · A(t0) ρ − i‖²`` over ``t0`` (m of path; and ``s``) by optimistix
    Gauss–Newton; ``A(t0)`` uses linear time interpolation so the residual is differentiable
    in ``t0``. The search must start within about one pulse width of the answer (the residual
    is not convex in ``t0`` far from it).

    Returns
    -------
    dict
        ``t0`` (m), ``scale``, ``shift`` (``t0 − t0_init``, m), ``converged``, ``steps``.
    """
    import optimistix as optx

    if interp != "linear":
        raise ValueError("interp: calibration needs 'linear' (nearest has no t0 derivative)")
    t_init = float(meas.time.t0 if t0_init is None else t0_init)
    data = meas.data
    rho = jnp.asarray(albedo, data.dtype)
    norm = jnp.sqrt(jnp.vdot(data, data))

    def model(t0, s):
        t = eqx.tree_at(lambda a: a.t0, meas.time, jnp.asarray(t0, data.dtype))
        return s * forward(meas.scan, t, grid, rho, falloff=True, interp=interp)

    pred0 = model(t_init, 1.0)
    s0 = jnp.vdot(pred0, data) / jnp.maximum(jnp.vdot(pred0, pred0), jnp.finfo(data.dtype).tiny)

    def residual(p, _):
        s = s0 * jnp.exp(p[1]) if fit_scale else s0
        return (model(t_init + p[0], s) - data) / norm

    sol = optx.least_squares(residual, optx.GaussNewton(rtol=1e-8, atol=1e-10),
                             jnp.zeros(2, data.dtype), max_steps=max_steps, throw=False)
    p = sol.value
    return {"t0": t_init + float(p[0]), "shift": float(p[0]),
            "scale": float(s0 * jnp.exp(p[1])) if fit_scale else float(s0),
            "converged": bool(sol.result == optx.RESULTS.successful),
            "steps": int(sol.stats["num_steps"])}



def focus_measure(volume):
    """The focus of a reconstruction: the normalised fourth moment ``n·Σu⁴ / (Σu²)²`` of its
    non-negative part smoothed along depth, ``u = max(ρ, 0) ∗ [1, 4, 6, 4, 1]/16`` (z).

    1 for a constant volume, ``n`` for a single bright voxel; invariant to the volume's scale
    (a reconstruction's global scale is arbitrary). The binomial along z (σ = 1 voxel) keeps
    the measure from rippling with a thin surface's placement between two voxel layers, and
    the clip from rewarding the negative side lobes of a deconvolution. Differentiable.

    Parameters
    ----------
    volume : (n_x, n_y, n_z) array

    Returns
    -------
    scalar array
    """
    v = jnp.maximum(volume, 0)
    k = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16
    # zero-padded "same" convolution along z, written out: jax.scipy.signal.convolve refuses a
    # volume with fewer depth slices than the kernel has taps
    n = v.shape[2]
    p = jnp.pad(v, ((0, 0), (0, 0), (2, 2)))
    u = sum(float(k[i]) * p[:, :, i:i + n] for i in range(5))
    u2 = jnp.square(u)
    s2 = jnp.sum(u2)
    return u2.size * jnp.sum(jnp.square(u2)) / jnp.where(s2 > 0, s2 * s2, 1.0)


def warp_time(data, bin_width, shift, scale=1.0):
    """Transients resampled onto their own bins under a corrected time axis.

    Bin ``i`` of ``data`` stands for path ``t0 + (i + ½)·w``; if the true axis starts at
    ``t0 + shift`` with bins ``scale·w`` wide, reference bin ``j`` holds what ``data`` holds
    at the fractional bin ``(j + ½ − shift/w)/scale − ½``. The shift is a band-limited delay
    (a phase ramp on the zero-padded FFT of each transient: no bin is blurred, whatever the
    fraction, so the focus does not ripple with it); a scale ≠ 1 then reads the delayed
    transients by linear interpolation (zero outside). Differentiable in ``shift`` and
    ``scale``.

    Parameters
    ----------
    data : (n_pairs, n_bins) array
    bin_width : float
        ``w``, m of path.
    shift : scalar
        Correction to the time origin, m of path (positive: the photons travelled further
        than the axis says).
    scale : scalar
        Relative correction to the bin width.

    Returns
    -------
    (n_pairs, n_bins) array
    """
    n = data.shape[-1]
    m = 2 * n  # the delay wraps around the padded axis, not into the transient
    f = jnp.fft.rfftfreq(m).astype(data.dtype)
    s = jnp.asarray(shift, data.dtype) / (jnp.asarray(scale, data.dtype) * bin_width)
    ramp = jnp.exp(-2j * jnp.pi * f * s)
    delayed = jnp.fft.irfft(jnp.fft.rfft(data, m, axis=-1) * ramp[None, :], m, axis=-1)[..., :n]
    if isinstance(scale, int | float) and scale == 1.0:
        return delayed.astype(data.dtype)
    j = jnp.arange(n, dtype=data.dtype)
    x = (j + 0.5) / scale - 0.5
    i0 = jnp.floor(x)
    a = jnp.broadcast_to(x - i0, data.shape)
    i0 = i0.astype(jnp.int32)
    zero = jnp.zeros((), data.dtype)

    def at(i):
        inside = (i >= 0) & (i < n)
        return jnp.where(inside, jnp.take(delayed, jnp.clip(i, 0, n - 1), axis=-1), zero)

    return (at(i0) * (1 - a) + at(i0 + 1) * a).astype(data.dtype)


class AutofocusError(ValueError):
    """The focus curve has no interior maximum in the searched window: the capture does not
    fix the fitted value there (``curve`` holds the ``(shifts, focus)`` it measured)."""

    def __init__(self, message, curve):
        super().__init__(message)
        self.curve = curve


_FITS = ("t0", "scale")


def _check_fit(fit):
    if isinstance(fit, str):
        fit = (fit,)
    fit = tuple(fit)
    if not fit or any(f not in _FITS for f in fit) or len(set(fit)) != len(fit) \
            or "t0" not in fit:
        raise ValueError(f"fit: expected ('t0',) or ('t0', 'scale') (the scale is refined "
                         f"beside the offset), got {fit!r}")
    return tuple(f for f in _FITS if f in fit)


def _fixed_lambda_plan(plan_fn, m, options, p):
    """``p`` with its per-capture λ (gram-wiener's GCV, the priors' ``"auto"``) frozen at this
    capture's value: the focus must not jump where the choice moves to the next rung of its
    ladder (nor where the resampled transients stop being integer counts)."""
    if "snr" in options or p.options.get("snr", None) not in ("gcv", "auto"):
        return p, None
    _, aux = p.apply_with_info(m.data, m.time.t0, m.scan)
    if "lambda" not in aux:
        return p, None
    lam = float(aux["lambda"])
    return plan_fn(m, p.grid, p.method, crop_time=False, exclude_wall=False, snr=1.0 / lam,
                   **options), lam


def autofocus(measurement: Measurement, grid: VolumeGrid | None = None, *, fit=("t0",),
              method: str | None = None, search: float = 0.1, n_grid: int = 21,
              max_evaluations: int = 40, prominence: float = 0.05, anchor: str = "auto",
              **options) -> Measurement:
    """Fit a global time offset (and a bin-width scale) that brings the reconstruction into
    focus, with no ground truth.

    The direct wall return is found and zeroed once (:func:`nlosjax.grids.find_wall_return`)
    so the focus cannot follow the wall. Where the capture holds that return (``anchor=
    "auto"``, the default, or ``"wall"``), it fixes the offset by itself: the first bounce
    arrives at each pair's direct path ``|l − s|``, so its peak's place on the declared axis
    is the axis' error, to about half a bin, with no reconstruction (``evaluations`` 0;
    ``fit=("t0", "scale")`` starts the focus search there). A time offset of a confocal scan
    mostly moves the scene in depth: it changes the paths at the aperture's edge against
    those at its centre by only ``δ·(1 − cos θ)`` (``θ`` the widest angle from the grid's
    mid depth to the scan, :func:`offset_sensitivity`): for 5 cm, 1.5 bins on SU as the LCT
    code bins it and 0.4 bins on the toy, where the focus curves stay within 7 % over
    ±10 cm, so the focus alone does not fix it to a cm there. Without a return (``"focus"``, or
    ``"auto"`` on a gated capture), the capture is planned once (``method``, ``grid``
    and ``options`` as for :func:`nlosjax.plan`; the whole time axis kept, gram-wiener's GCV
    ``λ`` frozen at the capture's own value, which one apply before the search finds; the
    plan is then made again with it, its kernel from the cache) and every candidate axis is
    applied to that plan by resampling the transients onto its bins (:func:`warp_time`).
    :func:`focus_measure` of the reconstruction is searched on ``n_grid`` offsets over
    ``±search`` m of path; from the best, optimistix BFGS on ``−log focus`` refines the
    fitted values by the gradient through the plan's pure apply, within ``max_evaluations``
    evaluations in all (the search's included) and within one search step of the best
    offset.

    A t0 error turns a smooth surface into its offset surface, which is as sharp: the focus
    is carried by edges, small features and radiometry, and on captures of large smooth or
    planar objects it can be flat or rise monotonically over the whole window. Then no value
    is fitted: :class:`AutofocusError` says so (with the curve).

    Parameters
    ----------
    measurement : Measurement
    grid : VolumeGrid, optional
        The reconstruction grid (default: the plan's, derived from the capture).
    fit : ("t0",) or ("t0", "scale")
        What to fit: the time origin (m of path), and a relative bin-width scale beside it
        (refined by the gradient only, from 1; measured on a simulation of point targets,
        a 3 % error in the declared bin width was not recovered: the scale trades against
        t0 over a scene's depth, so fit it only where the offset alone leaves the scene
        visibly out of focus).
    method : str, optional
        The reconstruction whose focus is measured (default: the plan's choice).
    search : float
        Half-width (m of path) of the coarse search over the offset.
    n_grid : int
        Offsets in the coarse search (≥ 3).
    max_evaluations : int
        Evaluations of the plan in all (coarse search and gradient steps).
    prominence : float
        How far (natural log) the focus at the best offset must rise above the focus at both
        ends of the window; a flatter curve fixes no offset.
    anchor : {"auto", "wall", "focus"}
        What fixes ``t0``: the direct wall return where one is found (``"auto"``), the wall
        return or an error (``"wall"``), the focus only (``"focus"``).

    Returns
    -------
    Measurement
        ``measurement`` (its data unchanged, the wall return included) with its time axis
        corrected; ``metadata["autofocus"]`` (JSON) records the fit: the fitted values, the
        shift, the coarse search's focus curve, the evaluations (each gradient step one),
        whether the refinement converged, the wall return found, gram-wiener's frozen λ,
        and ``anchor`` (``"wall return"`` or ``"focus"``).

    Raises
    ------
    AutofocusError
        The focus curve's maximum lies on the edge of the searched window, or stands less than
        ``prominence`` above both its ends (the message says how far an offset of ``search``
        moves the paths across the aperture); ``anchor="wall"`` and no return found.
    """
    import optimistix as optx

    from .planning import plan as plan_fn
    from .reconstruction import without_wall_return

    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    fit = _check_fit(fit)
    if not (isinstance(search, int | float) and search > 0):
        raise ValueError(f"search: expected a positive half-width in m of path, got {search!r}")
    if not (isinstance(n_grid, int) and n_grid >= 3):
        raise ValueError(f"n_grid: expected an integer ≥ 3, got {n_grid!r}")
    if not (isinstance(max_evaluations, int) and max_evaluations >= n_grid):
        raise ValueError(f"max_evaluations: expected an integer ≥ n_grid = {n_grid}, got "
                         f"{max_evaluations!r}")
    if anchor not in _ANCHORS:
        raise ValueError(f"anchor: expected one of {_ANCHORS}, got {anchor!r}")
    m, wall = without_wall_return(measurement, True)
    wall_shift = None if anchor == "focus" else wall_time_shift(wall, m.time)
    if anchor == "wall" and wall_shift is None:
        raise AutofocusError(f"autofocus: anchor='wall' but the capture holds no direct wall "
                             f"return ({wall.reason})", None)
    if wall_shift is not None:
        m = m.with_data(m.data, type(m.time)(float(m.time.t0) + wall_shift, m.time.bin_width,
                                             m.time.n_bins))
        if fit == ("t0",):
            return _corrected(measurement, m.time, {
                "fit": list(fit), "anchor": "wall return", "t0": float(m.time.t0),
                "shift_m": wall_shift, "scale": 1.0, "method": None, "measure": None,
                "lambda": None, "evaluations": 0, "converged": True,
                "wall_return": wall.info(), "curve": None})
    data = jnp.asarray(m.data)
    if not jnp.issubdtype(data.dtype, jnp.floating):
        data = data.astype(jnp.float32)
    m = m.with_data(data)
    p = plan_fn(m, grid, method, crop_time=False, exclude_wall=False, **options)
    p, lam = _fixed_lambda_plan(plan_fn, m, options, p)
    if not p.pure:
        raise ValueError(f"method: {p.method!r} has no pure apply to differentiate; pick one "
                         "of the planned methods (e.g. gram-wiener, bp, lct, fk)")
    w = float(m.time.bin_width)
    t0 = m.time.t0
    step = 2 * search / (n_grid - 1)

    # the parameters in units of order one: the offset in search steps, the scale in percent
    def focus(params, d):
        scale = 1.0 + params[1] * 0.01 if len(fit) == 2 else 1.0
        return focus_measure(p.apply(warp_time(d, w, params[0] * step, scale), t0, m.scan))

    curve_fn = jax.jit(lambda k, d: focus(jnp.zeros(len(fit), d.dtype).at[0].set(k), d))
    ks = np.arange(n_grid) - (n_grid - 1) / 2
    values = np.array([float(curve_fn(jnp.asarray(k, data.dtype), data)) for k in ks])
    best = int(np.argmax(values))
    curve = {"shift_m": (ks * step).tolist(), "focus": values.tolist()}
    spread = offset_sensitivity(m.scan, p.grid)
    moved = (f"an offset of {search:g} m moves the paths at the aperture's edge against its "
             f"centre by only {spread * search * 1e3:.3g} mm ({spread * search / w:.2g} bins) "
             "and otherwise moves the scene in depth")
    if best in (0, n_grid - 1):
        raise AutofocusError(
            f"autofocus: the focus of {p.method} is largest at the edge of the search "
            f"({ks[best] * step:+.4g} m of ±{search:g} m of path): the capture does not fix "
            f"t0 within it ({moved}); widen search, or calibrate the offset another way (the "
            "wall return, a target of known depth)", curve)
    rise = np.log(values[best]) - np.log(max(values[0], values[-1]))
    if not rise >= prominence:
        raise AutofocusError(
            f"autofocus: the focus of {p.method} is flat over ±{search:g} m of path (its "
            f"peak, {ks[best] * step:+.4g} m, stands {rise:.3g} above the window's ends, less "
            f"than prominence={prominence:g}): the capture does not fix t0 within it "
            f"({moved}); calibrate the offset another way (the wall return, a target of known "
            "depth)", curve)

    def loss(params, d):
        return -jnp.log(focus(params, d))

    x0 = jnp.zeros(len(fit), data.dtype).at[0].set(float(ks[best]))
    budget = max_evaluations - n_grid
    converged, steps = False, 0
    x = x0
    if budget > 0:
        sol = optx.minimise(loss, optx.BFGS(rtol=1e-4, atol=1e-4), x0, args=data,
                            max_steps=budget, throw=False)
        steps = int(sol.stats["num_steps"])
        converged = bool(sol.result == optx.RESULTS.successful)
        # a step past the neighbouring offsets left the peak the search found: keep that one
        if np.all(np.isfinite(np.asarray(sol.value))) and abs(float(sol.value[0] - x0[0])) <= 1:
            x = sol.value
        else:
            converged = False
    x = np.asarray(x, np.float64)
    shift = float(x[0] * step)
    scale = float(1.0 + x[1] * 0.01) if len(fit) == 2 else 1.0
    new_time = type(m.time)(float(t0) + shift, w * scale, m.time.n_bins)
    total = shift + (wall_shift or 0.0)
    record = {"fit": list(fit), "anchor": "focus" if wall_shift is None else
              "wall return, then focus", "t0": float(t0) + shift, "shift_m": total,
              "scale": scale, "method": p.method, "measure": "nlosjax.tuning.focus_measure",
              "lambda": lam, "evaluations": n_grid + steps, "converged": converged,
              "wall_return": None if wall is None else wall.info(), "curve": curve}
    return _corrected(measurement, new_time, record)


_ANCHORS = ("auto", "wall", "focus")


def _corrected(measurement, time, record):
    import json

    from ._json import to_jsonable
    return measurement.with_data(measurement.data, time,
                                 autofocus=json.dumps(to_jsonable(record)))


def wall_time_shift(wall, time) -> float | None:
    """The correction to ``t0`` (m of path) that the direct wall return gives, or ``None``
    when none was found (``wall``: :func:`nlosjax.grids.find_wall_return`).

    The first bounce arrives at each pair's direct path; the return's peak bin starts
    ``wall.peak_m`` past it on the declared axis, so the axis' origin is off by the peak bin's
    centre, ``peak_m + w/2`` (the peak lies within that bin: half a bin either way).
    """
    if wall is None or not wall.found:
        return None
    return -(float(wall.peak_m) + float(time.bin_width) / 2)


def offset_sensitivity(scan, grid: VolumeGrid) -> float:
    """``1 − cos θ``: how much a time offset ``δ`` of a scan changes the paths at its widest
    angle ``θ`` (from the grid's centre to the farthest sensor point) against those straight
    ahead, per metre of ``δ`` — after the depth shift that absorbs the rest. What a focus
    measure can see of a wrong ``t0``."""
    pts = np.asarray(scan.sensor_points, np.float64)
    c = (np.asarray(grid.lo, np.float64) + np.asarray(grid.hi, np.float64)) / 2
    d = pts - c[None, :]
    z = np.abs(d[:, 2])
    r = np.sqrt(np.sum(d[:, :2] ** 2, axis=1))
    return float(np.max(1.0 - z / np.sqrt(z ** 2 + r ** 2)))
