"""experiments/gpu_tables.sh's pack: what a device call brings back (no GPU needed: the chains are a no-op step)."""
import os
import re
import subprocess
import tarfile
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "gpu_tables.sh"
PACK_MIB = int(re.search(r"^pack_mib=(\d+)", SCRIPT.read_text(), re.M).group(1))  # the split size the script uses


def _call(tmp: Path, seed: Path, out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "WORK": str(tmp / "work"), "SEED_RUNS": str(seed), "PACK_EVERY_S": "1000",
           "JOBS": "noop:hover:ppo"}  # an unknown stage: the chain stops at once, then the final pack runs
    return subprocess.run(["bash", str(SCRIPT), str(out)], env=env, capture_output=True, text=True, timeout=60)


def _runs(tgz: Path) -> set[str]:
    with tarfile.open(tgz) as t:
        return {Path(n).parts[1] for n in t.getnames() if n.startswith("runs/") and len(Path(n).parts) > 1}


def test_pack_holds_only_changed_runs_and_splits_a_large_one(tmp_path):
    seed = tmp_path / "seed"
    (seed / "old").mkdir(parents=True)
    (seed / "old" / "summary.json").write_text("{}")
    out = tmp_path / "out"
    r = _call(tmp_path, seed, out)
    assert "unknown stage noop" in (tmp_path / "work" / "logs" / "noop_hover_ppo.log").read_text(), r.stdout
    assert (out / "tables.tgz").is_file() and _runs(out / "tables.tgz") == set()  # the seeded run stays behind
    # a run written on the machine after the seeding comes back; over PACK_MIB the pack comes in parts
    new = tmp_path / "work" / "runs" / "new"
    new.mkdir()
    (new / "big.bin").write_bytes(os.urandom((PACK_MIB + 2) * 1024 * 1024))
    r = _call(tmp_path, seed, out)
    parts = sorted(out.glob("tables.tgz.part*"))
    assert len(parts) == 2 and not (out / "tables.tgz").exists(), r.stdout
    assert all(p.stat().st_size <= PACK_MIB * 1024 * 1024 for p in parts) and f"over {PACK_MIB} MiB" in r.stdout
    joined = tmp_path / "joined.tgz"
    joined.write_bytes(b"".join(p.read_bytes() for p in parts))
    assert _runs(joined) == {"new"}
    # once the pack fits again it is one file, and the stale parts are gone
    (new / "big.bin").unlink()
    (new / "summary.json").write_text("{}")
    _call(tmp_path, seed, out)
    assert (out / "tables.tgz").is_file() and not list(out.glob("tables.tgz.part*"))
    assert _runs(out / "tables.tgz") == {"new"}
