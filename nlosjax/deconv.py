"""Least-squares reconstruction without priors (paper P1, P2).

* ``gram-wiener``: one backprojection, then a Fourier-domain Wiener deconvolution with the Gram
  kernel (``λ`` by GCV or ``1/snr`` relative to ``max |f̂|²``; the backprojection continued
  past the volume's faces by edge replication with a smooth taper, ``boundary=``);
* ``gram-cg``: one backprojection, then the least-squares solve of P2, ``argmin ‖ρ_bp − Gρ‖``
  — every iteration one FFT pair each way, no backprojection;
* ``full-cg``: the least-squares solve of P1, ``argmin ‖i − Aρ‖``, one forward model and one
  backprojection per iteration (the slow exact baseline).

Both use the same Krylov solver and stopping rule: LSMR (lineax; the default, stable in
float32 — CG on the normal equations squares the condition number of these strongly low-pass
operators and broke down in float32 on the paper's bunny) or, with ``solver="cg"``, CG on the
normal equations (:func:`nlosjax.linsolve.cg_normal`). ``info`` reports iterations, residuals
and whether the tolerance was met.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import Any, Literal

import jax
import jax.numpy as jnp

from .geometry import VolumeGrid
from .gram import BOUNDARIES, GramOperator, wiener_floor
from .kernels import Kernel, analytic_kernel, fitted_kernel, sampled_kernel
from .linops import GramLinearOperator, MeasurementOperator
from .linsolve import cg_normal, lsmr
from .measurement import Measurement
from .operators import SINGLE_DEVICE, Operators
from .options import MethodOptions
from .reconstruction import register_method
from .typed import ExtendedFloat, PositiveInt

__all__ = ["cg_normal", "gram_kernel", "wiener", "wiener_lambda", "lambda_info", "gram_cg",
           "full_cg"]


def _info(d):
    return {k: (bool(v) if k in ("converged", "breakdown") else int(v) if k == "iterations"
                else float(v)) for k, v in d.items()}


def _check_kernel_options(kernel, fn, opts, set_by_method, plan_options=()):
    """``kernel_options`` are keywords of the kernel's function (``fn``) that the method does
    not set itself (``set_by_method``, the keywords it passes): an unknown or a method-set key
    raises naming both lists (and the keys the plan has read and removed, ``plan_options``)."""
    keywords = [n for n, p in inspect.signature(fn).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY]
    takes = sorted(set(keywords) - set(set_by_method))
    bad = sorted(set(opts) - set(takes))
    if bad:
        # ``windows`` is the PSF backend, which the plan chooses (never a user's option)
        own = sorted(set(set_by_method) - {"windows"})
        plan = f"; the plan reads {sorted(plan_options)}" if plan_options else ""
        raise ValueError(f"kernel_options: the {kernel!r} kernel does not take {bad} there; it "
                         f"takes {takes} ({own} are the method's own options{plan})")


def gram_kernel(meas: Measurement, grid: VolumeGrid, kernel, *, falloff, interp,
                kernel_options=None, pair_chunk=None, windows=None,
                plan_options=()) -> Kernel:
    """Resolve ``kernel`` ("sampled", "fitted", "analytic" or a :class:`Kernel`) for this
    geometry; ``windows``: the sampled kernel's PSF backend (:func:`nlosjax.gram.psf_stack`),
    chosen above the core; ``plan_options``: the kernel options the caller has already read
    and removed (named when an unknown one is refused)."""
    if isinstance(kernel, Kernel):
        return kernel
    opts = dict(kernel_options or {})
    shared = {"falloff": falloff, "interp": interp}
    makers = {"sampled": (sampled_kernel, {**shared, "pair_chunk": pair_chunk,
                                           "windows": windows}),
              "analytic": (analytic_kernel, shared),
              "fitted": (fitted_kernel, {**shared, "pair_chunk": pair_chunk})}
    if isinstance(kernel, str) and kernel in makers:
        fn, set_by_method = makers[kernel]
        _check_kernel_options(kernel, fn, opts, set_by_method, plan_options)
        return fn(meas.scan, meas.time, grid, **set_by_method, **opts)
    raise ValueError(f"kernel: expected 'sampled', 'fitted', 'analytic' or a "
                     f"nlosjax.kernels.Kernel, got "
                     f"{kernel!r}")


@functools.partial(jax.jit, static_argnames=("boundary", "taper"))
def wiener(G: GramOperator, b, lam, boundary="edge", taper=0.5):
    """Jitted :meth:`GramOperator.wiener`, by default with the backprojection continued past
    the faces as ``gram-wiener`` does (the warm starts use it: from a zero-padded Wiener
    solution LSMR needed more than 30 steps to undo the face rings on the 5-D bunny)."""
    return G.wiener(b, lam, boundary=boundary, taper=taper)


SOLVERS = ("lsmr", "cg")


@functools.partial(jax.jit, static_argnames=("max_steps", "solver"))
def gram_cg(G: GramOperator, b, rtol, max_steps, x0=None, solver="lsmr"):
    """Least squares ``argmin ‖b − G ρ‖`` (problem P2); returns ``(ρ, info)``.

    ``solver="lsmr"`` (default): LSMR on ``G`` (stable in float32). ``solver="cg"``: CG on
    ``GᵀG ρ = Gᵀb`` preconditioned with the circulant inverse (:meth:`GramOperator.precondition`).
    """
    if solver == "lsmr":  # the exact adjoint, not an autodiff transpose
        return lsmr(GramLinearOperator(G), b, b, rtol=rtol, max_steps=max_steps, x0=x0)
    return cg_normal(G.normal, G.adjoint(b), rtol=rtol, max_steps=max_steps, x0=x0,
                     preconditioner=G.precondition)


@functools.partial(jax.jit, static_argnames=("interp", "max_steps", "pair_chunk", "solver",
                                             "operators"))
def _full_run(scan, time, grid, data, x0, rtol, *, interp, max_steps, pair_chunk, solver,
              operators=SINGLE_DEVICE):
    # module level, geometry as arguments: repeated calls reuse the compiled solve
    forward, backproject_data = operators.forward, operators.backproject_data
    opts = dict(falloff=True, interp=interp, pair_chunk=pair_chunk)
    x_like = jnp.zeros(grid.shape, data.dtype)

    def A(x):
        return forward(scan, time, grid, x, **opts)

    if solver == "lsmr":
        if operators.single_device:  # A with its hand-written exact transpose
            A = MeasurementOperator(scan, time, grid, falloff=True, interp=interp,
                                    pair_chunk=pair_chunk, dtype=data.dtype)
        return lsmr(A, data, x_like, rtol=rtol, max_steps=max_steps, x0=x0)

    def normal(x):
        return backproject_data(scan, time, A(x), grid, **opts)

    rhs = backproject_data(scan, time, data, grid, **opts)
    return cg_normal(normal, rhs, rtol=rtol, max_steps=max_steps, x0=x0)


def full_cg(meas: Measurement, grid: VolumeGrid, *, interp="linear", rtol=1e-4, max_steps=50,
            pair_chunk=None, x0=None, solver="lsmr", operators: Operators = SINGLE_DEVICE):
    """Least squares ``argmin ‖i − A ρ‖`` (problem P1, falloff on); returns ``(ρ, info)``.

    A forward model and a backprojection every iteration; ``solver`` as :func:`gram_cg`
    (``"cg"``: plain CG on ``AᵀA ρ = Aᵀi``). ``operators``: the implementations they run on
    (:class:`nlosjax.operators.Operators`); for data sharded over pairs the stage-by-stage run
    passes :func:`nlosjax.distributed.pair_operators` (:func:`nlosjax.backends.operators_for`).
    """
    return _full_run(meas.scan, meas.time, grid, meas.data, x0, rtol, interp=interp,
                     max_steps=int(max_steps), pair_chunk=pair_chunk, solver=solver,
                     operators=operators)


def _check_solver(solver):
    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    return solver


FAST_BP = ("auto", True, False)


def gram_backprojection(meas: Measurement, grid: VolumeGrid, *, falloff, interp, pair_chunk,
                        fast="auto", timer=None, operators: Operators = SINGLE_DEVICE):
    """The right-hand side ``ρ_bp`` of the gram-* methods' stage-by-stage run, and which path
    computed it: the exact voxel-driven backprojection on ``operators`` (the pair-sharded ones
    when the stage-by-stage run finds the data sharded over pairs).

    The O(n³ log n) confocal backprojection is a backend that :func:`nlosjax.plan` chooses
    (and :func:`nlosjax.reconstruct`, which plans the gram-* methods); the core does not reach
    for it. ``fast="auto"`` and ``False`` take the voxel-driven path here; ``fast=True``
    raises, naming the plan. Returns ``(volume, "voxel")``.
    """
    if fast not in FAST_BP:
        raise ValueError(f"fast_bp: expected 'auto', True or False, got {fast!r}")
    if fast is True:
        raise ValueError("fast_bp=True: the fast confocal backprojection is chosen by "
                         "nlosjax.plan (nlosjax.reconstruct plans the gram-* methods); this "
                         "stage-by-stage run (pair-sharded captures) takes the voxel-driven "
                         "one")
    return timer("backprojection", operators.backproject, meas, grid, falloff=falloff,
                 interp=interp, pair_chunk=pair_chunk), "voxel"


def wiener_lambda(G: GramOperator, b, snr, timer):
    """``λ`` of the Wiener filter (relative to ``max|f̂|²``): ``1/snr``, or chosen by GCV when
    ``snr == "gcv"``.

    ``snr`` must be positive (``inf`` gives ``λ = 0``, which the solve floors at
    ``eps(dtype)``: :func:`nlosjax.gram.wiener_floor`); zero, negative and NaN raise.
    """
    if isinstance(snr, str) and snr == "gcv":
        from .gcv import choose_wiener_lambda

        return float(timer("lambda", lambda: choose_wiener_lambda(G, b)[0]))
    if isinstance(snr, str):
        raise ValueError(f"snr: expected a positive number or 'gcv', got {snr!r}")
    return 1.0 / _check_positive("snr", snr)


def check_wiener_options(boundary, taper) -> float:
    """``taper`` as a float; raises naming ``boundary`` or ``taper`` when invalid."""
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary: expected one of {BOUNDARIES}, got {boundary!r}")
    taper = _check_positive("taper", taper)
    if taper > 1:
        raise ValueError(f"taper: expected a fraction in (0, 1], got {taper}")
    return taper


def check_cg_options(rtol, solver, warm_start) -> float:
    """``rtol`` as a float; raises naming ``rtol``, ``solver`` or ``warm_start``."""
    rtol = _check_positive("rtol", rtol)
    _check_solver(solver)
    if warm_start not in (None, "wiener"):
        raise ValueError(f"warm_start: expected None or 'wiener', got {warm_start!r}")
    return rtol


def lambda_info(G: GramOperator, lam: float) -> dict:
    """What ``info`` reports of a Wiener ``λ``: the one used (``lambda``, after the floor of
    :func:`nlosjax.gram.wiener_floor`), the one asked for, the floor and whether it applied."""
    floor = wiener_floor(G.kernel_hat.real.dtype)
    lam = float(lam)
    return {"lambda": max(lam, floor), "lambda_requested": lam, "lambda_floor": floor,
            "lambda_floored": lam < floor}


def _check_positive(name, v):
    try:
        v = float(v)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a positive number, got {v!r}") from exc
    if not v > 0:
        raise ValueError(f"{name}: expected a positive number, got {v}")
    return v


@dataclasses.dataclass(frozen=True, eq=False)
class GramOptions(MethodOptions):
    """Options every gram-* method shares.

    ``falloff``: the falloff weight in the backprojection, and so the Gram (``False``, the
    default: the alternative ``(A>0)ᵀA``, paper §4.3; ``True``: ``AᵀA``); ``interp``: the
    time kernel; ``kernel``: the Gram kernel (``"sampled"``: PSFs of the exact operator,
    :func:`nlosjax.kernels.sampled_kernel`; ``"analytic"``; ``"fitted"``; or a
    :class:`nlosjax.kernels.Kernel`), ``kernel_options`` its options; ``fast_bp``: the fast
    confocal backprojection for the right-hand side (``"auto"``: where it applies; the plan
    decides, :func:`nlosjax.plan`); ``pair_chunk``: pairs per loop step of the voxel-driven
    backprojection.
    """

    falloff: bool = False
    interp: Literal["nearest", "linear"] = "linear"
    kernel: Literal["sampled", "fitted", "analytic"] | Kernel = "sampled"
    fast_bp: bool | Literal["auto"] = "auto"
    kernel_options: dict[str, Any] | None = None
    pair_chunk: PositiveInt | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class WienerOptions(GramOptions):
    """Options of ``gram-wiener``: :class:`GramOptions`, ``snr`` (a number: ``λ = 1/snr``;
    ``"gcv"``, the default: chosen by GCV), ``boundary`` and ``taper`` (how the backprojection
    continues past the volume's faces)."""

    snr: ExtendedFloat | Literal["gcv"] = "gcv"
    boundary: Literal["edge", "reflect", "zero"] = "edge"
    taper: float = 0.5


@register_method("gram-wiener", WienerOptions)
def _gram_wiener(meas, grid, opts: WienerOptions, *, timer, operators=SINGLE_DEVICE):
    """One backprojection and a Wiener deconvolution with the Gram kernel.

    ``snr``: a number (``λ = 1/snr`` relative to ``max|f̂|²``) or ``"gcv"`` (default): ``λ``
    chosen by generalised cross-validation on the backprojection, no ground truth needed
    (:func:`nlosjax.tuning.choose_wiener_lambda`; a fixed default of 100 left the demo's and
    the real captures' reconstructions featureless). ``snr=inf`` asks for ``λ = 0``: the
    solve floors ``λ`` at ``eps(dtype)`` (:func:`nlosjax.gram.wiener_floor`), so a kernel
    with exact spectral zeros still gives a finite volume; ``info`` reports ``lambda`` (used),
    ``lambda_requested``, ``lambda_floor`` and ``lambda_floored``.

    ``boundary``: how the backprojection continues past the volume's faces on the padded FFT
    grid (:meth:`nlosjax.gram.GramOperator.extend`). ``"edge"`` (default): the face values
    replicated and tapered to zero by a raised cosine over ``taper`` × half the pad;
    ``"reflect"``: mirrored, same taper; ``"zero"``: zero padding (the exact circulant
    solve of the zero-padded problem, the behaviour before issue 5). Zero padding asserts that
    the Gram image vanishes outside the volume, which it does not: the inverse then rings at
    the faces, and on the MIP these rings beat the object. On the scenes of
    ``benchmarks/bench_gram.py`` "edge" lowered the mean MIP depth error of the bunny from
    38.4 to 14.7 mm (confocal 64²) and from 76.2 to 11.1 mm (5D 16²×16²), of the 5D S from
    11.0 to 4.7 mm, and left no S case worse. The GCV ``λ`` is chosen on the zero-padded
    backprojection either way.
    """
    taper = check_wiener_options(opts.boundary, opts.taper)
    bp, path, k = gram_stages(meas, grid, opts, timer, operators)
    G = k.operator(grid, dtype=bp.dtype)
    b = bp.astype(G.kernel_hat.real.dtype)
    lam = wiener_lambda(G, b, opts.snr, timer)
    rho = timer("deconvolution", wiener, G, b, lam, opts.boundary, taper)
    return rho, {"options": opts, "backprojection": path, "kernel": k.method,
                 **lambda_info(G, lam), "kernel_info": kernel_summary(k)}


def kernel_summary(k: Kernel) -> dict:
    """The kernel's ``info`` without its lists (what a method's ``info["kernel_info"]`` is)."""
    return {kk: v for kk, v in k.info.items() if not isinstance(v, list)}


def gram_stages(meas, grid, opts: GramOptions, timer, operators: Operators = SINGLE_DEVICE):
    """The stage-by-stage run's backprojection (its path) and kernel for a gram-* method."""
    bp, path = gram_backprojection(meas, grid, falloff=opts.falloff, interp=opts.interp,
                                   pair_chunk=opts.pair_chunk, fast=opts.fast_bp, timer=timer,
                                   operators=operators)
    k = timer("kernel", gram_kernel, meas, grid, opts.kernel, falloff=opts.falloff,
              interp=opts.interp, kernel_options=opts.kernel_options,
              pair_chunk=opts.pair_chunk, windows=operators.psf_windows)
    return bp, path, k


@dataclasses.dataclass(frozen=True, eq=False)
class GramCGOptions(GramOptions):
    """Options of ``gram-cg``: :class:`GramOptions`, the solve's ``rtol``, ``max_steps`` and
    ``solver`` (``"lsmr"``, ``"cg"``), and its start (``warm_start="wiener"``, the default:
    the Wiener solution at ``snr``'s ``λ``; ``None``: zero).

    ``rtol`` is LSMR's backward error (Paige & Saunders): the solve stops once ``ρ`` is the
    exact least-squares solution for an operator within ``rtol·‖G‖`` of ``G``. The default
    ``1e-2`` stays well under the Gram model's own error (``1 −`` the kernel's energy
    fraction: 8–19 % on the simulations of ``benchmarks/bench_priors.py``).

    Why these defaults (measured on 2 cores, benchmarks/bench_gram_cg.py and the real
    captures of ``benchmarks/readme_figures.py``): from zero, LSMR's first iterates are
    blurrier than the backprojection (``Gᵀb``); at ``rtol=1e-2`` it stops there after 13–14
    steps, blurrier than bp on data_s_u and the toy, and at ``1e-4`` it does not converge in
    50 steps. From the Wiener solution it converges in 2–5 steps (2 on the 64² bare-point
    scan, 3 on the real captures, 3–5 on the simulations) to a volume as sharp as
    ``gram-wiener``'s, on the exact (cropped, not circulant) operator.
    """

    rtol: float = 1e-2
    max_steps: PositiveInt = 50
    solver: Literal["lsmr", "cg"] = "lsmr"
    warm_start: Literal["wiener"] | None = "wiener"
    snr: ExtendedFloat | Literal["gcv"] = "gcv"


@register_method("gram-cg", GramCGOptions)
def _gram_cg(meas, grid, opts: GramCGOptions, *, timer, operators=SINGLE_DEVICE):
    """One backprojection and the least-squares solve of P2 (``warm_start="wiener"``)."""
    rtol = check_cg_options(opts.rtol, opts.solver, opts.warm_start)
    bp, path, k = gram_stages(meas, grid, opts, timer, operators)
    G = k.operator(grid, dtype=bp.dtype)
    b = bp.astype(G.kernel_hat.real.dtype)
    x0 = None
    if opts.warm_start == "wiener":
        x0 = timer("warm_start", wiener, G, b, wiener_lambda(G, b, opts.snr, timer))
    rho, info = timer("deconvolution", gram_cg, G, b, rtol, opts.max_steps, x0, opts.solver)
    return rho, {"options": opts, "backprojection": path, "kernel": k.method, **_info(info),
                 "kernel_info": kernel_summary(k)}


@dataclasses.dataclass(frozen=True, eq=False)
class FullOptions(MethodOptions):
    """Options the full-operator solves share (A with the falloff on, a forward model and a
    backprojection per step): ``interp``, the solve's ``rtol`` and ``max_steps``,
    ``pair_chunk``."""

    interp: Literal["nearest", "linear"] = "linear"
    rtol: float = 1e-4
    max_steps: PositiveInt = 50
    pair_chunk: PositiveInt | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class FullCGOptions(FullOptions):
    """Options of ``full-cg`` (P1): :class:`FullOptions` and the ``solver``."""

    solver: Literal["lsmr", "cg"] = "lsmr"


@register_method("full-cg", FullCGOptions)
def _full_cg(meas, grid, opts: FullCGOptions, *, timer, operators=SINGLE_DEVICE):
    """Least squares on A itself: a forward model and a backprojection every iteration."""
    rtol = _check_positive("rtol", opts.rtol)
    rho, info = timer("solve", full_cg, meas, grid, interp=opts.interp, rtol=rtol,
                      max_steps=opts.max_steps, pair_chunk=opts.pair_chunk,
                      solver=_check_solver(opts.solver), operators=operators)
    return rho, {"options": opts, **_info(info)}
