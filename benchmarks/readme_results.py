"""README's results table, generated from ``benchmarks/results/table1.json`` and ``table2.json``.

One row per (table, task, protocol, CaDM row or oracle): the baseline's and our row's mean over seeds and the paired
difference per regime (mean over seeds of ours - baseline on the same seed, with its 90 % Student-t interval;
**real** when the interval excludes 0), at the tables' first selection (the best iteration, the paper's). The
README holds a copy between two markers; ``--write`` replaces it, and ``tests/test_readme.py`` checks that the copy
is what this script makes, so a new table section shows in README as soon as its tables are regenerated::

    python benchmarks/readme_results.py            # print the table
    python benchmarks/readme_results.py --write    # and put it into README.md
"""

from __future__ import annotations

import argparse
import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TABLES = {"1": os.path.join(HERE, "results", "table1.json"), "2": os.path.join(HERE, "results", "table2.json")}
README = os.path.join(ROOT, "README.md")
START, END = "<!-- results table: made by benchmarks/readme_results.py -->", "<!-- end of results table -->"
REGIMES = ("train", "moderate", "extreme")


def _cell(ours: dict | None, baseline: dict | None, diff: dict | None) -> str:
    if not ours or not baseline or not diff:
        return "-"
    real = " **real**" if diff["low"] > 0 or diff["high"] < 0 else ""
    return (f"{baseline['mean']:.0f} -> {ours['mean']:.0f}: {diff['mean']:+.0f} "
            f"[{diff['low']:+.0f}, {diff['high']:+.0f}]{real}")


def _seeds(cells: dict, *labels: str) -> int:
    return min(cells[label][regime]["n"] for label in labels for regime in cells[label])


def rows(table_id: str, result: dict) -> list[str]:
    """The markdown rows of one table's results (every protocol, task and paired difference)."""
    out = []
    for protocol, group in sorted(result["tables"].items()):
        name = protocol.split(" (paper:")[0] if table_id == "2" else protocol
        for task, pairs in sorted(group["differences"].items()):
            cells = group["cells"][task]
            for pair, per_regime in pairs.items():
                ours, baseline = pair.split(" - ")
                regimes = "| ".join(_cell(cells[ours].get(r), cells[baseline].get(r), per_regime.get(r)) + " "
                                    for r in REGIMES)
                out.append(f"| {table_id} | {task} | `{name}` | {_seeds(cells, ours, baseline)} | {ours} vs "
                           f"{baseline} | {regimes}|")
    return out


def make_table(paths: dict | None = None) -> str:
    """The README table (markdown, without the markers)."""
    lines = ["| table | task | protocol | seeds | paired rows | " + " | ".join(REGIMES) + " |",
             "|---|---|---|---|---|" + "---|" * len(REGIMES)]
    for table_id, path in (paths or TABLES).items():
        with open(path) as f:
            lines += rows(table_id, json.load(f))
    return "\n".join(lines)


def readme_copy(text: str) -> str | None:
    """The table between the markers of ``text`` (``None`` without them)."""
    if START not in text or END not in text:
        return None
    return text.split(START, 1)[1].split(END, 1)[0].strip("\n")


def write_readme(table: str, path: str = README) -> None:
    with open(path) as f:
        text = f.read()
    if readme_copy(text) is None:
        raise SystemExit(f"{path} has no results markers ({START!r} ... {END!r})")
    head, rest = text.split(START, 1)
    tail = rest.split(END, 1)[1]
    with open(path, "w") as f:
        f.write(f"{head}{START}\n{table}\n{END}{tail}")


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help="replace README.md's copy")
    args = parser.parse_args(argv)
    table = make_table()
    if args.write:
        write_readme(table)
    print(table)
    return table


if __name__ == "__main__":
    main()
