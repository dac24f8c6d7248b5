"""Multi-host start-up: ``jax.distributed.initialize`` from the environment.

Resolution order for the cluster description:

1. explicit arguments to :func:`initialize`;
2. ``NLOSJAX_COORDINATOR`` (``host:port`` of process 0), ``NLOSJAX_NUM_PROCESSES``,
   ``NLOSJAX_PROCESS_ID`` and optionally ``NLOSJAX_LOCAL_DEVICE_IDS`` (comma separated);
3. a SLURM allocation (``SLURM_JOB_ID`` set): JAX's own SLURM detection (coordinator on the
   first node of ``SLURM_JOB_NODELIST``, one process per task);
4. none of these: a single-process run, nothing to initialise.

After :func:`initialize`, ``jax.devices()`` lists every process's devices, so
:func:`nlosjax.distributed.make_mesh` builds the global mesh and the sharded operators run
across hosts unchanged (each process passes its local block of the data, see
:func:`local_pairs` and ``launch/README.md``).
"""

from __future__ import annotations

import dataclasses
import os

__all__ = ["ClusterSpec", "cluster_from_env", "initialize", "local_pairs"]


@dataclasses.dataclass(frozen=True)
class ClusterSpec:
    """How this process joins the cluster; ``source`` is ``"explicit"``, ``"env"``,
    ``"slurm"`` or ``"single"``."""

    source: str
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    local_device_ids: tuple[int, ...] | None = None


def _int(env, name):
    v = env.get(name)
    if v is None or v == "":
        return None
    try:
        return int(v)
    except ValueError as exc:
        raise ValueError(f"{name}: expected an integer, got {v!r}") from exc


def cluster_from_env(env=None) -> ClusterSpec:
    """The :class:`ClusterSpec` the environment describes (``os.environ`` by default)."""
    env = os.environ if env is None else env
    coord = env.get("NLOSJAX_COORDINATOR")
    if coord:
        n, pid = _int(env, "NLOSJAX_NUM_PROCESSES"), _int(env, "NLOSJAX_PROCESS_ID")
        if n is None or pid is None:
            raise ValueError("NLOSJAX_COORDINATOR is set: NLOSJAX_NUM_PROCESSES and "
                             "NLOSJAX_PROCESS_ID must be set too")
        if not 0 <= pid < n:
            raise ValueError(f"NLOSJAX_PROCESS_ID: expected 0 <= id < {n}, got {pid}")
        if ":" not in coord:
            raise ValueError(f"NLOSJAX_COORDINATOR: expected host:port, got {coord!r}")
        ids = env.get("NLOSJAX_LOCAL_DEVICE_IDS")
        ids = tuple(int(i) for i in ids.split(",")) if ids else None
        return ClusterSpec("env", coord, n, pid, ids)
    if env.get("SLURM_JOB_ID") and _int(env, "SLURM_NTASKS") not in (None, 1):
        return ClusterSpec("slurm", None, _int(env, "SLURM_NTASKS"), _int(env, "SLURM_PROCID"))
    return ClusterSpec("single")


_STARTED: list[ClusterSpec] = []


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, local_device_ids=None, *, env=None,
               initialization_timeout: int = 300) -> ClusterSpec:
    """Join the cluster (once per process); returns the :class:`ClusterSpec` used.

    Call before any other JAX call that touches devices. With no arguments the environment
    decides (module docstring); a single-process environment initialises nothing.

    Parameters
    ----------
    coordinator : str, optional
        ``host:port`` of process 0's coordination service.
    num_processes, process_id : int, optional
    local_device_ids : sequence of int, optional
        The local devices this process uses (e.g. one GPU per process).
    env : mapping, optional
        Environment to read instead of ``os.environ``.
    initialization_timeout : int
        Seconds to wait for every process to join.
    """
    import jax

    if _STARTED:
        return _STARTED[0]
    if coordinator is not None:
        if num_processes is None or process_id is None:
            raise ValueError("coordinator: num_processes and process_id are needed with it")
        spec = ClusterSpec("explicit", coordinator, int(num_processes), int(process_id),
                           None if local_device_ids is None else tuple(local_device_ids))
    else:
        spec = cluster_from_env(env)
    if spec.source == "single":
        _STARTED.append(spec)
        return spec
    kw = dict(initialization_timeout=initialization_timeout)
    if spec.source == "slurm":
        jax.distributed.initialize(**kw)  # JAX's SlurmCluster reads the allocation
    else:
        jax.distributed.initialize(coordinator_address=spec.coordinator,
                                   num_processes=spec.num_processes,
                                   process_id=spec.process_id,
                                   local_device_ids=None if spec.local_device_ids is None else
                                   list(spec.local_device_ids), **kw)
    _STARTED.append(spec)
    return spec


def local_pairs(n_units: int, process_id: int | None = None,
                num_processes: int | None = None) -> slice:
    """The contiguous block of ``n_units`` (pairs, or lasers of a 5D scan) that this process
    holds in a pair-sharded global array (processes own equal consecutive blocks)."""
    import jax

    pid = jax.process_index() if process_id is None else process_id
    n = jax.process_count() if num_processes is None else num_processes
    if n_units % n:
        raise ValueError(f"n_units: {n_units} does not divide over {n} processes")
    b = n_units // n
    return slice(pid * b, (pid + 1) * b)
