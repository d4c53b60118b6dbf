"""The tracked docs, notebooks and Python sources describe the software and its results, not how they were made:
no numbered work sessions and no logs of asking for machines (git keeps the history). Nothing is skipped, this
file included: the pattern below is written so that it does not match itself."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATTERNS = ["README.md", "BENCHMARKS.md", "docs/**", "experiments/**/*.md", "experiments/notebooks/*.ipynb",
            "*.py", "**/*.py"]
FORBIDDEN = re.compile(r"session [0-9]|device\s+request", re.IGNORECASE)


def _tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--", *PATTERNS], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError) as e:  # no git, or not a checkout: the check cannot run
        pytest.fail(f"git ls-files failed in {ROOT}: {e}")
    return sorted({ROOT / p for p in out.stdout.decode().split("\0") if p and (ROOT / p).is_file()})


def test_docs_are_found():
    files = {p.relative_to(ROOT).as_posix() for p in _tracked()}
    assert files, "git ls-files found none of the docs"
    for must in ("README.md", "BENCHMARKS.md", "docs/DECISIONS.md", "docs/SPEC.md", "experiments/results/README.md",
                 "experiments/notebooks/results.ipynb", "tests/test_docs.py"):
        assert must in files


def test_no_process_history_in_docs():
    hits = []
    for path in _tracked():
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if FORBIDDEN.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not hits, "process history in tracked docs:\n" + "\n".join(hits)


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_links_between_docs_resolve():
    """Every relative link of a tracked markdown file names a file that exists and, with #anchor, one of its
    headings."""
    bad = []
    for path in (p for p in _tracked() if p.suffix == ".md"):
        text = path.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                bad.append(f"{path.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md":
                heads = {_slug(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(encoding="utf-8"), re.M)}
                if anchor not in heads:
                    bad.append(f"{path.relative_to(ROOT)}: {target} (no such heading)")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_spec_sections_cited_exist():
    """Every `SPEC §n` the code and docs cite is a numbered section of docs/SPEC.md, the file they point to."""
    spec = (ROOT / "docs" / "SPEC.md").read_text(encoding="utf-8")
    sections = set(re.findall(r"^## ([0-9]+)\. ", spec, re.M))
    assert sections == {str(n) for n in range(1, len(sections) + 1)}, f"SPEC's sections are not 1…n: {sections}"
    bad = [f"docs/SPEC.md: §{n}" for n in re.findall(r"§([0-9]+)", spec) if n not in sections]  # its own references
    cited = 0
    for path in _tracked():
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            for group in re.findall(r"SPEC(?:'s)? (§[0-9]+(?:(?:,| and) §[0-9]+)*)", line):
                for number in re.findall(r"§([0-9]+)", group):
                    cited += 1
                    if number not in sections:
                        bad.append(f"{path.relative_to(ROOT)}:{n}: §{number}")
    assert cited > 50, f"only {cited} citations of SPEC found: the pattern no longer matches how they are written"
    assert not bad, "SPEC sections that do not exist:\n" + "\n".join(bad)
