"""Where a run's compile goes, with the persistent compilation cache and without: what a cold start with the
default cache pays on top of one with the cache off.

Trains bench_train.py's run A (hover, one seed, an evaluation after every chunk) for one chunk, in three fresh
processes one after another: the cache off, cold (a new cache folder) and warm (the same folder again). Each process
times, from jax.monitoring's duration events and around the cache's own steps:

  - trace, lower: jax's tracing of programs to jaxprs and their lowering to StableHLO;
  - backend compile: XLA's compiles, cache look-ups and cache writes included;
  - cache writes: the persistent cache's writes (serialize the executable, compress it, write the file), of which
    compress is the compression alone, over `bytes` of serialized executables (jax uses zstandard where it is
    installed, else zlib: `compressor`; `--zlib` makes it zlib); `zstd_would_s` is zstandard's time on the same
    bytes, where zstandard is installed;
  - export: the kept traced programs (`xla_cache.compile_program`): tracing, lowering, exporting and writing them
    (its tracing and lowering are in trace and lower too), of which export serialize is the serialization and
    export write the file's write;
  - REFORMA_JAX_KEEP_TRACED=0 in the environment keeps no traced program: the cold start's cost of the XLA cache
    alone.

The event sums cover every program the process compiles (the envs' setup programs as well as the chunk and the
evaluation) and overlap where two compile at once (on an accelerator the evaluation compiles beside the chunk), so
compare a row's `compile_s` (the run's own wall time of compiling its chunk and evaluation) across rows, and the parts
within a row.

    PYTHONUNBUFFERED=1 python experiments/profile_cold_start.py [--preset gpu] [--out DIR]
    python experiments/profile_cold_start.py --preset tiny --min-compile-s 0 --out /tmp/cs   # CPU smoke run

Writes DIR/profile_cold_start.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

MODES = ("off", "cold", "warm")
EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
          "/jax/core/compile/backend_compile_duration": "backend_compile_s"}
COLUMNS = ("compile_s", "trace_s", "lower_s", "backend_compile_s", "cache_write_s", "compress_s", "bytes",
           "zstd_would_s", "export_s", "export_serialize_s", "export_write_s")


def _timed(obj, name: str, acc: dict, key: str, on_call=None) -> None:
    """Wrap obj.name so that its seconds add up in acc[key] (and on_call sees its arguments)."""
    fn = getattr(obj, name)

    def wrapped(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            acc[key] += time.perf_counter() - t
            if on_call:
                on_call(*a)

    setattr(obj, name, wrapped)


def child(args: argparse.Namespace) -> None:
    """One process: train one chunk of run A with the cache off or in args.cache; write the times to args.result."""
    import jax
    from jax._src import compilation_cache  # the cache's own steps: timed where jax does them

    from reforma_jax import runlog, xla_cache
    from reforma_jax.config import build_config
    from reforma_jax.training import driver

    acc: dict = defaultdict(float)
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, s, **_: acc.__setitem__(EVENTS[event], acc[EVENTS[event]] + s) if event in EVENTS else None)
    raw: list[bytes] = []
    _timed(compilation_cache, "put_executable_and_time", acc, "cache_write_s")
    _timed(compilation_cache, "compress_executable", acc, "compress_s", on_call=raw.append)
    _timed(xla_cache, "_export_kept", acc, "export_s")
    _timed(jax.export.Exported, "serialize", acc, "export_serialize_s")  # within export_s
    write = runlog.write_atomic  # as xla_cache calls it: the kept programs' files (*.jaxexport) are timed

    def timed_write(path, *a, **k):
        t = time.perf_counter()
        try:
            return write(path, *a, **k)
        finally:
            if str(path).endswith(".jaxexport"):
                acc["export_write_s"] += time.perf_counter() - t

    runlog.write_atomic = timed_write
    if args.zlib:  # what jax's cache does where zstandard is not installed
        compilation_cache.zstandard = None
        if hasattr(compilation_cache, "zstd"):
            compilation_cache.zstd = None
    if args.mode != "off":
        xla_cache.enable(args.cache, min_compile_s=args.min_compile_s)
    cfg = build_config(args.preset, {"task": "hover", "seeds": 1, "eval_every": 1})
    cfg = build_config(args.preset, {"task": "hover", "seeds": 1, "eval_every": 1,
                                     "total_steps": cfg.steps_per_iter * cfg.iters_per_chunk})
    shutil.rmtree(args.run_dir, ignore_errors=True)
    s = driver.run(cfg, args.run_dir, progress=False)
    acc["bytes"] = sum(len(b) for b in raw)
    try:
        import zstandard
    except ImportError:
        zstandard = None
    if zstandard is not None and raw:
        t = time.perf_counter()
        for b in raw:
            zstandard.ZstdCompressor().compress(b)
        acc["zstd_would_s"] = time.perf_counter() - t
    compressor = ("zstandard" if getattr(compilation_cache, "zstandard", None)
                  or getattr(compilation_cache, "zstd", None) else "zlib")
    runlog.write_json(args.result, {**acc, "compile_s": s["compile_s"], "compressor": compressor,
                                    "device": jax.devices()[0].device_kind})


def table(rows: dict[str, dict]) -> str:
    """The markdown table of the three processes' times (seconds; bytes in MB)."""
    head = "| cache | " + " | ".join(c.replace("_s", " s").replace("bytes", "MB") for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for mode, r in rows.items():
        cells = [f"{r.get(c, 0.0) / 1e6:.1f}" if c == "bytes" else f"{r.get(c, 0.0):.2f}" for c in COLUMNS]
        lines.append(f"| {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="gpu", help="training preset (gpu, cpu, tiny)")
    ap.add_argument("--out", default=os.environ.get("OUT", "profile_out"),
                    help="folder of profile_cold_start.json (default: $OUT or profile_out)")
    ap.add_argument("--min-compile-s", type=float, default=1.0,
                    help="the cache keeps programs that took this long to compile (xla_cache.enable's default)")
    ap.add_argument("--zlib", action="store_true", help="the cache compresses with zlib even where zstandard is "
                    "installed (what a machine without zstandard does)")
    ap.add_argument("--child", choices=MODES, dest="mode", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    ap.add_argument("--run-dir", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mode:
        return child(args)
    out = Path(args.out)
    work = out / "cold_start_work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    from reforma_jax.runlog import versions, write_json

    res = {"artifact": "profile_cold_start", "versions": versions(), "settings": vars(args), "runs": {}}
    for mode in MODES:
        result = work / f"{mode}.json"
        cmd = [sys.executable, __file__, "--child", mode, "--cache", str(work / "xla_cache"), "--preset", args.preset,
               "--run-dir", str(work / f"run_{mode}"), "--result", str(result),
               "--min-compile-s", str(args.min_compile_s), *(["--zlib"] if args.zlib else [])]
        t = time.perf_counter()
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}  # off is off, cold is new
        subprocess.run(cmd, check=True, env=env)
        res["runs"][mode] = {**json.loads(result.read_text()), "process_s": time.perf_counter() - t}
        write_json(out / "profile_cold_start.json", res)
        print(f"{mode}: {res['runs'][mode]}", flush=True)
    print(f"\ndevice: {res['runs']['off']['device']}; preset {args.preset}; the cache compresses with "
          f"{res['runs']['cold']['compressor']}")
    print(table(res["runs"]))


if __name__ == "__main__":
    main()
