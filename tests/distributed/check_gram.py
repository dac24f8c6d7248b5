"""Sharded vs single-device Gram operator, Wiener, FISTA and ADMM (run by test_sharded.py)."""

import json
import os

assert "device_count" in os.environ.get("XLA_FLAGS", ""), "run with XLA_FLAGS set"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from nlosjax import distributed as D  # noqa: E402
from nlosjax.distributed.fft import fft_shape_for  # noqa: E402
from nlosjax.gram import GramOperator  # noqa: E402
from nlosjax.priors import make_prior  # noqa: E402
from nlosjax.solvers import ADMM, FISTA, LeastSquares, solve  # noqa: E402


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


out = {}
rng = np.random.default_rng(1)
mesh = D.make_mesh(4)
vs = (8, 8, 6)
ker = jnp.asarray(rng.random((5, 5, 5)))
w = jnp.asarray(rng.random(6) + 0.5)
# the reference on the same padded grid as the sharded one, so results agree to rounding
G = GramOperator(ker, vs, w, fft_shape=fft_shape_for((12, 12, 10), 4))
SG = D.ShardedGram(G, mesh)
x = jnp.asarray(rng.random(vs))
xs = D.shard_volume(x, mesh)
apply = jax.jit(lambda g, v: g(v))
out["call"] = rel(apply(SG, xs), G(x))
out["adjoint"] = rel(jax.jit(lambda g, v: g.adjoint(v))(SG, xs), G.adjoint(x))
out["wiener"] = rel(D.wiener(SG, xs, 1e-3), G.wiener(x, 1e-3))
out["wiener_edge"] = rel(D.wiener(SG, xs, 1e-3, boundary="edge"),
                         G.wiener(x, 1e-3, boundary="edge"))
out["call_spec"] = str(apply(SG, xs).sharding.spec)
# an operator whose FFT grid does not divide: re-padded, same linear convolution
G2 = GramOperator(jnp.asarray(rng.random((7, 7, 5))), vs, w)
SG2 = D.ShardedGram(G2, mesh)
out["repad_shapes"] = [list(G2.fft_shape), list(SG2.fft_shape)]
out["repad_call"] = rel(apply(SG2, xs), G2(x))
txt = jax.jit(lambda g, v: g(v)).lower(SG, xs).compile().as_text()
out["hlo_gram"] = sorted({c for c in ("all-to-all", "all-gather", "all-reduce") if c in txt})
b = G(x)
prior = make_prior(nonneg=True, l1=0.0, tv=1e-3, tv_isotropic=True, tv_iterations=10)
for solver in (ADMM(max_steps=30, rtol=1e-12), FISTA(max_steps=20, rtol=1e-12)):
    name = type(solver).__name__
    ref = solve(solver, LeastSquares(G, b, prior))
    sol = D.solve(solver, LeastSquares(SG, b, prior))
    out[name] = rel(sol.value, ref.value)
    out[name + "_iters"] = [int(sol.iterations), int(ref.iterations)]
    out[name + "_spec"] = str(sol.value.sharding.spec)
print(json.dumps(out))
