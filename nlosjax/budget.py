"""Memory budget of a reconstruction, estimated before it runs (above the core: it sizes the
backends that the plan chooses).

:func:`memory_budget` adds up the biggest arrays each stage of a method holds at once — the
transient and its padded copies, the volumes, the backprojection's per-pair working set, the
padded FFT grids of the ``gram-*`` methods, LCT and f-k, the PSF stack of a sampled kernel —
from the shapes alone: no compilation, nothing allocated, milliseconds even for a 512² scan of
4096 bins into 512³ voxels. :func:`nlosjax.reconstruct` (and so ``nlosjax reconstruct`` and
``nlosjax run``) calls it first and refuses a request whose estimate exceeds the device's memory
with a :class:`MemoryPlanError` that names the need, the limit and the remedies that fit
(a smaller grid, pair chunking, fewer time bins, sharding over devices).

The estimate is meant to be conservative: every stage counts the arrays XLA keeps alive at its
peak, rounded up (measured on CPU with XLA's compiled memory analysis: the voxel-driven
backprojection holds about 3 copies of the transient and a few volumes, the forward model ~4.5
volume temporaries per pair of its chunk, the Wiener solve ~3.5 padded real grids, ADMM ~8 (~9
with TV, ~32 with TV and momentum), LCT ~3.4 and f-k ~5.8 padded grids; the model takes 3, 4 and
5, 5, 15 (34), 4 and 7). It is not a bound on what a given XLA version on a given device does;
``check_memory=False`` skips it, and :mod:`nlosjax.distributed.memory` measures the compiled
programs exactly (slower: it compiles them).

The limit (:func:`device_memory_limit`) is ``NLOSJAX_DEVICE_MEMORY`` when set (e.g. ``"8GB"``),
else the device's ``bytes_limit``, else (CPU) physical memory divided among the host's
devices.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .geometry import Scan, TimeAxis, VolumeGrid
from .memory import MemoryBudget, _Array, device_memory_limit, format_bytes, parse_bytes

__all__ = ["memory_budget", "MODELLED_METHODS"]

#: methods with a memory model of their own; any other method is estimated as a backprojection
MODELLED_METHODS = ("bp", "fbp", "gram-wiener", "gram-cg", "gram-fista", "gram-admm", "full-cg",
                    "full-fista", "full-poisson", "lct", "fk", "phasor")


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Problem:
    kind: str
    n_pairs: int
    scan_shape: tuple | None
    time: TimeAxis  # the bins the method sees
    grid: VolumeGrid
    item: int  # bytes of one real element of the data

    @property
    def n_bins(self) -> int:
        return int(self.time.n_bins)

    def data(self, n_bins=None) -> int:
        return self.n_pairs * (self.n_bins if n_bins is None else n_bins) * self.item

    def padded_data(self) -> int:  # the operators pad 1 + 2 bins
        return self.n_pairs * (self.n_bins + 3) * self.item

    def volume(self, shape=None) -> int:
        return int(np.prod(shape or self.grid.shape)) * self.item


def _itemsize(dtype) -> int:
    try:
        return int(np.dtype(dtype).itemsize)
    except TypeError as exc:
        raise ValueError(f"dtype: expected a real dtype such as 'float32', got {dtype!r}") from exc


def _total(arrays) -> int:
    return sum(a.nbytes for a in arrays)


def _kernel_shape(shape):
    nx, ny, nz = shape
    return (2 * nx - 1, 2 * ny - 1, nz + 1 - nz % 2)


def _fft_shape(shape):
    from .gram import fast_len

    return tuple(fast_len(n + k - 1) for n, k in zip(shape, _kernel_shape(shape), strict=True))


def _apply_shape(shape):
    from .gram import apply_shape_for

    return apply_shape_for(shape, _kernel_shape(shape))


def _voxel_bp(p: _Problem, target: int, chunk: int, label="backprojection"):
    out = [_Array("padded and chunked copies of the transient", 2 * p.padded_data(), "data"),
           _Array(f"{label} volume and accumulator", 2 * target, "volume"),
           _Array(f"{label} working set ({chunk} pair(s) x 4 volume temporaries)",
                  4 * chunk * target, "volume")]
    if p.kind == "exhaustive":
        out.append(_Array("laser legs (3 volumes)", 3 * target, "volume"))
    return out


def _forward(p: _Problem, target: int, chunk: int):
    out = [_Array("forward model output (n_pairs, n_bins + 3)", p.padded_data(), "data"),
           _Array("albedo", target, "volume"),
           _Array(f"forward working set ({chunk} pair(s) x 5 volume temporaries)",
                  5 * chunk * target, "volume")]
    if p.kind == "exhaustive":
        out.append(_Array("laser legs (3 volumes)", 3 * target, "volume"))
    return out


def _fast_bp(p: _Problem, sizes: dict, shape) -> list:
    it = p.item
    n_p, L, F = p.n_pairs, sizes["ladder_nodes"], sizes["frequencies"]
    (sx, sy), (vx, vy, vz) = sizes["scan_shape"], shape
    out = [_Array(f"fast backprojection ladder values ({n_p}, {L})", n_p * L * it, "data"),
           _Array(f"their spectrum ({F}, {sx}, {sy}) complex and a copy", 4 * n_p * F * it,
                  "data"),
           _Array(f"depth evaluation ({vz}, {F}) and the volume",
                  2 * vz * F * it + 2 * vx * vy * vz * it, "volume")]
    from .baselines.fastbp import frequencies_per_step

    # the lateral temporaries hold one step of the loop over frequencies
    Fs = frequencies_per_step(sizes["lateral"], (sx, sy), shape, sizes["lattice"], it, F)
    if sizes["lateral"] == "matmul":
        out += [_Array("lateral chirp matrices", 3 * F * (vx * sx + sy * vy) * it, "fixed"),
                _Array(f"lateral products ({Fs}, {vx}, {vy}) complex",
                       2 * Fs * (sx * vy + vx * vy) * it, "volume")]
    else:
        px, py = sizes["lattice"]
        out += [_Array("lateral chirp spectra", 2 * F * (px + py) * it, "fixed"),
                _Array(f"lateral FFT buffers ({Fs} frequencies, lattice {px} x {py}) complex",
                       4 * Fs * (sx * py + px * vy) * it, "volume")]
    return out


# padded real grids held by the solve (on top of the kernel spectrum), from XLA's analysis
_GRAM_SOLVE = {"gram-wiener": ("Wiener solve", 4, 2), "gram-cg": ("LSMR / CG", 8, 8),
               "gram-fista": ("FISTA", 5, 10), "gram-admm": ("ADMM", 15, 10)}


def _admm_form(opt) -> str:
    """The ADMM form gram-admm's options lead to (:func:`nlosjax.wiener_priors.admm_form`)."""
    from .regularized import ADMMOptions, admm_acceleration
    from .wiener_priors import admm_form

    keys = ("accelerate", "relax", "tv")
    accelerate, _ = admm_acceleration({k: opt.get(k, getattr(ADMMOptions, k)) for k in keys})
    return admm_form(float(opt.get("tv", ADMMOptions.tv)) > 0.0, accelerate)


class _Model:
    """The stage model of one method on one scan; the scan's lattice is analysed once."""

    def __init__(self, method, scan: Scan, opt: dict, held: int):
        self.method, self.scan, self.opt, self.held = method, scan, dict(opt), held
        self._axes = self._lattice = None

    # -- the fast confocal backprojection's sizes, the scan analysed once ----------------------
    def fast_sizes(self, time, grid, interp, oversample=None, lateral="auto"):
        from .baselines import _lattice as BL
        from .baselines import fastbp as FB

        if self._axes is None:
            try:
                self._axes = FB.tensor_axes(self.scan)
            except ValueError:
                self._axes = False
        if self._axes is False:
            return None
        if lateral == "auto" and self._lattice is None and max(
                len(self._axes[0]), len(self._axes[1]), *grid.shape[:2]) > FB.MATMUL_MAX:
            try:
                self._lattice = BL.confocal_lattice(self.scan, "scan")
            except ValueError as exc:
                self._lattice = str(exc)
        try:
            return FB.fast_backprojection_sizes(
                self.scan, time, grid, interp=interp,
                oversample=FB.DEFAULT_OVERSAMPLE if oversample is None else oversample,
                lateral=lateral, scan_axes=self._axes, lattice=self._lattice)
        except ValueError:
            return None

    # -- stages ----------------------------------------------------------------------------------
    def _rhs(self, p, opt):
        """The gram-* right-hand side: the fast confocal path when it is taken, else voxel BP."""
        arrays = _voxel_bp(p, p.volume(), int(opt.get("pair_chunk") or 1))
        if opt.get("fast_bp", "auto") is not False and not opt.get("falloff", False):
            sizes = self.fast_sizes(p.time, p.grid, opt.get("interp", "linear"))
            if sizes is not None:
                arrays = _fast_bp(p, sizes, p.grid.shape)
        return arrays

    def _kernel(self, p, opt):
        from .kernels import Kernel

        kernel = opt.get("kernel", "sampled")
        kopt = dict(opt.get("kernel_options") or {})
        ks = tuple(kopt.get("kernel_shape") or _kernel_shape(p.grid.shape))
        K = p.volume(ks)
        if isinstance(kernel, Kernel) or kernel == "analytic":
            return [_Array(f"kernel {ks} and its temporaries", 4 * K, "volume")]
        if kernel == "fitted":
            n = int(kopt.get("n_probes", 16))
            F = p.volume(_fft_shape(p.grid.shape))
            return ([_Array(f"{n} probe volumes and their A^T A images", 2 * n * p.volume(),
                            "volume"),
                     _Array(f"{n} batched Gram applications on the padded grid", 4 * n * F,
                            "fft")]
                    + _forward(p, p.volume(), int(opt.get("pair_chunk") or 8)))
        n = int(kopt.get("n_samples", 3))
        m = n**3 if kopt.get("fractions") is None else len(kopt["fractions"]) ** 3
        stack = [_Array(f"stack of {m} PSFs of shape {ks} and the rank-1 fit", (m + 2) * K,
                        "volume")]
        psf_bp = _voxel_bp(p, K, int(opt.get("pair_chunk") or 1), "PSF")
        if kopt.get("fast_bp", "auto") is not False and not opt.get("falloff", False):
            # one fast backprojection for the union of the PSF windows (gram.psf_stack): the
            # kernel grid widened by the sample points' spread, dense lateral products
            g = p.grid
            f = np.asarray(kopt.get("fractions") if kopt.get("fractions") is not None
                           else (np.arange(n) + 0.5) / n, np.float64)
            spread = np.round((f.max() - f.min()) * np.asarray(g.shape)).astype(int)
            shape = tuple(int(k) for k in np.asarray(ks) + spread)
            h = np.asarray(g.voxel_size, np.float64)
            lo = (np.asarray(g.lo, np.float64) + np.asarray(g.hi, np.float64)) / 2 \
                - np.asarray(shape) * h / 2
            lo[2] = float(np.asarray(g.lo)[2])  # the windows' union stays in front of the wall
            union = VolumeGrid(lo, lo + np.asarray(shape) * h, shape)
            over = float(kopt.get("oversample", 1.0))
            sizes = self.fast_sizes(p.time, union, opt.get("interp", "linear"), over, "matmul")
            if sizes is not None:
                from .baselines import fastbp as FB

                if FB.windows_share_union(sizes, shape, p.item):
                    psf_bp = _fast_bp(p, sizes, shape)
                else:  # past it every window gets a plan of its own (route "auto")
                    lo[:2] += spread[:2] * h[:2] / 2
                    window = VolumeGrid(lo, lo + np.asarray(ks) * h, ks)
                    own = self.fast_sizes(p.time, window, opt.get("interp", "linear"), over)
                    if own is not None:
                        psf_bp = _fast_bp(p, own, ks)
        return stack + psf_bp

    def _gram(self, p, opt):
        fs = _fft_shape(p.grid.shape)
        F = p.volume(fs)
        ks = _kernel_shape(p.grid.shape)
        ap = _apply_shape(p.grid.shape)
        name, n_fft, n_vol = _GRAM_SOLVE[self.method]
        if self.method == "gram-admm" and _admm_form(opt) == "grid":
            # TV with momentum keeps its splits and their extrapolations on the padded grid
            # (XLA: ~32 padded grids, against ~8 without TV and ~9 with TV alone)
            name, n_fft = "ADMM, TV with momentum", 34
        solve = [_Array(f"padded FFT grid {fs} x {n_fft} ({name})", n_fft * F, "fft"),
                 _Array(f"kernel spectrum on the padded grid {fs}", F, "fft"),
                 _Array(f"kernel spectrum on the apply grid {ap}", p.volume(ap), "fft"),
                 _Array(f"kernel {ks}", p.volume(ks), "volume"),
                 _Array(f"backprojection and {n_vol} iterate/work volumes",
                        (1 + n_vol) * p.volume(), "volume")]
        rhs = self._rhs(p, opt)
        prior = self.method in ("gram-fista", "gram-admm")
        if prior and opt.get("snr", "auto") == "auto":
            # the photon noise's rule: the backprojection batched with its noise probe's
            rhs = [dataclasses.replace(a, what=a.what + " (x2: with the noise probe's)",
                                       nbytes=2 * a.nbytes) for a in rhs]
            rhs.append(_Array("the photon noise probe (transient)", p.padded_data(), "data"))
        stages = [("backprojection", rhs), ("kernel", self._kernel(p, opt)),
                  ("deconvolution", solve)]
        if opt.get("snr", "auto" if prior else "gcv") in ("gcv", "auto") and (
                self.method == "gram-wiener" or opt.get("warm_start") == "wiener"):
            stages.append(("lambda (GCV)", [
                _Array(f"padded FFT grid {fs} x 4 (GCV scores)", 4 * F, "fft"),
                _Array("backprojection and kernel", p.volume() + p.volume(ks), "volume")]))
        return stages

    def _full(self, p, opt):
        fwd = _forward(p, p.volume(), int(opt.get("pair_chunk") or 8))
        bp = _voxel_bp(p, p.volume(), int(opt.get("pair_chunk") or 1))
        return [("iterations", [
            _Array("solver vectors in data space (3 transients)", 3 * p.padded_data(), "data"),
            _Array("iterate and work volumes (8)", 8 * p.volume(), "volume"),
            *max(fwd, bp, key=_total)])]

    def _grid_method(self, p, opt):
        nx, ny = p.scan_shape or (math.isqrt(max(p.n_pairs - 1, 0)) + 1,) * 2
        n_v = int(opt.get("n_v") or p.n_bins)
        shape = (2 * nx, 2 * ny, 2 * n_v)
        dt = opt.get("dtype")
        R = int(np.prod(shape)) * (4 if dt is None else _itemsize(dt))  # float32 by default
        n_grids, label = (4, "LCT") if self.method == "lct" else (7, "f-k")
        return [(self.method, [
            _Array(f"padded {label} grid {shape} and its spectra (x {n_grids})", n_grids * R,
                   "fft"),
            _Array("volume resampled onto the grid (2)", 2 * p.volume(), "volume")])]

    def _phasor(self, p, opt):
        from .baselines.phasor import phasor_setup

        o = {k: opt[k] for k in ("wavelength", "cycles", "propagation", "output") if k in opt}
        try:
            st = phasor_setup(self.scan, p.time, p.grid, **o)
        except ValueError:  # the method refuses these options itself, naming them
            return [("backprojection", _voxel_bp(p, p.volume(), 1))]
        c = 2 * p.item  # complex
        n_f = st.band.n_f
        spectra = _Array(f"transient spectra ({n_f} frequencies of the virtual wave)",
                         p.n_pairs * n_f * c, "data")
        if st.propagation == "backprojection":
            return [("phasor", [spectra, _Array("filtered transients (complex, 2 copies)",
                                                2 * p.data() * 2, "data"),
                                *_voxel_bp(p, 2 * p.volume(), 1, "complex backprojection")])]
        P, Q = st.pad
        plane = P * Q * c
        n_l = 1 if st.lasers is None else len(st.lasers)
        work = [_Array(f"wall spectra of {n_l} laser(s) x {n_f} frequencies on {P}x{Q}",
                       n_l * n_f * plane, "fft"),
                _Array("plane transfer functions and steps (tiled, 4)", 4 * n_f * plane, "fft"),
                _Array(f"{len(st.depths)} planes on the padded wall (2)",
                       2 * len(st.depths) * plane, "fft"),
                _Array("volume on the lattice and resampled (2)", 2 * p.volume() * 2, "volume")]
        if st.lasers is not None:
            work.append(_Array(f"laser chunk of {st.laser_chunk} (3)",
                               3 * st.laser_chunk * n_f * plane, "fft"))
        return [("phasor", [spectra, *work])]

    def stages(self, p: _Problem, opt=None):
        """``[(stage, [arrays])]``, the transient (and the caller's copy) in every stage."""
        opt = self.opt if opt is None else opt
        m = self.method
        if m == "fbp":
            out = [("backprojection", _voxel_bp(p, p.volume(), int(opt.get("pair_chunk") or 1))),
                   ("filter", [_Array("volume, filtered volume and filter temporaries (6)",
                                      6 * p.volume(), "volume")])]
        elif m.startswith("gram-") and m in _GRAM_SOLVE:
            out = self._gram(p, opt)
        elif m.startswith("full-") and m in MODELLED_METHODS:
            out = self._full(p, opt)
        elif m in ("lct", "fk"):
            out = self._grid_method(p, opt)
        elif m == "phasor":
            out = self._phasor(p, opt)
        else:  # bp, and any method without a model of its own
            out = [("backprojection", _voxel_bp(p, p.volume(), int(opt.get("pair_chunk") or 1)))]
        extra = [_Array("transient (n_pairs, n_bins)", p.data(), "data")]
        if self.held:
            extra.append(_Array("the measurement as given (before cropping its time bins)",
                                self.held, "data"))
        return [(name, extra + list(arrays)) for name, arrays in out]


def _peak(stages, split=None):
    """``(stage, arrays biggest first, peak, ((stage, bytes), ...))``; ``split = (kinds, n)``
    divides the arrays of those kinds among ``n`` devices."""
    out = []
    for name, arrays in stages:
        if split is not None:
            kinds, n = split
            arrays = [dataclasses.replace(a, nbytes=-(-a.nbytes // n)) if a.kind in kinds
                      else a for a in arrays]
        out.append((name, sorted(arrays, key=lambda a: -a.nbytes), _total(arrays)))
    stage, arrays, peak = max(out, key=lambda s: s[2])
    return stage, arrays, peak, tuple((s, b) for s, _, b in out)


def _scaled(p: _Problem, s: float) -> _Problem:
    g = p.grid
    return dataclasses.replace(p, grid=VolumeGrid(g.lo, g.hi, tuple(max(1, int(n * s))
                                                                    for n in g.shape)))


def _remedies(model: _Model, p: _Problem, stages, limit: int, split, grid_derived: bool):
    """Changes that fit, each with its estimate (the model is arithmetic: cheap)."""
    out = []
    m = model.method

    def need(q=p, opt=None, sp=split):
        return _peak(model.stages(q, opt), sp)[2]

    # cheaper options of the gram-* methods: the voxel backprojection, the analytic kernel
    opt = model.opt
    if m.startswith("gram-"):
        for change in ({"fast_bp": False}, {"kernel": "analytic"},
                       {"fast_bp": False, "kernel": "analytic"}):
            o = {**model.opt, **change}
            b = need(opt=o)
            if b <= limit:
                out.append(", ".join(f"{k}={v!r}" for k, v in change.items())
                           + f" ({format_bytes(b)})")
                break
            if b < need(opt=opt):
                opt = o  # the grid and device searches below start from the cheaper options
    prefix = "" if opt is model.opt else ", ".join(
        f"{k}={v!r}" for k, v in opt.items() if model.opt.get(k, None) != v) + " and "
    # a smaller grid (LCT and f-k: their padded grids follow the scan, not the grid)
    room = int(0.9 * limit)  # suggested sizes leave a margin
    if m not in ("lct", "fk") and need(_scaled(p, 1 / 1024), opt) <= room:
        lo, hi = 1 / 1024, 1.0  # bisection on the scale of every axis
        for _ in range(12):
            mid = (lo * hi) ** 0.5
            lo, hi = (mid, hi) if need(_scaled(p, mid), opt) <= room else (lo, mid)
        q = _scaled(p, lo)
        how = "max_shape=" if grid_derived else "a grid of shape "
        out.append(f"{prefix}a smaller grid: {how}{tuple(q.grid.shape)} "
                   f"({format_bytes(need(q, opt))})")
    # pair chunking: the operators' per-pair working set
    chunk = model.opt.get("pair_chunk")
    if (chunk is not None and int(chunk) > 1) or (m.startswith("full-") and chunk is None):
        b = need(opt={**opt, "pair_chunk": 1})
        if b <= limit:
            out.append(f"{prefix}pair chunking: pair_chunk=1 ({format_bytes(b)})")
    # fewer time bins, and for LCT / f-k a coarser scan
    for k in (2, 4, 8, 16):
        if p.n_bins // k < 8:
            break
        t = TimeAxis(p.time.t0, p.time.bin_width * k, p.n_bins // k)
        o = {**opt, "n_v": None} if m in ("lct", "fk") else opt
        b = need(dataclasses.replace(p, time=t), o)
        if b <= limit:
            out.append(f"{prefix}fewer time bins: crop the time window or "
                       f"nlosjax.io.bin_time(measurement, {k}) ({format_bytes(b)})")
            break
    if m in ("lct", "fk") and p.scan_shape:
        for k in (2, 4, 8):
            sx, sy = (max(1, n // k) for n in p.scan_shape)
            b = need(dataclasses.replace(p, scan_shape=(sx, sy), n_pairs=sx * sy), opt)
            if b <= limit:
                out.append(f"a coarser scan: nlosjax.io.downsample_grid(measurement, {k}) "
                           f"({format_bytes(b)})")
                break
    # sharding over devices
    if m in ("lct", "fk"):
        kinds, how = ("data", "fft"), f"nlosjax.distributed.{m} (padded grids split over x)"
    elif m.startswith("gram-"):
        kinds, how = ("data", "fft"), ("nlosjax.distributed.shard_measurement (pairs) and "
                                       "ShardedGram (padded grids split over x)")
    else:
        kinds, how = ("data", "volume"), ("nlosjax.distributed.shard_measurement / "
                                          "nlosjax.distributed.backproject (pairs, voxels)")
    base = model.stages(p, opt)
    n = 2
    while n <= 4096:
        b = _peak(base, (kinds, n))[2]
        if b <= limit:
            out.append(f"{prefix}sharding over at least {n} devices: {how} "
                       f"({format_bytes(b)} per device)")
            break
        n *= 2
    return tuple(out)


def memory_budget(scan: Scan, time: TimeAxis, grid: VolumeGrid, method: str = "fbp",
                  options: dict | None = None, *, dtype=np.float32, limit=None,
                  n_shards: int = 1, held_bins: int | None = None,
                  grid_derived: bool = False) -> MemoryBudget:
    """Estimate the peak memory of ``nlosjax.reconstruct(m, grid, method, **options)``.

    Parameters
    ----------
    scan, time, grid
        The capture geometry (``time``: the bins the method sees) and the voxel grid.
    method : str
        A reconstruction method; one without a model of its own
        (:data:`MODELLED_METHODS`) is estimated as a backprojection.
    options : dict, optional
        The method's options (``pair_chunk``, ``kernel``, ``snr``, ``n_v``, ``dtype`` ...).
    dtype
        The data's real dtype (float32 or float64).
    limit : int or str, optional
        Bytes one device may use (``"8GB"`` ...); default :func:`device_memory_limit`.
    n_shards : int
        Devices the data is sharded over (its pair-sized arrays are divided among them).
    held_bins : int, optional
        Bins of the measurement as the caller holds it, when the method sees a cropped copy.
    grid_derived : bool
        The grid was derived (the remedy then names ``max_shape=``).

    Returns
    -------
    MemoryBudget
        ``.check()`` raises :class:`MemoryPlanError` when it does not fit.

    Examples
    --------
    >>> scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 2.0, (512, 512)), grid_shape=(512, 512))
    >>> b = memory_budget(scan, nj.TimeAxis(0.0, 1e-3, 4096),
    ...                   nj.VolumeGrid([-1, -1, 0.3], [1, 1, 2], (512, 512, 512)), "fk")
    >>> b.fits, b.remedies[0]  # doctest: +SKIP
    (False, 'fewer time bins: crop the time window or nlosjax.io.bin_time(measurement, 16) ...')
    """
    if not isinstance(scan, Scan) or not isinstance(time, TimeAxis) or not isinstance(
            grid, VolumeGrid):
        raise ValueError("scan, time, grid: expected a nlosjax Scan, TimeAxis and VolumeGrid")
    limit = device_memory_limit() if limit is None else parse_bytes(limit, "memory_limit")
    n_shards = max(1, int(n_shards))
    item = _itemsize(dtype)
    gs = scan.grid_shape
    p = _Problem(scan.kind, int(scan.n_pairs),
                 None if gs is None or len(gs) != 2 else tuple(int(v) for v in gs),
                 time, grid, item)
    held = 0 if held_bins is None or held_bins == time.n_bins else p.data(held_bins)
    method = str(method)
    model = _Model(method, scan, dict(options or {}), held)
    split = None if n_shards == 1 else (("data",), n_shards)
    stages = model.stages(p)
    stage, arrays, peak, summary = _peak(stages, split)
    what = (f"{method} of a {scan.kind} scan, {scan.n_pairs} pairs x {time.n_bins} bins, into "
            f"a {tuple(grid.shape)} grid, {np.dtype(dtype).name}"
            + ("" if n_shards == 1 else f", data over {n_shards} devices")
            + ("" if method in MODELLED_METHODS else " (no model of its own: estimated as a "
                                                      "backprojection)"))
    budget = MemoryBudget(what, stage, tuple((a.what, a.nbytes) for a in arrays), int(peak),
                          int(limit), (), summary)
    if not budget.fits:
        budget = dataclasses.replace(budget, remedies=_remedies(model, p, stages, limit, split,
                                                                grid_derived))
    return budget
