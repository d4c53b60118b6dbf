"""The package as a user gets it: the wheel carries the MJCF and flies outside the repository; a first import is
quiet; its layers import only downwards."""

import ast
import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FLY = """
import jax, jax.numpy as jnp, reforma_jax
from reforma_jax import tasks
env = tasks.make("gate")
s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
s = jax.vmap(env.step)(s, jnp.zeros((2, 4)))
print(reforma_jax.__file__, float(s.obs[0, 2]))
"""


def test_wheel_holds_the_mjcf_and_flies_from_another_folder(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"), str(ROOT)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp_path / "dist").glob("reforma_jax-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "reforma_jax/assets/quadrotor.xml" in names, names
    for init in (ROOT / "reforma_jax").rglob("__init__.py"):  # pyproject.toml lists the packages by hand
        assert init.relative_to(ROOT).as_posix() in names, f"{init.parent.name} is missing from pyproject's packages"
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    p = subprocess.run([sys.executable, "-c", FLY], cwd=elsewhere, env={**os.environ, "PYTHONPATH": str(site)},
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    file, z = p.stdout.split()
    assert Path(file).is_relative_to(site) and 0.2 < float(z) < 0.4  # the installed copy, gate start z ≈ 0.3


def test_first_import_prints_no_third_party_noise():
    code = "import reforma_jax.evaluate, reforma_jax.reproduce, reforma_jax.train"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and p.stdout == "" and "warp" not in p.stderr, (p.stdout, p.stderr)


def test_source_checkout_not_installed_reads_the_checkouts_mjcf(monkeypatch):
    """Run from a checkout on PYTHONPATH, there is no package reforma_jax.assets: the MJCF is the checkout's
    assets/quadrotor.xml; with neither, the error names the file."""
    import importlib.resources

    from reforma_jax.sim import quadrotor

    def no_package(name):
        raise ModuleNotFoundError(f"No module named {name!r}")

    monkeypatch.setattr(importlib.resources, "files", no_package)
    assert quadrotor._asset("quadrotor.xml") == Path(__file__).resolve().parents[1] / "assets" / "quadrotor.xml"
    try:
        quadrotor._asset("missing.xml")
    except FileNotFoundError as e:
        assert "missing.xml" in str(e) and "pip install" in str(e)
    else:
        raise AssertionError("a missing asset must raise")



LAYERS = ("sim", "tasks", "rl")  # then everything else: train, evaluate, reproduce, the CLIs
UTILITIES = {"prng", "treeutil", "xla_cache", "fields", "runlog", "stats"}  # helpers any layer may use


def _package_imports(source: str, package: tuple[str, ...]) -> set[str]:
    """The reforma_jax modules a module of `package` (("reforma_jax", "rl") for reforma_jax/rl/x.py) imports in
    `source`, in any scope, relative imports resolved; dotted names below reforma_jax."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            base = ".".join(package[:len(package) - node.level + 1]) if node.level else ""
            module = ".".join(x for x in (base, node.module) if x)
            if module.split(".")[0] == "reforma_jax":  # `from reforma_jax import policy`, `from . import deploy`
                names_are_modules = node.module is None or module == "reforma_jax"
                out |= {f"{module}.{a.name}" for a in node.names} if names_are_modules else {module}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "reforma_jax"}
    return {m.split(".", 1)[1] for m in out if "." in m}


def _layering_errors(paths: list[Path], allowed: set[str]) -> list[str]:
    return [f"{p.relative_to(ROOT)} imports reforma_jax.{m}" for p in paths
            for m in sorted(_package_imports(p.read_text(encoding="utf-8"), p.relative_to(ROOT).parts[:-1]))
            if m.split(".")[0] not in allowed]


def test_layers_import_only_downwards():
    """sim → tasks → rl → the rest: a module of a layer imports its own layer, the layers below it and the
    utilities, never a module above it (the learned attack acts with a deployed policy through `rl.deploy`); the
    utilities import only each other and sim (the MJCF's path)."""
    pkg = ROOT / "reforma_jax"
    bad = _layering_errors([pkg / f"{u}.py" for u in sorted(UTILITIES)], UTILITIES | {"sim"})
    for i, layer in enumerate(LAYERS):
        bad += _layering_errors(sorted((pkg / layer).rglob("*.py")), set(LAYERS[:i + 1]) | UTILITIES)
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_layering_check_reads_every_import_form():
    """The check above sees absolute, `from reforma_jax import`, relative, aliased and function-level imports."""
    text = ("from reforma_jax import policy\nfrom reforma_jax.train import run\nfrom ..evaluate import x\n"
            "from . import deploy\nimport reforma_jax.render as r\n\ndef f():\n    from reforma_jax.paper import y\n")
    got = _package_imports(text, ("reforma_jax", "rl"))
    assert got == {"policy", "train", "evaluate", "rl.deploy", "render", "paper"}, got
