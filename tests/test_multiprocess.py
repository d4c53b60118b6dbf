"""Several processes (`jax.distributed`, JAX's multi-controller runtime) on one CPU machine: 2 processes of 2 virtual
CPU devices each, a coordinator on a free local port and gloo collectives, train the tiny preset with the env batch
sharded over the 4 global devices (tests/multiprocess_worker.py runs the CLI with --distributed). The result equals
one process with 4 virtual devices; only process 0 writes the run's files; the run resumes in one process. Every
child runs in its own process group under a deadline: the first to fail, or the deadline, kills the others."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from reforma_jax import checkpoint, runlog, train
from reforma_jax.config import build_config

REPO = Path(__file__).resolve().parents[1]
WORKER = REPO / "tests" / "multiprocess_worker.py"
DEADLINE_S = 600  # the whole test: 3 to 4 minutes on a loaded 2-core CPU, most of it compiling
TINY = ["hover", "--preset", "tiny", "--method", "ppo", "--no-progress"]  # 4 chunks of 2 iterations, 1 seed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict[str, str]:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    cache = jax.config.jax_compilation_cache_dir
    return {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO),
            **({"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
               if cache else {})}


class Children:
    """Worker subprocesses, each in its own process group (so that a kill takes whatever it started), logging to
    files; `kill` ends the ones still running."""

    def __init__(self, root: Path):
        self.root, self.procs = root, {}

    def start(self, name: str, devices: int, *commands: list[str]) -> subprocess.Popen:
        log = (self.root / f"{name}.log").open("w")
        p = subprocess.Popen([sys.executable, str(WORKER), str(self.root), str(self.root / f"{name}.audit.json")],
                             env=_env(devices), cwd=REPO, stdin=subprocess.PIPE, stdout=log,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.procs[name] = p
        self.send(name, *commands)
        return p

    def send(self, name: str, *commands: list[str], close: bool = False) -> None:
        p = self.procs[name]
        for argv in commands:
            p.stdin.write(json.dumps(argv) + "\n")
        p.stdin.flush()
        if close:
            p.stdin.close()

    def log(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text()

    def wait(self, names: list[str], deadline: float) -> None:
        """Until all of `names` exit 0; the first nonzero exit, or the deadline, kills every child and fails."""
        while True:
            codes = {n: self.procs[n].poll() for n in names}
            failed = {n: c for n, c in codes.items() if c not in (None, 0)}
            late = time.monotonic() > deadline
            if failed or late:
                self.kill()
                why = f"exited {failed}" if failed else f"still running at the deadline: {sorted(codes)}"
                pytest.fail(f"worker(s) {why}\n" + "\n".join(f"--- {n}\n{self.log(n)[-3000:]}" for n in names))
            if all(c == 0 for c in codes.values()):
                return
            time.sleep(0.1)

    def kill(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        for p in self.procs.values():
            p.wait()


@pytest.fixture
def children(tmp_path):
    c = Children(tmp_path)
    try:
        yield c
    finally:
        c.kill()


def test_children_are_killed_when_one_fails(tmp_path):
    """The harness does not hang on a process that waits forever for a failed peer (a collective never joined)."""
    c = Children(tmp_path)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
    failing = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"], start_new_session=True)
    c.procs = {"peer": sleeper, "failing": failing}
    (tmp_path / "peer.log").write_text("")
    (tmp_path / "failing.log").write_text("")
    t0 = time.monotonic()
    with pytest.raises(pytest.fail.Exception, match=r"exited \{'failing': 3\}"):
        c.wait(["peer", "failing"], deadline=t0 + 60)
    assert sleeper.returncode == -signal.SIGKILL and time.monotonic() - t0 < 30


def test_a_failing_process_stops_the_run(tmp_path, children):
    """A real 2-process launch in which process 1 fails after `jax.distributed.initialize()` (asks for more local
    devices than it has): it exits at once with its error, and the harness ends process 0 instead of waiting."""
    port = _free_port()
    launch = ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--out", str(tmp_path)]
    for i, devices in enumerate(["2", "3"]):
        children.start(f"proc{i}", 2, [*TINY, "--devices", devices, *launch, "--process-id", str(i)])
        children.send(f"proc{i}", close=True)
    t0 = time.monotonic()
    with pytest.raises(pytest.fail.Exception, match=r"exited \{'proc1': 2\}"):
        children.wait(["proc0", "proc1"], deadline=t0 + 300)
    assert "devices = 3 but only 2 local cpu device(s)" in children.log("proc1")
    assert children.procs["proc0"].returncode == -signal.SIGKILL


def test_launch_flags_are_checked(capsys):
    """Bad launch flags are refused before `jax.distributed.initialize()` would wait for peers."""
    assert train.launch_error("10.0.0.1:9876", 2, 1) is None and train.launch_error(None, None, None) is None
    for argv, why in [(["--coordinator", "h:1"], "go with --distributed"),
                      (["--distributed", "--coordinator", "10.0.0.1"], "HOST:PORT"),
                      (["--distributed", "--coordinator", "h:99999"], "HOST:PORT"),
                      (["--distributed", "--num-processes", "0"], "num-processes must be >= 1"),
                      (["--distributed", "--num-processes", "2", "--process-id", "2"], "process-id must be in")]:
        with pytest.raises(SystemExit) as e:
            train.main(["hover", "--preset", "tiny", *argv])
        err = capsys.readouterr().err
        assert e.value.code == 2 and why in err and "Traceback" not in err, (argv, err)


def test_importing_the_trainer_leaves_the_backend_to_jax_distributed():
    """`jax.distributed.initialize()` must precede any JAX computation: importing the trainer must not start one."""
    code = ("import reforma_jax.train; from jax._src import xla_bridge as xb; "
            "raise SystemExit(int(xb.backends_are_initialized()))")
    p = subprocess.run([sys.executable, "-c", code], env=_env(1), cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]


def _rows(run_dir: Path) -> list[dict]:
    return runlog.read_jsonl(run_dir / "metrics.jsonl")


def _assert_rows_close(a: list[dict], b: list[dict]) -> None:
    """Every metric of every iteration (PPO's losses, statistics and rewards), up to float summation order: measured
    at most 5e-6 apart over the 2-process run's 4 iterations, 5e-5 for the explained variance (-0.84), against 1e-2
    and more for a run whose envs or minibatches differ."""
    assert [r["iteration"] for r in a] == [r["iteration"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        keys = sorted(k for k, v in ra.items() if isinstance(v, float) and k != "wall_s")
        assert keys and keys == sorted(k for k, v in rb.items() if isinstance(v, float) and k != "wall_s")
        np.testing.assert_allclose([rb[k] for k in keys], [ra[k] for k in keys], rtol=2e-4, atol=1e-5,
                                   err_msg=f"iteration {ra['iteration']}: {keys}")


def _state(run_dir: Path, template, step: int):
    state, _, got = checkpoint.restore(run_dir / "checkpoints", template, step=step)
    assert got == step
    return state


def test_two_processes_equal_one_and_resume_in_one(tmp_path, children):
    deadline = time.monotonic() + DEADLINE_S
    ref, mp = tmp_path / "ref", tmp_path / "mp"
    # the reference: one process, 4 virtual devices, all 4 chunks; then (once the 2-process run is done) it resumes
    # that run, with the programs it compiled for the reference
    children.start("single", 4, [*TINY, "--devices", "4", "--out", str(ref)])
    port = _free_port()
    for i in range(2):  # 2 processes x 2 devices, the first 2 chunks
        children.start(f"proc{i}", 2, [*TINY, "--devices", "2", "--steps", "512", "--out", str(mp), "--distributed",
                                       "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                       "--process-id", str(i)])
        children.send(f"proc{i}", close=True)
    children.wait(["proc0", "proc1"], deadline)

    # one run, written once, by process 0
    log0, log1 = children.log("proc0"), children.log("proc1")
    assert "on 4 x cpu in 2 processes (seed shards x env shards 1 x 4)" in log0 and "normalized return" in log0
    assert "normalized return" not in log1 and "Traceback" not in log0 + log1
    wrote0 = json.loads((tmp_path / "proc0.audit.json").read_text())
    wrote1 = json.loads((tmp_path / "proc1.audit.json").read_text())
    for f in ("config.json", "versions.json", "metrics.jsonl", "evals.json", "learning_curve.png", "summary.json",
              "policy_seed0.msgpack"):
        assert any(w.startswith(f"mp/{f}") for w in wrote0), (f, wrote0)
    # process 1 writes nothing but its own shards' metadata (its array data goes through TensorStore): the checkpoint
    # metadata, config, manifest and commit markers come from process 0 alone
    assert wrote1 and not [w for w in wrote1 if not (w.startswith("mp/checkpoints/") and "process_1" in w)], wrote1
    assert [r["iteration"] for r in _rows(mp)] == [1, 2, 3, 4]  # no row twice
    assert checkpoint.latest_step(mp / "checkpoints") == 4 and not list((mp / "checkpoints").glob("*tmp*"))
    summary = json.loads((mp / "summary.json").read_text())
    assert summary["mesh"]["processes"] == 2 and summary["mesh"]["devices"] == 4
    assert summary["mesh"]["env_shards"] == 4 and summary["env_steps_per_seed"] == 512

    # ... which resumes in one process (4 devices) and runs to the end
    children.send("single", [*TINY[:1], "--resume", str(mp), "--steps", "1024", "--devices", "4", "--no-progress"],
                  close=True)
    children.wait(["single"], deadline)
    assert children.log("single").count("WORKER rc=0") == 2

    # the 2-process run equals the 1-process one: the metrics of its 4 iterations and its checkpoint after them
    cfg = build_config("tiny", {"method": "ppo"})
    assert json.loads((ref / "config.json").read_text()) == cfg.to_dict()
    assert json.loads((mp / "config.json").read_text()) == cfg.to_dict()  # the resume's --steps 1024
    _assert_rows_close(_rows(ref)[:4], _rows(mp)[:4])
    template = train.make_train(cfg).init_seeds(train.seed_keys_for(cfg))  # restored onto this process's device
    a, b = _state(ref, template, 4), _state(mp, template, 4)
    np.testing.assert_array_equal(b.key, a.key)
    np.testing.assert_array_equal(b.iteration, a.iteration)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a.learner)[0]]
    for path, x, y in zip(paths, jax.tree.leaves(a.learner), jax.tree.leaves(b.learner), strict=True):
        # measured at most 4e-5 apart (Adam turns float-order noise in near-zero gradients into steps of up to lr,
        # as in test_sharding.py); the env states, stepped with those actions, are not compared
        np.testing.assert_allclose(y, x, rtol=1e-5, atol=2e-4, err_msg=path)
    # the resumed run went on from that checkpoint to the end (from there on the two runs part like any two float
    # summation orders: PPO on 16 envs amplifies 1e-6 into 1e-2 within a few iterations)
    resumed = json.loads((mp / "summary.json").read_text())
    assert resumed["resumed_from_iteration"] == 4 and resumed["env_steps_per_seed"] == 1024
    assert "processes" not in resumed["mesh"] and np.isfinite(resumed["normalized_return_per_seed"]).all()
    assert [r["iteration"] for r in _rows(mp)] == list(range(1, 9)) and _state(mp, template, 8).iteration[0] == 8
