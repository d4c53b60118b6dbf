"""The kept traced programs (xla_cache.compile_program): a second compile of the same program loads it without
tracing and computes the same numbers; another key or shape is another program; a damaged file is traced again."""

import sys
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import xla_cache


@flax.struct.dataclass
class Carry:
    x: jax.Array
    n: jax.Array
    scale: float = flax.struct.field(pytree_node=False, default=2.0)


TRACES: list[int] = []


def step(c: Carry, k: jax.Array) -> tuple[Carry, dict[str, jax.Array]]:
    TRACES.append(1)
    y = jnp.tanh(c.x * c.scale + jax.random.normal(k, c.x.shape))
    return c.replace(x=y, n=c.n + 1), {"mean": jnp.mean(y), "all": y}


@pytest.fixture(autouse=True)
def keep_traced(monkeypatch):
    monkeypatch.setenv("REFORMA_JAX_KEEP_TRACED", "1")  # the suite runs with it off (conftest.py)


def _files(tag: str) -> set[Path]:
    return set((Path(jax.config.jax_compilation_cache_dir) / "exported").glob(f"{tag}-*.jaxexport"))


def test_a_kept_program_loads_without_tracing_and_computes_the_same(capsys):
    tag = f"test-{np.random.default_rng().integers(1 << 30)}"  # a fresh name: the suite's cache is shared
    c, k = Carry(x=jnp.linspace(-1, 1, 8), n=jnp.int32(0)), jax.random.key(0)
    want = jax.jit(step)(c, k)
    TRACES.clear()

    first = xla_cache.compile_program(step, (c, k), key={"run": 1}, name=tag)
    assert len(TRACES) == 1 and len(_files(tag)) == 1 and first.kept
    again = xla_cache.compile_program(step, (c, k), key={"run": 1}, name=tag)
    assert len(TRACES) == 1  # loaded from the file: step's Python did not run
    for f in (first, again):
        got = f(c, k)
        assert jax.tree.structure(got) == jax.tree.structure(want) and got[0].scale == 2.0
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True))

    xla_cache.compile_program(step, (c, k), key={"run": 2}, name=tag)  # another key
    before, small = _files(tag), c.replace(x=jnp.zeros(4))
    xla_cache.compile_program(step, (small, k), key={"run": 1}, name=tag)  # another shape
    assert len(TRACES) == 3 and len(_files(tag)) == 3

    (path,) = _files(tag) - before
    path.write_bytes(b"not a program")
    f = xla_cache.compile_program(step, (small, k), key={"run": 1}, name=tag)
    assert "unreadable" in capsys.readouterr().err and len(TRACES) == 4
    assert np.array_equal(f(small, k)[0].x, jax.jit(step)(small, k)[0].x)


def test_a_donated_carry_is_donated():
    tag = f"test-{np.random.default_rng().integers(1 << 30)}"
    c, k = Carry(x=jnp.ones(16), n=jnp.int32(0)), jax.random.key(1)
    f = xla_cache.compile_program(step, (c, k), key=None, donate_argnums=(0,), name=tag)
    out, _ = f(c, k)
    assert int(out.n) == 1 and c.x.is_deleted() and not k.is_deleted()


def test_a_changed_user_module_or_a_notebook_is_not_served_a_kept_program(tmp_path, monkeypatch):
    """The source of loaded modules outside the installed libraries keys a kept program (a user's method edited
    between two processes is traced again); from a notebook, IPython or the REPL nothing is kept."""
    tag = f"test-{np.random.default_rng().integers(1 << 30)}"
    mod = tmp_path / f"user_method_{tag.replace('-', '_')}.py"
    mod.write_text("import jax.numpy as jnp\n\ndef f(x):\n    return jnp.sin(x)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    user = __import__(mod.stem)
    x = jnp.linspace(0, 1, 4)
    xla_cache.compile_program(user.f, (x,), key=None, name=tag)
    mod.write_text(mod.read_text() + "# edited\n")
    xla_cache._CODE_DIGEST.clear()  # a new process: the digest is memoized per process
    xla_cache.compile_program(user.f, (x,), key=None, name=tag)
    assert len(_files(tag)) == 2

    monkeypatch.setattr(sys, "ps1", ">>> ", raising=False)  # the REPL's prompt
    y = jnp.linspace(0, 1, 5)  # a shape not kept yet
    f = xla_cache.compile_program(user.f, (y,), key=None, name=tag)
    assert len(_files(tag)) == 2 and not f.kept and np.allclose(f(y), np.sin(np.asarray(y)))
    monkeypatch.delattr(sys, "ps1")
    # IPython imported without a shell (a script that runs notebooks through nbclient) keeps its programs; a running
    # shell or kernel (get_ipython() answers) keeps nothing
    fake = type(sys)("IPython")
    fake.get_ipython = lambda: None
    monkeypatch.setitem(sys.modules, "IPython", fake)
    assert xla_cache.compile_program(user.f, (y,), key=None, name=tag).kept and len(_files(tag)) == 3
    fake.get_ipython = lambda: object()
    z = jnp.linspace(0, 1, 6)
    assert not xla_cache.compile_program(user.f, (z,), key=None, name=tag).kept and len(_files(tag)) == 3
    monkeypatch.setenv("REFORMA_JAX_KEEP_TRACED", "0")
    monkeypatch.delitem(sys.modules, "IPython")
    assert not xla_cache.compile_program(user.f, (z,), key=None, name=tag).kept and len(_files(tag)) == 3
