"""The statistics of SPEC §8 for a Tables II–III result JSON: the three questions read by fixed rules, the primary
family (REFORMA vs each baseline on the learned category, Holm-corrected), the same family on the undisturbed return
and on the drop, the paired REFORMA vs REFORMA-n test and the per-α drops, from the JSON's per-seed values.

`reproduce` writes these into every table it makes (`reforma_jax.paper.write_table`); this applies them to a table
made before that, whose markdown has only the uncorrected pairwise tests. It writes `<name>_statistics.md` beside
each JSON and prints it.

    python experiments/table_statistics.py experiments/results/tables/table2_hover.json [more JSON ...]

A file that cannot be read as a table is reported and skipped; the exit status is then 2.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from reforma_jax import paper


def statistics_file(path: Path) -> Path:
    res = json.loads(path.read_text())
    if not isinstance(res, dict) or "runs" not in res or "learned_alphas" not in res:
        raise ValueError(f"{path}: not a Tables II–III result (no 'runs' and 'learned_alphas')")
    methods = [r["method"] for r in res["runs"]]
    absent = [m for m in paper.PRIMARY_OTHERS if m not in methods]
    text = (f"# {path.stem}: statistics\n\n`python experiments/table_statistics.py {path.as_posix()}` on "
            f"{datetime.date.today().isoformat()}, from the per-seed values of `{path.name}` (methods: "
            f"{', '.join(methods)}"
            + (f"; not in this table: {', '.join(absent)}, so its comparisons and question are left out" if absent
               else "") + "). The primary family below is SPEC §8's, applied after this table's uncorrected "
            "pairwise tests (in its `.md`) had been read: declared before reading for the tables made since, not "
            "for this one.\n\n" + paper.statistics_md(paper.statistics(res)))
    out = path.with_name(f"{path.stem}_statistics.md")
    out.write_text(text)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tables", type=Path, nargs="+", help="Tables II–III result JSON files")
    args = ap.parse_args(argv)
    failed = 0
    for path in args.tables:
        try:
            out = statistics_file(path)
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"error: {path}: {type(e).__name__}: {e}", file=sys.stderr)
            failed += 1
            continue
        print(out.read_text())
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
