"""Finished work kept in the repository (reforma_jax/archive.py): a tiny plan's runs and units exported into a
"repository" folder, compactly and idempotently; the same plan on a fresh DIR with `--kept` computes nothing, and
a changed setting, another simulator version or another store version does; a kept run is evaluated from its
exported policies alone; bad input is named in one line."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from reforma_jax import archive, evaluate, reproduce
from reforma_jax.policy import fingerprint, load_policy
from reforma_jax.rundir import RunDir
from reforma_jax.store import digest

ARGS = ["--preset", "tiny", "--only", "table2", "--tasks", "hover", "--controllers", "parity", "--methods", "ppo",
        "--no-progress"]


@pytest.fixture(scope="module")
def kept(tmp_path_factory):
    """(DIR, the repository's kept-results folder, the run's name): the tiny plan, trained and evaluated in DIR
    (in this process: the later commands reuse its compiled programs), then exported."""
    root = tmp_path_factory.mktemp("archive")
    out, repo = root / "paper", root / "repo" / "experiments" / "results"
    assert reproduce.main(["--out", str(out), *ARGS]) == 0
    assert archive.main(["export", str(out), str(repo)], log=lambda _: None) == 0
    (run,) = [p.name for p in (out / "runs").iterdir()]
    return out, repo, run


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {p.relative_to(folder).as_posix(): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _plan_rows(text: str) -> dict[str, tuple[int, int]]:
    """{stage: (units, to do)} of a printed plan."""
    return {m[1]: (int(m[2]), int(m[3])) for m in re.finditer(r"^\| (\w+) \| (\d+) \| (\d+) \|", text, re.M)}


def test_the_export_keeps_policies_and_units_compactly_and_once(kept):
    out, repo, run = kept
    files = sorted(p.name for p in (repo / "policies" / run).iterdir())
    assert files == ["config.json", "evals.json", "policy_seed0.msgpack", "policy_seed1.msgpack", "summary.json",
                     "versions.json"]  # no checkpoints, metrics or curves
    assert sorted(p.name for p in (repo / "units").iterdir()) == [f"{run}.jsonl"]
    held = archive.check(repo)
    assert held == {**held, "runs": 1, "current_runs": 1, "policies": 2, "units": 32}  # 13 conditions × 2, 6 curves
    assert held["policy_bytes"] < 12_000 and held["unit_bytes"] < 20_000  # tiny MLPs (16, 16); one line a unit
    # the units are the store's, each under the digest of its determinants
    assert set(archive.read_units(repo / "units" / f"{run}.jsonl")[1]) == {p.stem for p in (out / "store").rglob(
        "*.json")}
    # a unit is assigned to its run by the fingerprint read from the policy file, the one evaluation keys use
    for p in RunDir(repo / "policies" / run).policies():
        assert archive.policy_fingerprint(p) == fingerprint(load_policy(p)[0])

    before = _snapshot(repo)
    assert archive.main(["export", str(out), str(repo)], log=lambda _: None) == 0
    assert _snapshot(repo) == before  # the same work again: not a byte, not a file time changed
    assert not [p for p in repo.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]  # none left


def test_a_fresh_dir_finds_every_kept_run_and_unit(kept, tmp_path, capsys):
    out, repo, run = kept
    fresh = tmp_path / "fresh"
    capsys.readouterr()
    assert reproduce.main(["--out", str(fresh), "--kept", str(repo), *ARGS]) == 0
    text = capsys.readouterr().out
    assert f"kept results {repo}: 1 run(s) and 32 unit(s) copied" in text
    assert _plan_rows(text)["train"] == (1, 0) and _plan_rows(text)["evaluate"] == (1, 0)
    assert re.search(r": 0 unit\(s\) computed, 0 new result\(s\) kept, [1-9]\d* found in the store", text), text
    assert not (fresh / "runs" / run / "checkpoints").exists()  # the table was evaluated from the kept policies
    table = json.loads((fresh / "tables" / "table2_hover.json").read_text())
    first = json.loads((out / "tables" / "table2_hover.json").read_text())
    assert [r["conditions"]["none"]["per_seed"] for r in table["runs"]] == \
        [r["conditions"]["none"]["per_seed"] for r in first["runs"]]
    # the device time of both commands is kept: the first's (exported with its work) and this one's (exported now)
    first_time = archive.device_seconds(repo)
    assert first_time["commands"] == 1 and first_time["seconds"] > 0 and first_time["units_seconds_by_stage"]
    assert (fresh / "commands.jsonl").read_text().startswith((repo / "commands.jsonl").read_text())
    both = tmp_path / "repo_copy"
    shutil.copytree(repo, both)
    assert archive.main(["export", str(fresh), str(both)], log=lambda _: None) == 0
    again = archive.device_seconds(both)
    assert again["commands"] == 2 and again["seconds"] > first_time["seconds"]
    assert again["units_seconds_by_stage"] == first_time["units_seconds_by_stage"]  # nothing was computed again

    before = _snapshot(repo)
    assert archive.main(["export", str(fresh), str(repo)], log=lambda _: None) == 0
    after = _snapshot(repo)  # the kept work is unchanged; the record gains this command
    assert {k: v for k, v in after.items() if k != "commands.jsonl"} == \
        {k: v for k, v in before.items() if k != "commands.jsonl"}
    assert archive.device_seconds(repo)["commands"] == 2


def test_kept_results_survive_a_commit_and_a_fresh_clone(kept, tmp_path, capsys):
    """What the repository keeps is what git keeps: the kept folder committed under this project's .gitignore and
    cloned again holds every file byte for byte, and a reproduction continued from the clone computes nothing."""
    import subprocess

    _, repo, _ = kept
    src, clone = tmp_path / "src", tmp_path / "clone"
    shutil.copytree(repo.parent.parent, src)  # the repository: experiments/results/...
    shutil.copy(Path(__file__).resolve().parents[1] / ".gitignore", src / ".gitignore")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "init.defaultBranch=main"]
    for argv in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "kept results"]):
        subprocess.run([*git, *argv], cwd=src, check=True, capture_output=True)
    subprocess.run([*git, "clone", "-q", str(src), str(clone)], check=True, capture_output=True)
    kept_files = {k: v[0] for k, v in _snapshot(repo).items()}
    assert {k: v[0] for k, v in _snapshot(clone / "experiments" / "results").items()} == kept_files
    capsys.readouterr()
    assert reproduce.main(["--out", str(tmp_path / "fresh"), "--kept", str(clone / "experiments" / "results"),
                           *ARGS]) == 0
    assert re.search(r": 0 unit\(s\) computed, 0 new result\(s\) kept", capsys.readouterr().out)


def test_the_physics_check_flies_the_kept_policies_under_mjx(kept, tmp_path, capsys):
    """--only physics from kept results plans training and the stage alone: the run is not trained again; its own
    (rigid) units are the evaluate stage's, found; the mjx units are new, on the same episodes; the table pairs them
    seed by seed, the random row the three random conditions' mean; experiments/physics_check.py reads the same rows
    from the same store; a second command computes nothing."""
    import sys

    out, repo, run = kept
    args = [*ARGS[:ARGS.index("--only")], "--only", "physics", *ARGS[ARGS.index("--only") + 2:]]
    assert reproduce._stages("physics") == (("train", "physics", "report"), None)
    fresh = tmp_path / "fresh"
    capsys.readouterr()
    assert reproduce.main(["--out", str(fresh), "--kept", str(repo), *args]) == 0
    text = capsys.readouterr().out
    assert _plan_rows(text)["train"] == (1, 0) and _plan_rows(text)["physics"] == (2, 2), text  # the unit, the table
    # 4 conditions × 2 seeds under mjx; the rigid ones were kept
    assert re.search(r": 1 unit\(s\) computed, 8 new result\(s\) kept, [1-9]\d* found in the store", text), text
    res = json.loads((fresh / "tables" / "physics_check.json").read_text())
    assert (res["own_physics"], res["other_physics"], res["task"]) == ("rigid", "mjx", "hover")
    assert [r["condition"] for r in res["rows"]] == [*reproduce.PHYSICS_CHECK, "random"]
    (table,) = json.loads((out / "tables" / "table2_hover.json").read_text())["runs"]
    for r in res["rows"]:
        src = table["categories"] if r["condition"] == "random" else table["conditions"]
        assert r["own_per_seed"] == pytest.approx(src[r["condition"]]["per_seed"], abs=1e-12), r["condition"]
        assert r["other_per_seed"] != r["own_per_seed"]  # another program: float32 differs in the last digits
        assert r["diff"] == pytest.approx(np.mean(np.subtract(r["other_per_seed"], r["own_per_seed"])))
    mjx_random = np.mean([r["other_per_seed"] for r in res["rows"][1:4]], axis=0)
    assert res["rows"][-1]["other_per_seed"] == pytest.approx(mjx_random)
    assert all(abs(r["diff"]) < 5e-3 for r in res["rows"])  # the closed form is mjx.step to float32's reach
    assert "| ppo | random | 2 |" in (fresh / "tables" / "physics_check.md").read_text()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import physics_check

    sys.path.pop(0)
    preset = reproduce.PRESETS["tiny"]
    assert physics_check.main([str(repo / "policies" / run), "--episodes", str(preset.episodes), "--seed",
                               str(preset.eval_seed), "--store", str(fresh / "store"),
                               "--out", str(tmp_path / "script")]) == 0
    (script,) = json.loads((tmp_path / "script.json").read_text())["runs"]
    assert [(r["condition"], r["own_per_seed"], r["other_per_seed"]) for r in script["rows"]] == \
        [(r["condition"], r["own_per_seed"], r["other_per_seed"]) for r in res["rows"]]

    assert reproduce.main(["--out", str(fresh), "--kept", str(repo), *args]) == 0
    assert re.search(r": 0 unit\(s\) computed, 0 new result\(s\) kept", capsys.readouterr().out)


def test_what_is_not_current_computes_again(kept, tmp_path, capsys):
    """Kept results are found by the digests of their determinants: a changed setting, a run of another simulator
    version and units of another store version are not used."""
    _, repo, run = kept

    def plan(repo_dir: Path, *extra: str) -> tuple[str, dict[str, tuple[int, int]]]:
        capsys.readouterr()
        fresh = tmp_path / f"dry{len(list(tmp_path.iterdir()))}"
        assert reproduce.main(["--out", str(fresh), "--kept", str(repo_dir), "--dry-run", *ARGS, *extra]) == 0
        text = capsys.readouterr().out
        return text, _plan_rows(text)

    rows = plan(repo)[1]
    assert rows["train"] == (1, 0) and rows["evaluate"] == (1, 0)
    rows = plan(repo, "--seeds", "1")[1]  # another config: another run, its units those of other policies
    assert rows["train"] == (1, 1) and rows["evaluate"] == (1, 1)

    other = tmp_path / "other"
    shutil.copytree(repo, other)
    units = other / "units" / f"{run}.jsonl"
    lines = units.read_text().splitlines()
    head = json.loads(lines[0])
    units.write_text("\n".join([json.dumps({**head, "store_version": head["store_version"] + 1}), *lines[1:]]) + "\n")
    text, rows = plan(other)
    assert "1 run(s) and 0 unit(s) copied" in text and "32 unit(s)" in text
    assert rows["train"] == (1, 0) and rows["evaluate"] == (1, 1)  # the run is found, its units are not

    # the same run as an older simulator version made it: its name is its config's digest, and it is not used
    cfg = json.loads((other / "policies" / run / "config.json").read_text())
    cfg["sim_version"] -= 1
    label = run.rsplit("-", 1)[0]
    old = other / "policies" / f"{label}-{digest(cfg)[:10]}"
    (other / "policies" / run).rename(old)
    (old / "config.json").write_text(json.dumps(cfg))
    text, rows = plan(other)
    assert "0 run(s) and 0 unit(s) copied" in text and "1 run(s), 32 unit(s)" in text
    assert rows["train"] == (1, 1)


def test_a_kept_run_is_evaluated_from_its_policies(kept, tmp_path):
    """What a user of a fresh clone runs on a CPU: `python -m reforma_jax.evaluate` on a kept run, its units found
    in a store seeded from the kept results (nothing computed)."""
    out, repo, run = kept
    got = archive.seed(repo, tmp_path)
    assert got == {"runs": 1, "units": 32, "stale_runs": 0, "stale_units": 0}
    store = tmp_path / "store"
    before = _snapshot(store)
    res = tmp_path / "eval.json"
    assert evaluate.main([str(repo / "policies" / run), "--preset", "tiny", "--store", str(store),
                          "--json", str(res)]) == 0
    assert _snapshot(store) == before
    first = json.loads((out / "tables" / "table2_hover.json").read_text())["runs"][0]["conditions"]
    assert json.loads(res.read_text())["runs"][0]["conditions"]["learned1x"]["per_seed"] == \
        first["learned1x"]["per_seed"]


def test_a_run_copied_without_checkpoints_trains_what_needs_them(kept, tmp_path):
    """A kept run holds no checkpoints: a run whose phase-1 twin is such a copy trains its own phase 1, and a run
    whose checkpoints a later unit reads (Fig. 4's μ) trains again."""
    _, repo, run = kept
    archive.seed(repo, tmp_path)
    ctx = reproduce.Context(out=tmp_path, preset=reproduce.PRESETS["tiny"], controllers=("parity",),
                            tasks=("hover",), store=reproduce.Store(None), methods=("ppo",), backend="cpu")
    d = tmp_path / "runs" / run
    assert reproduce._kept_only(d)
    cfg = RunDir(d).read_config()
    assert reproduce.train_unit(ctx, cfg).done()
    assert not reproduce.train_unit(ctx, cfg, needs_checkpoints=lambda: True).done()
    twin_cfg = reproduce.train_config(ctx.preset, "hover", "reforma-n", "parity")
    shared = reproduce._train_estimate(ctx, twin_cfg, shared=True)[0]
    own = reproduce._train_estimate(ctx, twin_cfg, shared=False)[0]
    assert reproduce.train_unit(ctx, twin_cfg, twin=d).estimate == own != shared


@pytest.mark.parametrize("case", ["no dir", "not a reproduce dir", "no kept folder", "foreign units file",
                                  "cut line", "damaged policy", "renamed run", "another training"])
def test_bad_input_is_named_in_one_line(kept, tmp_path, capsys, case):
    out, repo, run = kept
    other = tmp_path / "results"
    shutil.copytree(repo, other)
    units = other / "units" / f"{run}.jsonl"
    if case == "no dir":
        argv, named = ["export", str(tmp_path / "nothing"), str(other)], f"{tmp_path / 'nothing'}: no such folder"
    elif case == "not a reproduce dir":
        argv, named = ["export", str(other), str(tmp_path / "x")], "is not a reproduce --out folder"
    elif case == "no kept folder":
        capsys.readouterr()
        assert reproduce.main(["--out", str(tmp_path / "d"), "--kept", str(tmp_path / "none"), *ARGS]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"error: --kept: {tmp_path / 'none'}: no such folder (the kept results)"
        return
    elif case == "foreign units file":
        (other / "units" / "notes.jsonl").write_text('{"hello": 1}\n')
        argv, named = ["check", str(other)], f"{other / 'units' / 'notes.jsonl'} is not a units file"
    elif case == "cut line":
        units.write_text(units.read_text()[:-40])
        argv, named = ["check", str(other)], f"{units}:33:"
    elif case == "damaged policy":
        p = other / "policies" / run / "policy_seed1.msgpack"
        p.write_bytes(p.read_bytes()[:-100] + bytes(100))
        argv, named = ["check", str(other)], f"{p} is not a valid exported policy"
    elif case == "renamed run":
        (other / "policies" / run).rename(other / "policies" / (run[:-1] + ("1" if run.endswith("0") else "0")))
        argv, named = ["check", str(other)], "its name does not end in the digest of its config.json"
    else:  # the kept run's policies differ from DIR's (each is valid: the two seeds swapped): nothing is written
        a, b = (other / "policies" / run / f"policy_seed{i}.msgpack" for i in (0, 1))
        data = a.read_bytes()
        a.write_bytes(b.read_bytes())
        b.write_bytes(data)
        shutil.rmtree(other / "units")
        argv, named = ["export", str(out), str(other)], f"{other / 'policies' / run} is another training of {run}"
    capsys.readouterr()
    assert archive.main(argv, log=lambda _: None) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and named in err, err
    if case == "another training":
        assert not (other / "units").exists()


def test_every_option_has_help(capsys):
    with pytest.raises(SystemExit):
        archive.main(["--help"])
    text = capsys.readouterr().out
    assert re.search(r"^    export +add DIR's", text, re.M) and re.search(r"^    check +read every", text, re.M), text
    for command, names in (("export", ("DIR", "FOLDER")), ("check", ("FOLDER",))):
        with pytest.raises(SystemExit) as e:
            archive.main([command, "--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        for name in names:
            assert re.search(rf"^  {name} +\S", text, re.M), text
