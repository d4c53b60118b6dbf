"""Data parallelism over devices with JAX's own SPMD machinery: one `Mesh` ("seeds", "envs") and `NamedSharding`s.

The training programs are written for one device; XLA's SPMD partitioner splits them. The carry is placed once with
`carry_shardings` — env-state leaves [S, N, ...] split over both mesh axes (seeds over "seeds", envs over "envs"),
everything else (parameters, optimizer states, keys, the herd) split over "seeds" only, i.e. replicated across the
"envs" devices of a seed — and the seeds vmap names the "seeds" axis (`vmap(..., spmd_axis_name=SEEDS)`), so the
constraints the programs place on per-seed arrays ([N, ...] → P("envs")) extend to the seed axis. Gradients and
statistics over the env batch become all-reduces; a program's result does not depend on the mesh (up to the float
summation order). One device is the 1 × 1 mesh: the same code path.

The mesh takes gcd(seeds, devices) devices on the seed axis (independent seeds need no communication) and the rest
on the env axis; see `mesh_shape` and `check` for the divisibility rules.

Several processes (`jax.distributed`, one per host or per GPU): the mesh spans the first `devices` local devices of
every process, in process order, and the same programs run on every process (JAX's multi-controller SPMD). Every
process builds the same initial carry, and `place` hands each device its slice of it; host reads of the sharded
results go through `to_host`, which gathers across processes. With one process all of this is what it was:
`jax.device_put` and `jax.device_get`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SEEDS, ENVS = "seeds", "envs"


def available_devices() -> list:
    """The devices a run may use: this process's local devices (`jax.local_devices()`)."""
    return list(jax.local_devices())


def resolve_devices(devices: int | None) -> int:
    """`--devices`: None → every local device; else 1 ≤ devices ≤ the local device count (a clear ValueError)."""
    n = len(available_devices())
    if devices is None:
        return n
    if isinstance(devices, bool) or not isinstance(devices, int | np.integer) or devices < 1:
        raise ValueError(f"devices must be a positive integer, got {devices!r}")
    if devices > n:
        raise ValueError(f"devices = {devices} but only {n} local {jax.default_backend()} device(s) are available "
                         f"({', '.join(str(d) for d in available_devices())})")
    return int(devices)


def mesh_shape(seeds: int, devices: int) -> tuple[int, int]:
    """(seed shards, env shards): gcd(seeds, devices) devices split the seeds, the rest each seed's envs."""
    s = math.gcd(int(seeds), int(devices))
    return s, devices // s


def global_devices(devices: int | None) -> int:
    """The mesh's device count: `--devices` local devices (`resolve_devices`) on each of the processes."""
    return resolve_devices(devices) * jax.process_count()


def mesh_devices(devices: int | None = None) -> list:
    """The mesh's devices, in mesh order: the first `devices` local devices (None: all) of each process, process
    by process (one process: `available_devices()[:devices]`)."""
    n = resolve_devices(devices)
    if jax.process_count() == 1:
        return available_devices()[:n]
    per = {p: sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)
           for p in range(jax.process_count())}
    short = {p: len(ds) for p, ds in per.items() if len(ds) < n}
    if short:
        raise ValueError(f"devices = {n} local devices per process, but process(es) {short} have fewer")
    return [d for p in range(jax.process_count()) for d in per[p][:n]]


def make_mesh(cfg: Any, devices: int | None = None) -> Mesh:
    """The ("seeds", "envs") mesh over the first `devices` local devices (None: all) of every process (one process
    without `jax.distributed`), checked against `cfg`."""
    devs = mesh_devices(devices)
    shape = mesh_shape(cfg.seeds, len(devs))
    check(cfg, shape)
    return Mesh(np.asarray(devs, dtype=object).reshape(shape), (SEEDS, ENVS),
                axis_types=(AxisType.Auto, AxisType.Auto))


def check(cfg: Any, shape: tuple[int, int]) -> None:
    """Divisibility rules (ValueErrors naming the numbers): each seed's `num_envs` splits evenly over the env
    shards, and with a herd each of the k attacker groups (N/k envs; adversary j attacks envs j, j+k, ...) too, so
    that every device holds an equal share of every group and the grouping costs no communication."""
    s_shards, e_shards = shape
    n, k = int(cfg.num_envs), int(cfg.worst_k) if cfg.has_herd else 1
    where = (f"{s_shards * e_shards} device(s) = {s_shards} seed shard(s) x {e_shards} env shard(s) "
             f"(seed shards = gcd(seeds = {cfg.seeds}, devices))")
    if cfg.seeds % s_shards:
        raise ValueError(f"seeds = {cfg.seeds} must be divisible by the {s_shards} seed shards of {where}")
    if n % e_shards:
        raise ValueError(f"num-envs = {n} must be divisible by the {e_shards} env shards of {where}")
    if (n // k) % e_shards:
        raise ValueError(f"num-envs / worst-k = {n} / {k} = {n // k} envs per attacker group must be divisible by "
                         f"the {e_shards} env shards of {where}: choose num-envs as a multiple of "
                         f"{k * e_shards}")


def single_device_mesh() -> Mesh:
    """The 1 × 1 mesh on the default device: what a program built without a mesh uses."""
    return Mesh(np.asarray(jax.devices()[:1], dtype=object).reshape(1, 1), (SEEDS, ENVS),
                axis_types=(AxisType.Auto, AxisType.Auto))


def env_shards(mesh: Mesh) -> int:
    return int(mesh.shape[ENVS])


def constrain(mesh: Mesh, tree: Any, axis: int = 0) -> Any:
    """Inside a (seeds-vmapped) program: split `axis` of every leaf of `tree` over the "envs" devices (leaves whose
    axis does not divide evenly, or that lack it, are left to the partitioner)."""
    n = env_shards(mesh)

    def one(x):
        if x.ndim <= axis or x.shape[axis] % n:
            return x
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P(*([None] * axis), ENVS)))

    return jax.tree.map(one, tree)


def constrainer(mesh: Mesh, axis: int = 0) -> Callable[[Any], Any]:
    """`constrain` with the mesh and axis bound (what `ppo.update` takes for its minibatches)."""
    return lambda tree: constrain(mesh, tree, axis)


def carry_shardings(mesh: Mesh, carry: Any) -> Any:
    """NamedShardings for a seeds-stacked carry: `env_state` leaves [S, N, ...] → P("seeds", "envs"), every other
    leaf [S, ...] → P("seeds"), zero-size leaves → P()."""
    def spec(*axes):  # zero-size leaves (MJX has several) are replicated: XLA returns them so whatever one asks
        return lambda x: NamedSharding(mesh, P() if math.prod(x.shape) == 0 else P(*axes))

    out = jax.tree.map(spec(SEEDS), carry)
    return out.replace(env_state=jax.tree.map(spec(SEEDS, ENVS), carry.env_state))


def place(mesh: Mesh, carry: Any) -> Any:
    """A copy of `carry` on its shardings (always a copy: the chunk donates its input, and the caller's arrays, e.g.
    a restore template or an initial carry kept for comparison, must survive that). Several processes: each leaf
    that this process holds whole (every process computes the same initial carry) becomes a global array of which
    each process keeps its own devices' slices (`jax.make_array_from_process_local_data`); a leaf that is already
    global (a restored checkpoint) is copied onto its sharding."""
    shardings = carry_shardings(mesh, carry)
    if jax.process_count() == 1:
        return jax.device_put(carry, shardings, may_alias=False)

    def one(x, s):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, s, may_alias=False)
        host = np.asarray(x)
        return jax.make_array_from_process_local_data(s, host, host.shape)

    return jax.tree.map(one, carry, shardings)


def _addressable(x: Any) -> bool:
    return not isinstance(x, jax.Array) or x.is_fully_addressable


def to_host(tree: Any) -> Any:
    """NumPy copies of a pytree's arrays: `jax.device_get` in one process; with several, arrays that span other
    processes' devices are gathered (`multihost_utils.process_allgather`: a collective, so every process must call
    this with the same tree) unless this process already holds a whole replica."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if _addressable(x):
            return np.asarray(jax.device_get(x))
        if x.sharding.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)


def any_process(flag: bool) -> bool:
    """Whether `flag` holds on any process (itself with one process): the processes of a run must agree on when to
    stop, since every chunk, evaluation and checkpoint is a collective. Every process must call it."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag, np.int32))))


def barrier(name: str, timeout_s: int = 3600) -> None:
    """Waits until every process has reached the barrier `name` (nothing with one process). It goes through the
    coordination service (Orbax's `get_barrier_sync_fn`), which waits up to `timeout_s`: a collective gives up much
    sooner (gloo, on CPU, after 30 s), so processes whose compilations end far apart meet here before running. Every
    process must call it with the same names in the same order; a name may come back (a counter keeps them apart)."""
    if jax.process_count() == 1:
        return
    import orbax.checkpoint as ocp

    _barriers[name] = _barriers.get(name, 0) + 1
    ocp.multihost.get_barrier_sync_fn()(key=f"reforma_jax/{name}/{_barriers[name]}", timeout_ms=timeout_s * 1000)


_barriers: dict[str, int] = {}


def is_primary() -> bool:
    """Process 0 (the only one with one process): the one that writes the run's files."""
    return jax.process_index() == 0


def describe(mesh: Mesh) -> dict[str, Any]:
    out = {"devices": int(mesh.devices.size), "seed_shards": int(mesh.shape[SEEDS]),
           "env_shards": int(mesh.shape[ENVS]), "device_kind": mesh.devices.flat[0].device_kind}
    if jax.process_count() > 1:
        out["processes"] = jax.process_count()
    return out
