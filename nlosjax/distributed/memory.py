"""Memory planning: the per-device peak of a run, known before it runs.

The program is lowered and compiled on abstract inputs (:class:`jax.ShapeDtypeStruct`, no
buffer is allocated), and XLA's own memory analysis of the compiled (per-device, partitioned)
program gives the peak: arguments + outputs + temporaries − aliased. That is compared with
the device's limit (``memory_stats()["bytes_limit"]`` on GPUs; on CPU the host memory divided
among the host's devices; ``NLOSJAX_DEVICE_MEMORY`` overrides both, e.g. ``"8GB"``). A plan
that does not fit raises :class:`MemoryPlanError`, whose message names the need, the limit and
a remedy that does fit (a ``voxel_chunk``, a sharding, or a number of devices).

This is the exact (compiled) counterpart of :mod:`nlosjax.memory`, the cheap analytic
estimate :func:`nlosjax.reconstruct` checks before every run; the two share the limit
(:func:`~nlosjax.memory.device_memory_limit`), the size parsing and the error
(:class:`~nlosjax.memory.MemoryPlanError`, raised here with a :class:`MemoryPlan`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import operators as ops
from ..geometry import Scan, TimeAxis, VolumeGrid
from ..memory import MemoryPlanError, device_memory_limit, format_bytes, parse_bytes
from . import operators as D

__all__ = ["MemoryPlan", "MemoryPlanError", "device_memory_limit", "plan_backproject",
           "plan_forward", "plan_gram", "plan_lct", "plan_fk", "padded_array_bytes",
           "compile_grid_method",
           "format_bytes", "parse_bytes"]


@dataclasses.dataclass(frozen=True)
class MemoryPlan:
    """Per-device memory of one compiled program.

    Attributes
    ----------
    what : str
        The program (``"backproject"``, ``"forward"``, ``"gram-admm"`` ...) and its layout.
    peak_bytes : int
        Arguments + outputs + temporaries − aliased, per device (XLA's memory analysis).
    arguments_bytes, output_bytes, temp_bytes : int
    limit_bytes : int
        What one device may use (:func:`device_memory_limit`).
    n_devices : int
    suggestion : str or None
        A configuration that fits, when this one does not.
    """

    what: str
    peak_bytes: int
    arguments_bytes: int
    output_bytes: int
    temp_bytes: int
    limit_bytes: int
    n_devices: int
    suggestion: str | None = None

    @property
    def fits(self) -> bool:
        return self.peak_bytes <= self.limit_bytes

    def report(self) -> str:
        head = (f"{self.what}: needs {format_bytes(self.peak_bytes)} per device "
                f"(arguments {format_bytes(self.arguments_bytes)}, output "
                f"{format_bytes(self.output_bytes)}, temporaries {format_bytes(self.temp_bytes)})"
                f" on {self.n_devices} device(s); limit {format_bytes(self.limit_bytes)} per "
                "device")
        if self.fits:
            return head + ": fits"
        tail = f"; try {self.suggestion}" if self.suggestion else (
            "; no chunking or sharding on the available devices fits: use more devices or a "
            "coarser grid")
        return head + ": does NOT fit" + tail

    def check(self) -> MemoryPlan:
        """Return ``self`` if it fits, else raise :class:`MemoryPlanError`."""
        if not self.fits:
            raise MemoryPlanError(self)
        return self


def _measure(compiled):
    m = compiled.memory_analysis()
    if m is None:  # pragma: no cover - every backend in use reports it
        raise RuntimeError("this backend does not report a compiled memory analysis")
    args, out = int(m.argument_size_in_bytes), int(m.output_size_in_bytes)
    temp, alias = int(m.temp_size_in_bytes), int(m.alias_size_in_bytes)
    return args + out + temp - alias, args, out, temp


def _abstract(shape, dtype, mesh, spec):
    sh = None if mesh is None else NamedSharding(mesh, spec)
    return jax.ShapeDtypeStruct(shape, jnp.dtype(dtype), sharding=sh)


def _compile_operator(direction, scan, time, grid, mesh, strat, opts, dtype):
    """Compile one operator program on abstract data; returns the measurements."""
    nb = time.n_bins
    if direction == "backproject":
        if mesh is None:
            data = _abstract((scan.n_pairs, nb), dtype, None, None)
            c = ops._backproject.lower(scan, time, data, grid, *opts).compile()
        else:
            unit = scan.n_lasers if scan.kind == "exhaustive" else scan.n_pairs
            split = strat.pair_axis and unit % mesh.shape[strat.pair_axis] == 0
            data = _abstract((scan.n_pairs, nb), dtype, mesh,
                             P(strat.pair_axis, None) if split else P(None, None))
            c = D._bp_sharded.lower(scan, time, data, grid, mesh, strat.pair_axis,
                                    strat.voxel_axis, opts).compile()
    else:
        if mesh is None:
            rho = _abstract(grid.shape, dtype, None, None)
            c = ops._forward.lower(scan, time, grid, rho, *opts).compile()
        else:
            rho = _abstract(grid.shape, dtype, mesh, P())
            c = D._fwd_sharded.lower(scan, time, grid, rho, mesh, strat.pair_axis,
                                     strat.voxel_axis, opts).compile()
    return _measure(c)


def _layout(mesh, strat, voxel_chunk):
    if mesh is None:
        s = "one device"
    else:
        parts = [f"pairs over {strat.pair_axis!r}" if strat.pair_axis else None,
                 f"voxels over {strat.voxel_axis!r}" if strat.voxel_axis else None]
        s = ", ".join(p for p in parts if p) or "replicated"
        s = f"{mesh.size} devices ({s})"
    return s + ("" if voxel_chunk is None else f", voxel_chunk={voxel_chunk}")


def _plan_operator(direction, scan, time, grid, *, mesh, strategy, falloff, interp, cosines,
                   pair_chunk, voxel_chunk, dtype, limit, suggest):
    if not isinstance(scan, Scan) or not isinstance(time, TimeAxis) or not isinstance(
            grid, VolumeGrid):
        raise ValueError("scan, time, grid: expected a nlosjax Scan, TimeAxis and VolumeGrid")
    dtype = jnp.dtype(dtype)
    default_chunk = ops.BACKPROJECT_CHUNK if direction == "backproject" else ops.FORWARD_CHUNK
    chunk = default_chunk if pair_chunk is None else int(pair_chunk)
    limit = device_memory_limit() if limit is None else parse_bytes(limit)

    def one(mesh, strat, vc):
        opts = (bool(falloff), interp, bool(cosines), chunk, vc)
        peak, a, o, t = _compile_operator(direction, scan, time, grid, mesh, strat, opts, dtype)
        return MemoryPlan(f"{direction} {scan.kind} {scan.n_pairs} pairs x {time.n_bins} bins "
                          f"-> {grid.shape} {dtype.name}, {_layout(mesh, strat, vc)}", peak, a,
                          o, t, limit, 1 if mesh is None else mesh.size)

    strat = None if mesh is None else D.choose_strategy(scan, time, grid, mesh, strategy, dtype)
    plan = one(mesh, strat, voxel_chunk)
    if plan.fits or not suggest:
        return plan
    suggestion = _suggest(one, plan, mesh, strat, scan, time, grid, dtype, voxel_chunk)
    return dataclasses.replace(plan, suggestion=suggestion)


def _suggest(one, plan, mesh, strat, scan, time, grid, dtype, voxel_chunk):
    """First remedy that fits: a voxel chunk, the other sharding, all devices; else an
    estimate of how many devices would."""
    nx = grid.shape[0]
    n_v = mesh.shape[strat.voxel_axis] if (mesh is not None and strat.voxel_axis) else 1
    rows = -(-nx // n_v) if voxel_chunk is None else voxel_chunk
    # the temporaries scale with the slab: estimate the chunk, then verify it compiled
    fixed = plan.peak_bytes - plan.temp_bytes
    room = plan.limit_bytes - fixed
    tried = []
    if room > 0 and plan.temp_bytes > 0 and rows > 1:
        vc = max(1, int(rows * room / plan.temp_bytes * 0.8))
        for vc_try in sorted({min(vc, rows - 1), max(1, vc // 2), 1}, reverse=True):
            p = one(mesh, strat, vc_try)
            tried.append(p)
            if p.fits:
                return f"voxel_chunk={vc_try} ({format_bytes(p.peak_bytes)} per device)"
    meshes = []
    n_all = len(jax.devices())
    if mesh is None and n_all > 1:
        meshes.append(D.make_mesh())
    elif mesh is not None:
        meshes.append(mesh)
    for m in meshes:
        for s in ("pairs", "voxels"):
            st = D.choose_strategy(scan, time, grid, m, s, dtype)
            if mesh is not None and st == strat:
                continue
            p = one(m, st, voxel_chunk)
            if p.fits:
                return (f"nlosjax.distributed with mesh=make_mesh({m.size}), strategy={s!r} "
                        f"({format_bytes(p.peak_bytes)} per device)")
    # neither: estimate devices from the data / volume that must be split
    item = jnp.dtype(dtype).itemsize
    data_b, vol_b = scan.n_pairs * time.n_bins * item, grid.n_voxels * item
    biggest = max(data_b, vol_b)
    # the split array and its padded working copy per device, the other one replicated
    need = int(np.ceil(2 * biggest / max(1, plan.limit_bytes - min(data_b, vol_b) * 3)))
    if need > 0 and plan.limit_bytes > min(data_b, vol_b) * 3:
        return (f"at least {need} devices sharding the "
                f"{'pairs' if data_b >= vol_b else 'voxels'} (estimate), with voxel_chunk=1")
    return None


def plan_backproject(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, mesh: Mesh | None = None,
                     strategy: str = "auto", falloff: bool = True, interp: str = "linear",
                     cosines: bool = False, pair_chunk: int | None = None,
                     voxel_chunk: int | None = None, dtype=jnp.float32, limit=None,
                     suggest: bool = True) -> MemoryPlan:
    """Per-device memory of a backprojection (single-device with ``mesh=None``, else the
    sharded program of :func:`nlosjax.distributed.backproject_data`). Call ``.check()`` on
    the result to refuse a run that does not fit.

    Parameters
    ----------
    scan, time, grid, falloff, interp, cosines, pair_chunk, voxel_chunk
        As the operator.
    mesh, strategy
        As :func:`nlosjax.distributed.backproject_data`.
    dtype
        Data and volume dtype.
    limit : int or str, optional
        Per-device limit (default :func:`device_memory_limit`), e.g. ``"2GB"``.
    suggest : bool
        When it does not fit, search a remedy (compiles a few more programs).
    """
    return _plan_operator("backproject", scan, time, grid, mesh=mesh, strategy=strategy,
                          falloff=falloff, interp=interp, cosines=cosines, pair_chunk=pair_chunk,
                          voxel_chunk=voxel_chunk, dtype=dtype, limit=limit, suggest=suggest)


def plan_forward(scan: Scan, time: TimeAxis, grid: VolumeGrid, **kwargs) -> MemoryPlan:
    """As :func:`plan_backproject`, for the forward model."""
    return _plan_operator("forward", scan, time, grid, **{
        "mesh": None, "strategy": "auto", "falloff": True, "interp": "linear", "cosines": False,
        "pair_chunk": None, "voxel_chunk": None, "dtype": jnp.float32, "limit": None,
        "suggest": True, **kwargs})


def plan_gram(vol_shape, kernel_shape, *, solver=None, mesh: Mesh | None = None,
              axis: str = D.DEFAULT_AXIS, dtype=jnp.float32, limit=None) -> MemoryPlan:
    """Per-device memory of a Gram deconvolution: ``solver=None`` the Wiener solve, else
    :func:`nlosjax.solvers.solve` with that solver (FISTA / ADMM), on one device or x-sharded
    over ``axis`` of ``mesh`` (:mod:`nlosjax.distributed.gram`)."""
    from ..gram import GramOperator
    from ..solvers import ADMM, LeastSquares
    from ..solvers import solve as solve1
    from . import gram as DG
    from .fft import fft_shape_for

    vol_shape, kernel_shape = tuple(vol_shape), tuple(kernel_shape)
    dtype = jnp.dtype(dtype)
    limit = device_memory_limit() if limit is None else parse_bytes(limit)
    need = tuple(a + b - 1 for a, b in zip(vol_shape, kernel_shape, strict=True))
    n = 1 if mesh is None else mesh.shape[axis]
    fs = fft_shape_for(need, n)

    def run(kernel, b):
        G = GramOperator(kernel, vol_shape, fft_shape=fs)
        if mesh is not None:
            G = DG.ShardedGram(G, mesh, axis)
        if solver is None:
            return G.wiener(b, 1e-2)
        s = solver
        if mesh is not None and isinstance(s, ADMM):
            s = DG.ShardedADMM(rtol=s.rtol, max_steps=s.max_steps, mu=s.mu, adapt=s.adapt,
                               mesh=mesh, axis=axis)
        return solve1(s, LeastSquares(G, b)).value

    spec = P() if mesh is None else P(axis, None, None)
    b = _abstract(vol_shape, dtype, mesh, spec if vol_shape[0] % n == 0 else P())
    k = _abstract(kernel_shape, dtype, mesh, P())
    peak, a, o, t = _measure(jax.jit(run).lower(k, b).compile())
    name = "wiener" if solver is None else type(solver).__name__.lower()
    where = "one device" if mesh is None else f"{n} devices (x over {axis!r})"
    plan = MemoryPlan(f"gram-{name} {vol_shape} kernel {kernel_shape} fft {fs} {dtype.name}, "
                      f"{where}", peak, a, o, t, limit, n)
    if not plan.fits:
        per = plan.peak_bytes * n
        n_need = int(np.ceil(per / plan.limit_bytes))
        sugg = (f"nlosjax.distributed.ShardedGram on a mesh of >= {n_need} devices "
                "(estimate: the padded grids split over x)") if n_need <= len(jax.devices()) * 64 \
            else None
        plan = dataclasses.replace(plan, suggestion=sugg)
    return plan


# ---------------------------------------------------------------------------------------------
# LCT and f-k: the padded 2N x 2N x 2T grids
# ---------------------------------------------------------------------------------------------
def _grid_setup(method, scan, time, grid, dtype, options):
    import importlib

    from ..baselines._lattice import confocal_lattice

    lat = confocal_lattice(scan, "scan")
    if method == "lct":
        mod = importlib.import_module("nlosjax.baselines.lct")
        return mod.lct_setup(scan, time, lat, grid, dtype=dtype, **options)
    mod = importlib.import_module("nlosjax.baselines.fk")
    return mod.fk_setup(scan, time, lat, grid, dtype=dtype, **options)


def padded_array_bytes(method: str, scan: Scan, time: TimeAxis, grid: VolumeGrid | None = None,
                       *, dtype=jnp.float32, **options) -> dict:
    """Sizes of the padded arrays of an LCT / f-k run (no compilation): ``padded_shape``,
    ``real_bytes`` (one real array of that shape), ``complex_bytes`` (its largest complex
    array: LCT's half spectrum ``(P, Q, V/2 + 1)``, f-k's full ``(P, Q, S)`` output
    spectrum); ``options`` as the method (``n_v``, ``interp``, ...)."""
    if method not in ("lct", "fk"):
        raise ValueError(f"method: expected 'lct' or 'fk', got {method!r}")
    st = _grid_setup(method, scan, time, grid, dtype, options)
    p, q, v = st.shape
    item = jnp.dtype(st.dt).itemsize
    cplx = p * q * (v // 2 + 1 if method == "lct" else v) * 2 * item
    return {"padded_shape": st.shape, "real_bytes": p * q * v * item, "complex_bytes": cplx}


@functools.lru_cache(maxsize=32)
def _compiled_grid_core(method, statics, mesh, axis, args):
    """The compiled LCT / f-k core (single-device with ``mesh=None``) on abstract ``args``
    (cached: a refusal's search and repeated plans compile each layout once)."""
    import importlib

    from . import baselines as DB

    if mesh is None:
        single = importlib.import_module(f"nlosjax.baselines.{method}")
        core = single._lct_core if method == "lct" else single._fk_core
        return core.lower(*args, *statics).compile()
    core = DB.lct_sharded_core if method == "lct" else DB.fk_sharded_core
    return core.lower(*args, *statics, mesh, axis).compile()


def compile_grid_method(method, st, mesh=None, axis=None):
    """Compiled program of an LCT / f-k setup (``lct_setup`` / ``fk_setup``): the
    single-device core, or the sharded one over ``axis`` of ``mesh``; its data abstract and
    x-sharded as a pair-sharded measurement gives it (nothing is allocated)."""
    from . import baselines as DB

    statics = (st.shape, st.n, st.power if method == "lct" else st.interp)
    return _compiled_grid_core(method, statics, mesh, axis, DB.abstract_args(st, mesh, axis))


def _plan_grid_method(method, scan, time, grid, *, mesh, axis, dtype, limit, suggest, options):
    if not isinstance(scan, Scan) or not isinstance(time, TimeAxis):
        raise ValueError("scan, time: expected a nlosjax Scan and TimeAxis")
    dtype = jnp.dtype(dtype)
    limit = device_memory_limit() if limit is None else parse_bytes(limit)
    st = _grid_setup(method, scan, time, grid, dtype, options)
    sizes = padded_array_bytes(method, scan, time, grid, dtype=dtype, **options)

    def one(m, ax):
        peak, a, o, t = _measure(compile_grid_method(method, st, m, ax))
        n = 1 if m is None else m.shape[ax]
        where = "one device" if m is None else f"{n} devices (x over {ax!r})"
        per = format_bytes(sizes["complex_bytes"])
        each = "" if n == 1 else f", {format_bytes(sizes['complex_bytes'] / n)} each"
        what = (f"{method} {st.n[0]}x{st.n[1]} scan x {time.n_bins} bins, padded grid "
                f"{st.shape} {dtype.name}: {per} per complex array{each}; {where}")
        return MemoryPlan(what, peak, a, o, t, limit, n)

    if mesh is not None:
        D._check_axis(mesh, axis, "axis")
        axis = mesh.axis_names[0] if axis is None else axis
    plan = one(mesh, axis)
    if plan.fits or not suggest:
        return plan
    # the padded grids split ~1/n over devices: estimate, then verify what is available
    n_now = 1 if mesh is None else mesh.shape[axis]
    need = max(n_now + 1, int(np.ceil(plan.peak_bytes * n_now / plan.limit_bytes)))
    n_all = len(jax.devices())
    for k in range(need, n_all + 1):
        p = one(D.make_mesh(k), D.DEFAULT_AXIS)
        if p.fits:
            return dataclasses.replace(plan, suggestion=(
                f"nlosjax.distributed.{method} with mesh=make_mesh({k}) "
                f"({format_bytes(p.peak_bytes)} per device)"))
    return dataclasses.replace(plan, suggestion=(
        f"nlosjax.distributed.{method} on at least {max(need, n_all + 1)} devices "
        "(estimate: the padded grids split over x)"))


def plan_lct(scan: Scan, time: TimeAxis, grid: VolumeGrid | None = None, *,
             mesh: Mesh | None = None, axis: str | None = None, dtype=jnp.float32, limit=None,
             suggest: bool = True, **options) -> MemoryPlan:
    """Per-device memory of :func:`nlosjax.baselines.lct` (``mesh=None``) or of
    :func:`nlosjax.distributed.lct` on ``axis`` of ``mesh`` (its padded ``2N_x × 2N_y × 2n_v``
    grids are the bulk). The report names the size of one padded complex array and its
    per-device share; a plan that does not fit suggests a number of devices that does (verified
    when that many are visible, else an estimate). ``options``: the method's ``snr``,
    ``falloff``, ``interp``, ``n_v``. Call ``.check()`` to refuse a run that does not fit.

    Parameters
    ----------
    scan, time, grid
        The confocal lattice scan, its time axis, the output grid (default: the lattice's).
    mesh, axis
        As :func:`nlosjax.distributed.lct`; ``None``: the single-device program.
    dtype, limit, suggest
        As :func:`plan_backproject`.
    """
    return _plan_grid_method("lct", scan, time, grid, mesh=mesh, axis=axis, dtype=dtype,
                             limit=limit, suggest=suggest, options=options)


def plan_fk(scan: Scan, time: TimeAxis, grid: VolumeGrid | None = None, *,
            mesh: Mesh | None = None, axis: str | None = None, dtype=jnp.float32, limit=None,
            suggest: bool = True, **options) -> MemoryPlan:
    """As :func:`plan_lct`, for f-k migration (``options``: ``falloff``, ``interp``); e.g. a
    512² scan of 512 bins needs complex arrays of ``(1024, 1024, 1024)``: 8 GiB in
    complex64."""
    return _plan_grid_method("fk", scan, time, grid, mesh=mesh, axis=axis, dtype=dtype,
                             limit=limit, suggest=suggest, options=options)
