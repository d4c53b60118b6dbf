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


def make_mesh(cfg: Any, devices: int | None = None) -> Mesh:
    """The ("seeds", "envs") mesh over the first `devices` local devices (None: all), checked against `cfg`."""
    if jax.process_count() > 1:
        raise ValueError(f"{jax.process_count()} processes (jax.distributed): multi-host training is not supported "
                         "yet; the host loop reads metrics and checkpoints whole arrays from one process "
                         "(docs/DECISIONS.md, 'Several devices')")
    n = resolve_devices(devices)
    shape = mesh_shape(cfg.seeds, n)
    check(cfg, shape)
    devs = np.asarray(available_devices()[:n], dtype=object).reshape(shape)
    return Mesh(devs, (SEEDS, ENVS), axis_types=(AxisType.Auto, AxisType.Auto))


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
    a restore template or an initial carry kept for comparison, must survive that)."""
    return jax.device_put(carry, carry_shardings(mesh, carry), may_alias=False)


def describe(mesh: Mesh) -> dict[str, Any]:
    return {"devices": int(mesh.devices.size), "seed_shards": int(mesh.shape[SEEDS]),
            "env_shards": int(mesh.shape[ENVS]), "device_kind": mesh.devices.flat[0].device_kind}
