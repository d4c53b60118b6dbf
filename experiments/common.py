"""What the experiment scripts share: knob defaults per preset, the attack budget, the exact command, merging an
earlier partial result, and training one method into a fresh run directory."""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import signal
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from reforma_jax import checkpoint, evaluate, methods, train
from reforma_jax.config import TrainConfig, build_config
from reforma_jax.rundir import RunDir
from reforma_jax.runlog import versions, write_json


def parse(ap: argparse.ArgumentParser, argv: list[str] | None,
          defaults: dict[str, dict[str, Any]]) -> tuple[argparse.Namespace, Path]:
    """Parse argv; fill every option left at None from the knob defaults of --preset; create --out."""
    args = ap.parse_args(argv)
    for k, v in defaults[args.preset].items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return args, out


def attack_budget(args: argparse.Namespace, defaults: dict[str, Any]) -> evaluate.AttackBudget:
    return evaluate.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs,
                                 unroll=defaults["adv_unroll"], minibatches=defaults["adv_minibatches"])


def command(argv: list[str] | None, script: str) -> str:
    """The command line as run (or as `main(argv)` was called)."""
    return " ".join([Path(sys.executable).name, *(sys.argv if argv is None else [script, *argv])])


def load_previous(ap: argparse.ArgumentParser, path: str | None, settings: dict[str, Any]) -> dict[str, Any] | None:
    """An earlier (partial) result to merge, refused (a clear parser error) if made with other settings."""
    if not path or not Path(path).is_file():
        return None
    prev = json.loads(Path(path).read_text())
    if prev.get("settings") != settings:
        ap.error(f"--previous {path} was made with other settings: {prev.get('settings')}")
    return prev


def method_config(preset: str, task: str, method: str, *, seeds: int, steps: float, adapt_steps: float | None = None,
                  controller: str = "parity", **extra: Any) -> TrainConfig:
    """A method's config for an experiment: the phase-2 budget applies to methods with a phase 2 only; on the tiny
    preset, 1-s episodes (the herd's scoring runs whole episodes sequentially)."""
    over = {"task": task, "method": method, "seeds": seeds, "total_steps": int(steps), "controller": controller,
            **extra}
    if methods.get(method).adaptation is not None and adapt_steps is not None:
        over["adapt_steps"] = int(adapt_steps)
    if preset == "tiny":
        over.setdefault("task.episode_s", 1.0)
    return build_config(preset, over)


def train_fresh(cfg: TrainConfig, run_dir: Path, label: str = "", *, resume: bool = False) -> dict[str, Any]:
    """Train `cfg` into an emptied `run_dir`; → the summary without per-phase details, plus the config.

    resume: if `run_dir` already holds this config's run, continue it from its checkpoint, or, when it finished,
    return its summary without training (a stopped run picks up where it was)."""
    label = label or f"{cfg.task}/{cfg.method}"
    rd = RunDir(run_dir)
    if resume and checkpoint.latest_step(rd.phase("phase1").checkpoints) is not None:
        if rd.read_config().to_dict() != cfg.to_dict():
            raise SystemExit(f"error: {run_dir} holds a run of another config; it cannot be resumed")
        if (prev := rd.read_summary()) is not None and prev.get("deployed") and not prev["interrupted"]:
            print(f"{label}: already trained in {run_dir}", flush=True)
            s = prev
        else:
            s = train.run(cfg, run_dir, resume=True, progress=False)
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
        s = train.run(cfg, run_dir, progress=False)
    state = "interrupted (checkpoint saved)" if s["interrupted"] else "trained"
    print(f"{state} {label}: {s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} (wall "
          f"{s['wall_s']:.0f} s, train {s['train_s']:.0f} s, compile {s['compile_s']:.0f} s)", flush=True)
    return {k: v for k, v in s.items() if k not in ("phase1", "phase2")} | {"config": cfg.to_dict()}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """`timeout` sends SIGTERM: raise KeyboardInterrupt instead, so evaluations keep the conditions they finished."""
    signal.signal(signal.SIGTERM, _interrupt)


def run_main(main, kept: str) -> None:
    """A script's entry point: SIGTERM / Ctrl-C end it with exit status 130 and a line saying what was kept."""
    stop_on_sigterm()
    try:
        main()
    except KeyboardInterrupt:
        print(f"interrupted: {kept}", file=sys.stderr, flush=True)
        raise SystemExit(130) from None


@contextlib.contextmanager
def condition_cache(path: Path | None, key: dict[str, Any]) -> Iterator[tuple[dict[str, Any], Callable[[], None]]]:
    """(conditions, save): a dict of finished evaluation conditions ({condition: per-seed returns}, for
    `evaluate_policies(out=conditions, on_condition=save)`), kept in the JSON file `path` (atomically: by `save()`
    after every condition, since a process killed while the GPU is busy runs no handler, and again on leaving) so
    that a stopped run, or another process, need not evaluate them again. `key` (run, episodes, seed,
    attack budget, condition list) must match the file's, else it is a clear error; the file also records where
    each of its conditions was computed.

    path None: a plain dict, nothing kept."""
    if path is None:
        yield {}, lambda: None
        return
    path = Path(path)
    doc = {"key": key, "conditions": {}, "computed_on": []}
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"error: the evaluation cache {path} is not valid JSON ({e}); remove it") from None
        if doc.get("key") != key:
            raise SystemExit(f"error: the evaluation cache {path} was made with other settings: {doc.get('key')}")
    conds = doc["conditions"]
    before = set(conds)
    v = versions()
    stamp = {"conditions": [], "devices": v["devices"], "jax": v.get("jax"),
             "command": command(None, Path(sys.argv[0]).name)}

    def save() -> None:  # this process's one `computed_on` entry grows with every condition it adds
        if set(conds) != before:
            if not stamp["conditions"]:
                doc["computed_on"].append(stamp)
            stamp["conditions"] = sorted(set(conds) - before)
            write_json(path, doc, indent=1)

    try:
        yield conds, save
    finally:
        save()


def union(seen: list[str], more: list[str]) -> list[str]:
    """`seen` followed by what `more` adds (in order, without repeats): device lists of merged results."""
    return seen + [d for d in dict.fromkeys(more) if d not in seen]


def cache_devices(paths: list[Path]) -> list[str]:
    """The devices that computed the conditions kept in these evaluation caches (in order, without repeats)."""
    seen: list[str] = []
    for p in paths:
        if Path(p).is_file():
            for c in json.loads(Path(p).read_text()).get("computed_on", []):
                seen = union(seen, c["devices"])
    return seen
