"""Checkpointing of whole train states (periodic, resumable), on Orbax. (Deployable policies are one-file
exports: reforma_jax/policy.py.)

Layout of a training checkpoint directory (one Orbax ``CheckpointManager`` directory)::

    ckpt_dir/<step>/state/      the train-state pytree (Orbax StandardSave)
    ckpt_dir/<step>/config/     the run config (JSON)
    ckpt_dir/<step>/manifest/   per-leaf path, shape, dtype, PRNG impl and sha256 (JSON, written by us)

Why the manifest: Orbax casts a stored array to the dtype that the restore template asks for without a
word (float32 -> int32 restores "fine"), and it has no checksum of its own over the values, so data that
decodes but is not what was saved (e.g. files mixed from two saves) reads back silently. The manifest lets
:func:`restore` name the offending leaf on a structure/shape/dtype mismatch before Orbax is asked to read
anything (Orbax's own mismatch errors dump whole trees), and verify every restored leaf bit for bit.

Atomicity: Orbax writes ``<step>.orbax-checkpoint-tmp`` and renames it to ``<step>`` only after every
item is written, so a crash mid-save leaves a tmp directory that Orbax's step listing skips. We also skip
step directories lacking one of our three items (a partial copy, a stray ``mkdir``).

PRNG keys: raw ``jax.random.PRNGKey`` keys are plain uint32 arrays and need nothing special. New-style
typed keys (``jax.random.key``) are stored as their ``key_data`` and re-wrapped with the recorded impl on
restore, so the format does not depend on the installed Orbax supporting key dtypes.

Several processes (``jax.distributed``): every process calls :func:`save` and :func:`restore` alike, with
global arrays; Orbax coordinates them (each process writes and reads its own shards, process 0 writes the
JSON items and commits the step by the rename; barriers in between), so the checkpoint directory must be on a
filesystem that all processes share. The manifest's checksums are of the whole arrays (gathered across the
processes), so a checkpoint is the same whatever the number of processes or devices that wrote it, and
restores onto any other.

Restored leaves take the kind and placement of the template's leaves (a ``jax.Array`` leaf comes back on
its sharding; a ``ShapeDtypeStruct`` without a sharding or a NumPy leaf comes back as NumPy; typed keys as
jax arrays).
Static (``pytree_node=False``) fields are not saved: they come from the template.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from reforma_jax.sharding import to_host

__all__ = ["CheckpointError", "latest_step", "restore", "save"]

FORMAT = "reforma_jax.checkpoint/1"
STATE, CONFIG, MANIFEST = "state", "config", "manifest"
_TMP_MARK = ".orbax-checkpoint-tmp"  # Orbax's suffix for unfinished directories.
_MISSING = "<missing>"
_MAX_LISTED = 5  # Differences listed per error message; the rest are counted.


class CheckpointError(Exception):
    """A checkpoint could not be saved or restored; the message names the problem and the path."""


# --- pytree <-> (saveable tree, manifest) ----------------------------------------------------------------


def _is_typed_key(leaf: Any) -> bool:
    dtype = getattr(leaf, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)


def _leaf_spec(leaf: Any) -> dict[str, Any]:
    """Shape and dtype as recorded in the manifest; works for arrays, ShapeDtypeStructs and scalars."""
    if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
        return {"shape": list(leaf.shape), "dtype": str(leaf.dtype)}
    arr = np.asarray(leaf)
    return {"shape": list(arr.shape), "dtype": str(arr.dtype)}


def _fmt_spec(spec: Mapping[str, Any]) -> str:
    return f"{spec['dtype']}{list(spec['shape'])}"


def _paths(tree: Any) -> list[str]:
    return [jax.tree_util.keystr(p) or "<root>" for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _sha256(data: Any) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.asarray(data)).tobytes()).hexdigest()


def _key_impl_name(key: jax.Array, path: str) -> str:
    # Registered impls ('threefry2x32', 'rbg', ...) come back as their name, which wrap_key_data accepts.
    impl = jax.random.key_impl(key)
    if not isinstance(impl, str):
        raise CheckpointError(f"typed PRNG key {path} uses an unregistered impl {impl!r}; cannot save it")
    return impl


def _is_empty(leaf: Any) -> bool:
    # Orbax refuses zero-size arrays (MJX data has several, e.g. `act` of a model without actuators):
    # they are stored as a placeholder and rebuilt from the manifest's shape and dtype.
    return hasattr(leaf, "shape") and hasattr(leaf, "dtype") and math.prod(leaf.shape) == 0


_EMPTY = np.zeros((), np.int8)  # placeholder written for a zero-size leaf


def _to_saveable(leaf: Any) -> Any:
    """Typed keys -> their uint32 key data; zero-size arrays -> a placeholder; everything else as is."""
    if _is_empty(leaf):
        return _EMPTY
    return jax.random.key_data(leaf) if _is_typed_key(leaf) else leaf


def _encode(tree: Any) -> tuple[Any, dict[str, Any]]:
    """Returns the tree Orbax should write and its manifest (computed from the host copy that is hashed)."""
    saveable = jax.tree.map(_to_saveable, tree)
    leaves = jax.tree.leaves(tree)
    host = to_host(jax.tree.leaves(saveable))
    entries = []
    for path, leaf, data in zip(_paths(tree), leaves, host, strict=True):
        key_impl = _key_impl_name(leaf, path) if _is_typed_key(leaf) else None
        entries.append({"path": path, **_leaf_spec(leaf), "key_impl": key_impl, "sha256": _sha256(data)})
    return saveable, {"format": FORMAT, "leaves": entries}


def _abstract_leaf(leaf: Any) -> Any:
    """What Orbax restores one template leaf onto (typed keys: onto their key data)."""
    if _is_typed_key(leaf):
        data = jax.random.key_data(leaf) if isinstance(leaf, jax.Array) else jax.eval_shape(
            jax.random.key_data, leaf)
        return ocp.utils.to_shape_dtype_struct(data)
    if _is_empty(leaf):
        return ocp.utils.to_shape_dtype_struct(_EMPTY)
    if isinstance(leaf, jax.ShapeDtypeStruct):
        return leaf
    return ocp.utils.to_shape_dtype_struct(leaf)


def _check_manifest(manifest: Any, where: str) -> list[dict[str, Any]]:
    """Returns the manifest's leaf entries or raises if it is not one of ours."""
    ok = isinstance(manifest, dict) and manifest.get("format") == FORMAT and isinstance(
        manifest.get("leaves"), list)
    needed = {"path", "shape", "dtype", "key_impl", "sha256"}
    if not ok or not all(isinstance(e, dict) and needed <= e.keys() for e in manifest["leaves"]):
        raise CheckpointError(f"unrecognized or damaged manifest (expected format {FORMAT!r}) in {where}")
    return manifest["leaves"]


def _listing(items: Sequence[str]) -> str:
    more = f" ... and {len(items) - _MAX_LISTED} more" if len(items) > _MAX_LISTED else ""
    return "; ".join(items[:_MAX_LISTED]) + more


def _structure_problems(saved: list[dict[str, Any]], template: Any) -> list[str]:
    """Human-readable differences between the saved leaves and the template's leaves (empty if none)."""
    t_paths = _paths(template)
    s_paths = [e["path"] for e in saved]
    if t_paths != s_paths:
        only_t = [p for p in t_paths if p not in set(s_paths)]
        only_s = [p for p in s_paths if p not in set(t_paths)]
        problems = []
        if only_t:
            problems.append(f"in template but not in checkpoint: {_listing(only_t)}")
        if only_s:
            problems.append(f"in checkpoint but not in template: {_listing(only_s)}")
        return problems or ["same leaf paths but in a different order (different container types?)"]
    diffs = []
    for entry, leaf in zip(saved, jax.tree.leaves(template), strict=True):
        spec = _leaf_spec(leaf)
        if spec["shape"] != list(entry["shape"]) or spec["dtype"] != entry["dtype"]:
            diffs.append(f"{entry['path']}: checkpoint {_fmt_spec(entry)}, template {_fmt_spec(spec)}")
    return [f"shape/dtype differs: {_listing(diffs)}"] if diffs else []


def _decode(restored: Any, template: Any, saved: list[dict[str, Any]], where: str) -> Any:
    """Verifies each restored leaf against its checksum, re-wraps typed keys, rebuilds the template's tree."""
    leaves = jax.tree.leaves(restored)
    if len(leaves) != len(saved):
        raise CheckpointError(f"restored {len(leaves)} leaves, manifest lists {len(saved)}, in {where}")
    empty = [math.prod(e["shape"]) == 0 for e in saved]
    leaves = [jnp.zeros(e["shape"], e["dtype"]) if z else leaf for leaf, e, z in zip(leaves, saved, empty, strict=True)]
    host = to_host(leaves)
    bad = [e["path"] for e, data, z in zip(saved, host, empty, strict=True) if not z and _sha256(data) != e["sha256"]]
    if bad:
        raise CheckpointError(f"checkpoint data is corrupt (checksum mismatch) in {where}: {_listing(bad)}")
    out = [jax.random.wrap_key_data(leaf, impl=e["key_impl"]) if e["key_impl"] else leaf
           for leaf, e in zip(leaves, saved, strict=True)]
    return jax.tree.unflatten(jax.tree.structure(template), out)


# --- orbax plumbing --------------------------------------------------------------------------------------


def _short(err: BaseException, limit: int = 400) -> str:
    """First line of an Orbax/TensorStore error, without the multi-kilobyte TensorStore spec."""
    text = str(err).split("[tensorstore_spec", 1)[0].strip().splitlines()
    line = text[0] if text else ""
    return f"{type(err).__name__}: {line[:limit]}"


@contextlib.contextmanager
def _wrap_errors(what: str) -> Iterator[None]:
    """Turns any error from Orbax/TensorStore/json into a CheckpointError (KeyboardInterrupt passes)."""
    try:
        yield
    except CheckpointError:
        raise
    except Exception as err:
        raise CheckpointError(f"{what}: {_short(err)}") from err


def _json_safe(obj: Any, name: str) -> Any:
    """The JSON round trip of `obj` (tuples become lists), which is what a restore will see."""
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{name} must be a dict, got {type(obj).__name__}")
    try:
        return json.loads(json.dumps(obj))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{name} is not JSON-serializable: {err}") from err


def _check_step(step: Any) -> int:
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 0:
        raise CheckpointError(f"step must be a non-negative int, got {step!r}")
    return int(step)


def _is_complete(path: Path, items: Sequence[str]) -> bool:
    return path.is_dir() and _TMP_MARK not in path.name and all((path / i).is_dir() for i in items)


def _manager(ckpt_dir: Path, *, max_to_keep: int | None = None,
             create: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        create=create,
        # Synchronous: save() must be finished when it returns (Ctrl-C handler, then exit).
        enable_async_checkpointing=False,
        # Leftovers of crashed saves are removed when a saving manager is made; only saving managers,
        # so that a reader never deletes a directory that another process is still writing.
        cleanup_tmp_directories=create,
    )
    return ocp.CheckpointManager(ckpt_dir, options=options)


@contextlib.contextmanager
def _open_manager(ckpt_dir: Path, what: str, **kwargs: Any) -> Iterator[ocp.CheckpointManager]:
    with _wrap_errors(f"{what} {ckpt_dir}"):
        mngr = _manager(ckpt_dir, **kwargs)
    try:
        yield mngr
    finally:
        mngr.close()


def _scan(ckpt_dir: Path) -> tuple[list[int], list[str]]:
    """Finished steps (ascending) and the names of unfinished/unrecognized step directories."""
    if not ckpt_dir.exists():
        return [], []
    if not ckpt_dir.is_dir():
        raise CheckpointError(f"checkpoint path is not a directory: {ckpt_dir}")
    with _open_manager(ckpt_dir, "cannot list checkpoints in") as mngr:
        steps = sorted(mngr.all_steps())
    items = (STATE, CONFIG, MANIFEST)
    done = [s for s in steps if _is_complete(ckpt_dir / str(s), items)]
    skipped = [str(s) for s in steps if s not in done]
    skipped += sorted(p.name for p in ckpt_dir.iterdir() if _TMP_MARK in p.name)
    return done, skipped


def _restore_state(restore_fn: Callable[[Any], Any], template: Any, saved: list[dict[str, Any]],
                   where: str) -> Any:
    """Checks the template against the manifest, then restores the state item and verifies it."""
    problems = _structure_problems(saved, template)
    if problems:
        raise CheckpointError(f"checkpoint {where} does not match the template: " + " | ".join(problems))
    abstract = jax.tree.map(_abstract_leaf, template)
    with _wrap_errors(f"checkpoint data is corrupt or unreadable in {where}"):
        restored = restore_fn(ocp.args.Composite(**{STATE: ocp.args.StandardRestore(abstract)}))[STATE]
    return _decode(restored, template, saved, where)


# --- config comparison ------------------------------------------------------------------------------------


def _lookup(cfg: Mapping[str, Any], key: str) -> Any:
    """`cfg[key]`, else a dotted path into nested dicts ('network.actor_hidden'), else _MISSING."""
    if key in cfg:
        return cfg[key]
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return _MISSING
        node = node[part]
    return node


def _config_mismatches(saved: Mapping[str, Any], expected: Mapping[str, Any],
                      keys: Sequence[str] | None = None) -> list[str]:
    """Keys (all of `expected`'s if `keys` is None) whose values differ, as 'key: saved X, requested Y'."""
    saved, expected = _json_safe(saved, "saved config"), _json_safe(expected, "expected_config")
    out = []
    for key in expected.keys() if keys is None else keys:
        got, want = _lookup(saved, key), _lookup(expected, key)
        if got != want:
            out.append(f"{key!r}: saved {got!r}, requested {want!r}")
    return out


# --- public API: training checkpoints ------------------------------------------------------------------


def latest_step(ckpt_dir: str | Path) -> int | None:
    """The newest finished step in `ckpt_dir`, or None if there is none (or the directory does not exist).

    Unfinished saves (Orbax tmp directories) and step directories missing an item are ignored.
    """
    done, _ = _scan(Path(ckpt_dir).absolute())
    return done[-1] if done else None


def save(ckpt_dir: str | Path, step: int, state: Any, config: dict, *, max_to_keep: int = 3) -> Path:
    """Saves `state` (any pytree of arrays) and the JSON-able `config` as checkpoint `step`; returns its path.

    Blocks until the checkpoint is on disk. Atomic (tmp directory + rename). Keeps the `max_to_keep` newest
    steps (by step number) and deletes older ones. Saving a step that already exists raises, so a final
    save right after a periodic one at the same step should check `latest_step` first.
    """
    ckpt_dir, step = Path(ckpt_dir).absolute(), _check_step(step)
    if max_to_keep < 1:
        raise CheckpointError(f"max_to_keep must be >= 1, got {max_to_keep} (for {ckpt_dir})")
    config = _json_safe(config, "config")
    target = ckpt_dir / str(step)
    if target.exists():
        raise CheckpointError(f"checkpoint step {step} already exists: {target}")
    with _wrap_errors(f"cannot prepare the state for saving to {target}"):
        saveable, manifest = _encode(state)
    args = ocp.args.Composite(**{STATE: ocp.args.StandardSave(saveable), CONFIG: ocp.args.JsonSave(config),
                                 MANIFEST: ocp.args.JsonSave(manifest)})
    with _open_manager(ckpt_dir, "cannot open checkpoint directory", max_to_keep=max_to_keep,
                       create=True) as mngr:
        with _wrap_errors(f"saving checkpoint {target} failed"):
            # force: bypass the save-interval policy and the "step > latest_step" rule, which would
            # silently skip saving after a resume from an older step; existing steps were refused above.
            saved = mngr.save(step, args=args, force=True)
            mngr.wait_until_finished()
    if not saved or not _is_complete(target, (STATE, CONFIG, MANIFEST)):
        raise CheckpointError(f"Orbax did not write checkpoint {target}")
    return target


def restore(ckpt_dir: str | Path, template: Any, *, step: int | None = None,
            expected_config: dict | None = None,
            keys_must_match: tuple[str, ...] | None = None) -> tuple[Any, dict, int]:
    """Restores `(state, config, step)` from `ckpt_dir` onto the structure, shapes and dtypes of `template`.

    `step=None` takes the newest finished step. If `expected_config` is given, the keys in
    `keys_must_match` (all of `expected_config`'s keys if None; dotted paths reach into nested dicts) must
    have equal values in the saved config. Any problem raises CheckpointError; nothing falls back to an
    older step or a fresh state.
    """
    ckpt_dir = Path(ckpt_dir).absolute()
    if keys_must_match is not None and expected_config is None:
        raise CheckpointError(f"keys_must_match needs expected_config (restoring {ckpt_dir})")
    if not ckpt_dir.is_dir():
        problem = "is not a directory" if ckpt_dir.exists() else "does not exist"
        raise CheckpointError(f"checkpoint directory {problem}: {ckpt_dir}")
    done, skipped = _scan(ckpt_dir)
    ignored = f" (ignored unfinished/unrecognized: {', '.join(skipped)})" if skipped else ""
    if not done:
        raise CheckpointError(f"no finished checkpoint in {ckpt_dir}{ignored}")
    step = done[-1] if step is None else _check_step(step)
    if step not in done:
        raise CheckpointError(f"no finished checkpoint for step {step} in {ckpt_dir}; "
                              f"available steps: {done}{ignored}")
    where = str(ckpt_dir / str(step))
    with _open_manager(ckpt_dir, "cannot open checkpoint directory") as mngr:
        restore_fn = lambda args: mngr.restore(step, args=args)  # noqa: E731
        with _wrap_errors(f"checkpoint config/manifest is corrupt or unreadable in {where}"):
            meta = restore_fn(ocp.args.Composite(**{CONFIG: ocp.args.JsonRestore(),
                                                    MANIFEST: ocp.args.JsonRestore()}))
            config, manifest = meta[CONFIG], meta[MANIFEST]
        if not isinstance(config, dict):
            raise CheckpointError(f"checkpoint config is not a dict in {where}")
        if expected_config is not None:
            diffs = _config_mismatches(config, expected_config, keys_must_match)
            if diffs:
                raise CheckpointError(f"config mismatch with checkpoint {where}: " + "; ".join(diffs))
        state = _restore_state(restore_fn, template, _check_manifest(manifest, where), where)
    return state, config, step
