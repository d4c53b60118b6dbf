"""The command lines as a user meets them: every CLI module and every experiments/ script answers --help, each option
it lists has a line of help, and a method registered in the user's own module (`--import`) trains and evaluates."""

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from reforma_jax import evaluate, methods, render, reproduce, train
from reforma_jax.rl import attack

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("reforma_jax.train", "reforma_jax.evaluate", "reforma_jax.reproduce", "reforma_jax.render")
TOOLS = ("reforma_jax.archive",)  # commands that read no run's method (no --import)
SCRIPTS = tuple(sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "experiments").glob("*.py")))
SECTIONS = ("positional arguments:", "options:", "optional arguments:")  # argparse's headings (3.10+: options)


def help_entries(text: str) -> dict[str, str]:
    """{invocation: its help text ('' where it has none)} of every entry in an argparse help's argument sections.
    An entry is a line indented by exactly two spaces; its help follows on the same line after two or more spaces,
    or on the lines below, indented further."""
    entries: dict[str, str] = {}
    current = None
    in_args = False
    for line in text.splitlines():
        if line and not line.startswith(" "):  # a heading, or the description's own text
            in_args, current = line.strip() in SECTIONS, None
            continue
        if not in_args or not line.strip():
            continue
        if re.match(r"^  \S", line):
            current, _, rest = re.sub(r"\s{2,}", "\0", line.strip(), count=1).partition("\0")
            entries[current] = rest.strip()
        elif current is not None:
            entries[current] = (entries[current] + " " + line.strip()).strip()
    return entries


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "COLUMNS": "120", "JAX_PLATFORMS": "cpu", **extra}


# Sixteen fresh interpreters importing jax and MuJoCo take 30 s on 2 cores, nearly all of it the same imports: one
# fresh interpreter imports them once, then runs each `--help` in a process of its own, forked from it, all at once
# (a module as `python -m` runs it, a script as `python experiments/x.py` does, its folder first on sys.path).
DRIVER = r"""
import json, os, runpy, sys, traceback
import matplotlib, reforma_jax.render, reforma_jax.reproduce, reforma_jax.train  # the slow imports, once
jobs, out = json.loads(sys.argv[1]), sys.argv[2]
children = {}
for i, what in enumerate(jobs):
    pid = os.fork()
    if pid:
        children[pid] = what
        continue
    code = 1
    try:
        fd = os.open(os.path.join(out, f"{i}.txt"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        sys.argv = [what, "--help"]
        if what.endswith(".py"):
            sys.path.insert(0, os.path.dirname(os.path.abspath(what)))
            runpy.run_path(what, run_name="__main__")
        else:
            sys.modules.pop(what, None)  # run as __main__, not the copy the imports above made
            runpy.run_module(what, run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
codes = {}
for _ in children:
    pid, status = os.wait()
    codes[children[pid]] = os.waitstatus_to_exitcode(status)
print(json.dumps(codes))
"""


def help_of_every_cli(tmp: Path) -> dict[str, tuple[int, str]]:
    """{CLI module or script: (exit code, what --help printed)}."""
    jobs = [*MODULES, *TOOLS, *SCRIPTS]
    p = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(jobs), str(tmp)], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    codes = json.loads(p.stdout.strip().splitlines()[-1])
    return {w: (codes[w], (tmp / f"{i}.txt").read_text()) for i, w in enumerate(jobs)}


def test_the_help_checker_finds_an_option_without_help():
    ap = argparse.ArgumentParser(prog="x", description="Usage notes:\n  --not-an-option  in the description",
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path", help="a path")
    ap.add_argument("--documented-with-a-long-name", metavar="VALUE", help="first line, which wraps onto the next "
                    "line where the terminal is narrow " * 3)
    ap.add_argument("--bare", type=int)
    ap.add_argument("-q", action="store_true")
    got = help_entries(ap.format_help())
    assert set(got) == {"-h, --help", "path", "--documented-with-a-long-name VALUE", "--bare BARE", "-q"}
    assert [k for k, v in got.items() if not v] == ["--bare BARE", "-q"]
    assert got["--documented-with-a-long-name VALUE"].startswith("first line, which wraps")


def test_every_cli_and_script_answers_help_and_documents_every_option(tmp_path):
    done = help_of_every_cli(tmp_path)
    failed = {w: out.strip().splitlines()[-1:] for w, (code, out) in done.items() if code != 0}
    assert not failed, f"--help failed: {failed}"
    bare = {}
    for what, (_, out) in done.items():
        entries = help_entries(out)
        assert "-h, --help" in entries, (what, out[-500:])
        if missing := [k for k, v in entries.items() if not v]:
            bare[what] = missing
    assert not bare, f"options without help: {bare}"
    # reproduce --only lists every choice it takes: each stage and each artifact
    only = next(v for k, v in help_entries(done["reforma_jax.reproduce"][1]).items() if k.startswith("--only"))
    assert all(re.search(rf"\b{name}\b", only) for name in (*reproduce.STAGES, *reproduce.ONLY)), only
    # every CLI that reads a run's method takes --import
    for what in MODULES:
        assert any(k.startswith("--import MODULE") for k in help_entries(done[what][1])), what


TOY = '''from reforma_jax import methods

methods.register(methods.Method("toy-cli", "a toy: two adversaries, the worse one attacks, α ~ U[0.5, 1] α_train",
                                herd_size=2, worst_k=1, alpha=(0.5, 1.0)))
'''


@pytest.fixture
def toy_module(tmp_path):
    """A user's module, my_methods.py in tmp_path, that registers toy-cli (imported into this process only by the
    tests that pass --import; unregistered again afterwards)."""
    (tmp_path / "my_methods.py").write_text(TOY)
    yield tmp_path
    methods.METHODS.pop("toy-cli", None)
    sys.modules.pop("my_methods", None)


def test_a_user_module_s_method_trains_and_evaluates_from_the_cli(toy_module, capsys):
    tmp, run = toy_module, toy_module / "run"
    cache = jax.config.jax_compilation_cache_dir or str(tmp / "xla")  # the suite's own compilation cache
    p = subprocess.run([sys.executable, "-m", "reforma_jax.train", "hover", "--method", "toy-cli", "--import",
                        "my_methods", "--preset", "tiny", "--set", "task.episode_s=0.5", "--out", str(run),
                        "--no-progress"], cwd=tmp, env=_env(PYTHONPATH=str(tmp), REFORMA_JAX_XLA_CACHE=cache),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((run / "config.json").read_text())["method"] == "toy-cli" and "toy-cli" in p.stdout
    # without the module, the run directory says what to pass (and nothing is evaluated)
    assert "toy-cli" not in methods.METHODS
    assert evaluate.main([str(run), "--preset", "tiny", "--no-store"]) == 2
    err = capsys.readouterr().err
    assert f"{run}: unknown method 'toy-cli': pass --import MODULE that registers it" in err, err
    with pytest.raises(ValueError, match="unknown method 'toy-cli': pass --import MODULE"):
        render.load_for_render(run)  # render reads the run's method too
    # with it, given as a file (no PYTHONPATH), the run evaluates and its table names the method (the learned rows,
    # whose compile is most of an evaluation, are test_evaluate.py's)
    p = subprocess.run([sys.executable, "-m", "reforma_jax.evaluate", str(run), "--import", "./my_methods.py",
                        "--preset", "tiny", "--no-learned", "--no-store", "--json", "eval.json"],
                       cwd=tmp, env=_env(REFORMA_JAX_XLA_CACHE=cache), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp / "eval.json").read_text())
    assert [r["method"] for r in res["runs"]] == ["toy-cli"] and "| toy-cli |" in p.stdout
    assert set(res["runs"][0]["conditions"]) == set(evaluate.FIXED) and res["preset"] == "tiny"


def test_evaluate_picks_its_budget_by_backend_and_says_when_it_is_not_the_paper_s(tmp_path, capsys):
    """As train picks its preset: cpu on this CPU, whose budget and episodes are reproduce's cpu preset's; stdout and
    the JSON say when the budget is not the converged one; --adv-* and --episodes override the preset's."""
    assert jax.default_backend() == "cpu"
    cpu, gpu, nope = reproduce.PRESETS["cpu"], reproduce.PRESETS["gpu"], str(tmp_path / "nope")
    preset, budget, episodes = evaluate._budget(evaluate._parser().parse_args([nope]))
    assert (preset, budget, episodes) == ("cpu", cpu.budget, cpu.episodes) and budget != attack.CONVERGED_BUDGET
    assert evaluate._budget(evaluate._parser().parse_args([nope, "--preset", "gpu"])) == (
        "gpu", attack.CONVERGED_BUDGET, gpu.episodes)
    got = evaluate._budget(evaluate._parser().parse_args([nope, "--adv-iters", "5", "--adv-envs", "32",
                                                          "--adv-seeds", "1", "--episodes", "16"]))
    assert got == ("cpu", dataclasses.replace(cpu.budget, iterations=5, envs=32, seeds=1), 16)
    assert evaluate.main([nope]) == 2  # the budget is said before any run is read
    out = capsys.readouterr().out
    assert out.startswith(f"evaluate: preset cpu, {cpu.episodes} episodes per condition\nnote: ")
    assert f"{cpu.budget.env_steps:,} env steps each), not the paper's converged one" in out
    assert evaluate.main([nope, "--preset", "gpu"]) == 2
    out = capsys.readouterr().out
    assert "learned adversaries: the paper's budget" in out and "note:" not in out
    assert evaluate.main([nope, "--preset", "gpu", "--adv-seeds", "1"]) == 2
    assert "the gpu preset's as the --adv-* options changed it" in capsys.readouterr().out
    assert evaluate.main([nope, "--no-learned"]) == 2
    assert "note:" not in capsys.readouterr().out  # no learned adversary, nothing to say about its budget


def test_unknown_methods_and_modules_are_clear_errors(toy_module, capsys, monkeypatch):
    with pytest.raises(SystemExit) as e:
        train.main(["hover", "--method", "toy-cli", "--preset", "tiny"])
    assert e.value.code == 2 and "pass --import MODULE that registers it" in capsys.readouterr().err
    for argv in (["--import", "no_such_module_here"], ["--import", "./no_such_file.py"]):
        with pytest.raises(SystemExit) as e:
            train.main(["hover", *argv])
        err = capsys.readouterr().err
        assert e.value.code == 2 and f"--import {argv[1]}: cannot import it" in err and "Traceback" not in err
    (toy_module / "broken.py").write_text("raise RuntimeError('half-written')\n")
    with pytest.raises(SystemExit):
        evaluate.main([str(toy_module), "--import", str(toy_module / "broken.py")])
    assert "broken.py: cannot import it (RuntimeError: half-written)" in capsys.readouterr().err
    # reproduce: --import brings the user's method into the plan (Tables II–III's train stage: one run more)
    monkeypatch.syspath_prepend(str(toy_module))
    argv = ["--out", str(toy_module / "paper"), "--preset", "tiny", "--dry-run", "--only", "table2", "--controllers",
            "parity", "--methods", "ppo,toy-cli"]
    with pytest.raises(SystemExit):
        reproduce.main(argv)
    assert "unknown method 'toy-cli'" in capsys.readouterr().err
    assert reproduce.main([*argv, "--import", "my_methods"]) == 0
    assert re.search(r"^\| train \| 2 \| 2 \|", capsys.readouterr().out, re.M)
    assert not (toy_module / "paper" / "runs").exists()
