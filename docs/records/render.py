"""The measurement records of this folder, one JSON file each (what, data, result, time, machine,
date, command), rendered into the tables of the README, the docs and the model cards, and
checked against every text that cites them.

    python docs/records/render.py           # rewrite the tables from the records
    python docs/records/render.py --check   # exit 1 where a table or a cited figure disagrees

A table is the text between ``<!-- records table: NAME NAME ... -->`` and ``<!-- end records
table -->``, one row per named record. A record's ``cited_in`` maps a file (from the repository
root) to the figures (strings) it must contain, so a figure restated in prose or a config's
docstring cannot drift from its record unseen.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re

RECORDS = pathlib.Path(__file__).resolve().parent
ROOT = RECORDS.parents[1]
COLUMNS = ("what", "data", "result", "time", "machine, date")
_TABLE = re.compile(r"(<!-- records table: ([\w\s]+?) -->\n)(.*?)(<!-- end records table -->)", re.S)


def load_records(folder=RECORDS) -> dict[str, dict]:
    """Every record of ``folder`` by its file name (without ``.json``)."""
    records = {}
    for path in sorted(pathlib.Path(folder).glob("*.json")):
        record = json.loads(path.read_text())
        missing = [k for k in ("what", "data", "result", "time", "machine", "date", "command") if k not in record]
        if missing:
            raise ValueError(f"{path}: a record needs the fields {missing}")
        records[path.stem] = record
    return records


def table(names, records) -> str:
    """The Markdown table of the named records."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for name in names:
        if name not in records:
            raise ValueError(f"no record {name!r} in {RECORDS}")
        r = records[name]
        lines.append(f"| {r['what']} | {r['data']} | {r['result']} | {r['time']} | {r['machine']}, {r['date']} |")
    return "\n".join(lines) + "\n"


def rendered(text: str, records) -> str:
    """``text`` with each records table rebuilt from ``records``."""
    return _TABLE.sub(lambda m: m.group(1) + table(m.group(2).split(), records) + m.group(4), text)


def texts(root=ROOT) -> list[pathlib.Path]:
    """The files whose tables may come from records."""
    root = pathlib.Path(root)
    return [root / "README.md", *sorted((root / "docs").rglob("*.md")), *sorted((root / "models").glob("*/*.md"))]


def disagreements(records, root=ROOT) -> list[str]:
    """What differs: a table that is not its records' rendering, a cited figure missing from its file."""
    root, found = pathlib.Path(root), []
    for path in texts(root):
        text = path.read_text()
        if rendered(text, records) != text:
            found.append(f"{path.relative_to(root)}: a records table differs from its records")
    for name, record in records.items():
        for relative, figures in record.get("cited_in", {}).items():
            path = root / relative
            text = path.read_text() if path.is_file() else ""
            missing = [f for f in figures if f not in text]
            if missing:
                found.append(f"{relative}: cites record {name} but lacks {missing}")
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="only report disagreements (exit code 1 if any)")
    args = parser.parse_args(argv)
    records = load_records()
    if not args.check:
        for path in texts():
            text = path.read_text()
            if rendered(text, records) != text:
                path.write_text(rendered(text, records))
                print(f"rewrote {path.relative_to(ROOT)}")
    found = disagreements(records)
    for line in found:
        print(line)
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
