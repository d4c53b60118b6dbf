"""The statistics of SPEC §8 for a Tables II–III result JSON: the three questions read by fixed rules, the primary
family (REFORMA vs each of PPO, RARL, ROLAH and ROLAH-DR on the learned category, Holm-corrected over the four), the
same family on the undisturbed return and on the drop, the paired REFORMA vs REFORMA-n test and the per-α drops, from
the JSON's per-seed values. A table without every member of the family gets no primary test (it names the missing
ones, here and on stderr), never a Holm correction over the members present; its other tests are written.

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


def statistics_file(path: Path) -> tuple[Path, list[str]]:
    """Write `<name>_statistics.md` beside the JSON at `path`: (its path, the primary family's missing members)."""
    res = json.loads(path.read_text())
    if not isinstance(res, dict) or "runs" not in res or "learned_alphas" not in res:
        raise ValueError(f"{path}: not a Tables II–III result (no 'runs' and 'learned_alphas')")
    methods = [r["method"] for r in res["runs"]]
    st = paper.statistics(res)
    absent = st["family_missing"].get("primary", [])
    # a table without the whole declared family gets no primary test: never a Holm correction over fewer members
    family = (f" Not in this table: {', '.join(absent)}, so SPEC §8's primary family (and the same family on the "
              "undisturbed return and on the drop) is not tested, and the questions it answers are not read: Holm "
              "runs over the declared family only." if absent else
              " The primary family below is SPEC §8's, applied after this table's uncorrected pairwise tests (in its "
              "`.md`) had been read: declared before reading for the tables made since, not for this one.")
    text = (f"# {path.stem}: statistics\n\n`python experiments/table_statistics.py {path.as_posix()}` on "
            f"{datetime.date.today().isoformat()}, from the per-seed values of `{path.name}` (methods: "
            f"{', '.join(methods)}; every std across seeds is the sample std, ddof = 1).{family}\n\n"
            + paper.statistics_md(st))
    out = path.with_name(f"{path.stem}_statistics.md")
    out.write_text(text)
    return out, absent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tables", type=Path, nargs="+", help="Tables II–III result JSON files")
    args = ap.parse_args(argv)
    failed = 0
    for path in args.tables:
        try:
            out, absent = statistics_file(path)
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"error: {path}: {type(e).__name__}: {e}", file=sys.stderr)
            failed += 1
            continue
        if absent:
            print(f"note: {path}: the primary family is not tested (no {', '.join(absent)})", file=sys.stderr)
        print(out.read_text())
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
