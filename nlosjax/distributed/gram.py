"""The Gram operator and the FISTA / ADMM solvers on volumes sharded over x.

:class:`ShardedGram` is a :class:`~nlosjax.gram.GramOperator` whose convolutions go through the
slab-decomposed FFT of :mod:`nlosjax.distributed.fft`: its kernel spectrum is stored
y-sharded, volumes and padded grids are x-sharded. Being a ``GramOperator``, it drops into
everything that takes one (``LeastSquares``, ``FISTA``, ``ADMM``, ``wiener``).

:class:`ShardedADMM` is :class:`~nlosjax.solvers.ADMM` with its convolutions on the
distributed FFT and its state pinned x-sharded. One transform of ADMM's x-update is written
inline in ``nlosjax/solvers.py`` (``jnp.fft.irfftn(jnp.fft.rfftn(r) / den)``); XLA runs that
one replicated (all-gather, transform, slice) until ``ADMM`` exposes it as a method (see
the package README for the two lines).

:func:`solve` runs :func:`nlosjax.solvers.solve` under ``jit`` with the right-hand side and
the start sharded, and returns a sharded solution.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..gram import GramOperator, check_wiener_lambda, wiener_filter
from ..solvers import ADMM, LeastSquares
from ..solvers import solve as _solve
from . import fft as F
from .operators import DEFAULT_AXIS, _check_axis

__all__ = ["ShardedGram", "ShardedADMM", "shard_volume", "solve", "wiener"]


def _constrain(x, mesh, spec):
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def shard_volume(x, mesh: Mesh, axis: str = DEFAULT_AXIS):
    """``x`` (3-D) placed on ``mesh`` sharded over its first (x) axis along ``axis``."""
    _check_axis(mesh, axis, "axis")
    n = mesh.shape[axis]
    if x.shape[0] % n:
        raise ValueError(f"x: {x.shape[0]} x-rows do not divide over the {n} devices of mesh "
                         f"axis {axis!r}; choose n_x a multiple of {n}, or leave the volume "
                         "unsharded and let nlosjax.distributed.solve shard it inside jit")
    return jax.device_put(x, NamedSharding(mesh, F.SPATIAL(axis)))


class ShardedGram(GramOperator):
    """:class:`~nlosjax.gram.GramOperator` with distributed FFTs over mesh axis ``axis``.

    Parameters
    ----------
    gram : GramOperator
        The operator to distribute. If its ``fft_shape`` does not divide over the axis in x
        and y, the kernel is recovered from its spectrum and transformed on the next sizes
        that do (the linear convolution, hence every result, is unchanged).
    mesh : Mesh
    axis : str
        Mesh axis the volume's x-rows (and the spectrum's y-rows) are split over.
    """

    mesh: Mesh = eqx.field(static=True)
    axis: str = eqx.field(static=True)

    def __init__(self, gram: GramOperator, mesh: Mesh, axis: str = DEFAULT_AXIS):
        if not isinstance(gram, GramOperator):
            raise ValueError(f"gram: expected a nlosjax.gram.GramOperator, got "
                             f"{type(gram).__name__}")
        _check_axis(mesh, axis, "axis")
        n = mesh.shape[axis]
        self.mesh, self.axis = mesh, axis
        self.vol_shape, self.kernel_shape = gram.vol_shape, gram.kernel_shape
        fs = gram.fft_shape
        k_hat = gram.kernel_hat
        if fs[0] % n or fs[1] % n:
            need = tuple(a + b - 1 for a, b in zip(gram.vol_shape, gram.kernel_shape,
                                                   strict=True))
            new = F.fft_shape_for(need, n)
            ks = gram.kernel_shape
            kernel = jnp.fft.irfftn(k_hat, s=fs)[:ks[0], :ks[1], :ks[2]]
            k_hat, fs = jnp.fft.rfftn(kernel, s=new), new
        self.fft_shape = fs
        self.kernel_hat = jax.device_put(k_hat, NamedSharding(mesh, F.SPECTRAL(axis)))
        # the distributed transforms run on the circulant grid, whose x and y divide the mesh
        self.apply_shape, self.apply_hat = fs, self.kernel_hat
        self.weight = gram.weight

    # -- distributed transforms ----------------------------------------------------------------
    def _rfftn(self, x):
        return F.rfftn(_constrain(x, self.mesh, F.SPATIAL(self.axis)), self.mesh, self.axis)

    def _irfftn(self, k):
        return F.irfftn(k, self.fft_shape[2], self.mesh, self.axis)

    def _conv(self, vol_padded_at_origin, conj=False):
        k = jnp.conj(self.kernel_hat) if conj else self.kernel_hat
        return self._irfftn(self._rfftn(vol_padded_at_origin) * k)

    def __call__(self, rho):
        """As :meth:`GramOperator.__call__`, on the distributed FFT of ``fft_shape``."""
        self._check(rho, "rho")
        return self._crop(self._conv(self._pad_origin(rho * self.weight[None, None, :])))

    def adjoint(self, y):
        """As :meth:`GramOperator.adjoint` (its exact transpose), on the distributed FFT."""
        self._check(y, "y")
        n = self.vol_shape
        full = self._conv(self._embed(y), conj=True)
        return full[:n[0], :n[1], :n[2]] * self.weight[None, None, :]

    def wiener(self, b, lam, boundary: str = "zero", taper: float = 0.5):
        """As :meth:`GramOperator.wiener` (same ``boundary``/``taper``, same ``λ`` floor), on
        the distributed FFT."""
        self._check(b, "b")
        check_wiener_lambda(lam)
        b_pad = self.extend(b, boundary, taper)
        u_hat = wiener_filter(self.kernel_hat, lam) * self._rfftn(b_pad)
        n = self.vol_shape
        u = self._irfftn(u_hat)[:n[0], :n[1], :n[2]]
        w = self.weight[None, None, :]
        safe = w > jnp.finfo(w.dtype).tiny
        return jnp.where(safe, u / jnp.where(safe, w, 1.0), 0.0)

    def precondition(self, v, lam=1e-4):
        """As :meth:`GramOperator.precondition`, on the distributed FFT."""
        self._check(v, "v")
        w = self.weight[None, None, :]
        inv_w = jnp.where(w > jnp.finfo(w.dtype).tiny, 1.0 / jnp.where(w > 0, w, 1.0), 0.0)
        k2 = jnp.abs(self.kernel_hat) ** 2
        u = self._irfftn(self._rfftn(self._pad_origin(v * inv_w)) / (k2 + lam * jnp.max(k2)))
        n = self.vol_shape
        return u[:n[0], :n[1], :n[2]] * inv_w


class ShardedADMM(ADMM):
    """:class:`~nlosjax.solvers.ADMM` on an x-sharded padded grid (same options).

    Its convolutions use the distributed FFT over ``axis`` of ``mesh`` (those of the problem's
    :class:`ShardedGram`; :func:`solve` fills them in); every iterate is constrained
    x-sharded, so the elementwise and prox steps stay partitioned.
    """

    mesh: Mesh | None = eqx.field(static=True, default=None)
    axis: str = eqx.field(static=True, default=DEFAULT_AXIS)

    def _conv(self, K, u, conj=False, shape=None):  # overrides ADMM's staticmethod
        k = jnp.conj(K) if conj else K
        u = _constrain(u, self.mesh, F.SPATIAL(self.axis))
        return F.irfftn(F.rfftn(u, self.mesh, self.axis) * k, shape[2], self.mesh, self.axis)

    def _pin(self, carry):
        spatial = F.SPATIAL(self.axis)

        def pin(x):
            if x.ndim == 3:
                return _constrain(x, self.mesh, spatial)
            if x.ndim == 4:  # stacked gradients (3, fx, fy, fz)
                return _constrain(x, self.mesh, P(None, *spatial))
            return x

        return jax.tree_util.tree_map(pin, carry)

    def _setup(self, problem):
        G, K, dtd, masks, window, b, kmax = ADMM._setup(self, problem)
        # ADMM's x-update transforms inline with jnp.fft, which XLA runs replicated; a
        # y-sharded spectrum next to it makes XLA:CPU emit an FFT on a transposed layout
        # (RET_CHECK in fft_thunk.cc), so the scaled spectrum is kept replicated here
        K = _constrain(K, self.mesh, P())
        return G, K, dtd, masks, window, b, kmax

    def _check_op(self, problem):
        if self.mesh is None or not isinstance(problem.op, ShardedGram):
            raise ValueError("ShardedADMM: needs a mesh and problem.op a ShardedGram on it "
                             "(use nlosjax.distributed.solve, which sets both)")

    def init(self, problem, x0):
        self._check_op(problem)
        return self._pin(ADMM.init(self, problem, x0))

    def step(self, problem, c):
        return self._pin(ADMM.step(self, problem, c))


@functools.partial(jax.jit, static_argnames=("unroll",))
def _solve_jit(solver, problem, x0, unroll):
    return _solve(solver, problem, x0, unroll=unroll)


def solve(solver, problem: LeastSquares, x0=None, *, unroll: bool = False):
    """:func:`nlosjax.solvers.solve` on a problem whose operator is a :class:`ShardedGram`.

    ``b`` and ``x0`` are sharded over x on the operator's mesh axis; an :class:`ADMM` solver is
    run as :class:`ShardedADMM` with the same options. Returns the :class:`Solution` (its
    ``value`` x-sharded).
    """
    G = problem.op
    if not isinstance(G, ShardedGram):
        raise ValueError("problem.op: expected a nlosjax.distributed.ShardedGram; wrap the "
                         "GramOperator with ShardedGram(G, mesh, axis)")
    if isinstance(solver, ADMM) and (not isinstance(solver, ShardedADMM)
                                     or solver.mesh is None):
        solver = ShardedADMM(rtol=solver.rtol, max_steps=solver.max_steps, mu=solver.mu,
                             adapt=solver.adapt, mesh=G.mesh, axis=G.axis)
    n = G.mesh.shape[G.axis]
    place = (lambda x: shard_volume(x, G.mesh, G.axis)) if G.vol_shape[0] % n == 0 else (
        lambda x: x)
    problem = eqx.tree_at(lambda p: p.b, problem, place(problem.b))
    x0 = jnp.zeros(G.vol_shape, problem.b.dtype) if x0 is None else x0
    return _solve_jit(solver, problem, place(x0), unroll)


@functools.partial(jax.jit, static_argnames=("boundary", "taper"))
def wiener(G: ShardedGram, b, lam, boundary="zero", taper=0.5):
    """Jitted :meth:`ShardedGram.wiener` (``b`` may be sharded or not)."""
    return G.wiener(b, lam, boundary=boundary, taper=taper)
