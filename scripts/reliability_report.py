#!/usr/bin/env python3
"""Updates docs/reliability.md from the figures the reliability tests wrote.

The tests never touch the committed doc: each writes what it measured to
`.cache/artifacts/reliability/<section>.json` (ignored by git):

* `server.json`: env-server/tests (`.venv/bin/python -m pytest env-server/tests`);
* `agent.json`: tests/test_failover.py (`.venv/bin/python -m pytest tests/test_failover.py`);
* `compose.json`: tests/test_compose.py (`.venv/bin/python -m pytest tests/test_compose.py`, and
  `bash scripts/compose_cold.sh` for its cold-start row).

Run this script when you mean to refresh the doc from those figures:

    .venv/bin/python scripts/reliability_report.py            # both sections that exist
    .venv/bin/python scripts/reliability_report.py --check    # exit 1 if the doc would change

A section is replaced only from a run in which all of its expected rows passed (a `-k` subset
leaves the doc as it is) unless --partial is given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / ".cache" / "artifacts" / "reliability"
DOC = ROOT / "docs" / "reliability.md"


def render(section: str, data: dict) -> str:
    rows = data["rows"]
    lines = [f"## {data['title']}", ""]
    if data.get("intro"):
        lines += [data["intro"], ""]
    lines += [f"Figures from runs of `{data['command']}` on {data.get('when', '?')} "
              f"({data.get('machine', '?')}).", "",
              "| fault or bad input | how many | what happened |", "|---|---:|---|"]
    lines += [f"| {r['fault']} | {r['count']} | {r['outcome']} |" for r in rows]
    begin, end = f"<!-- BEGIN {section} -->", f"<!-- END {section} -->"
    return begin + "\n" + "\n".join(lines) + "\n" + end


def splice(text: str, section: str, block: str) -> str:
    begin, end = f"<!-- BEGIN {section} -->", f"<!-- END {section} -->"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        return head + block + tail
    return text.rstrip() + "\n\n" + block + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--artifacts", type=Path, default=ARTIFACTS)
    p.add_argument("--doc", type=Path, default=DOC)
    p.add_argument("--partial", action="store_true",
                   help="also write a section whose run did not pass all its expected rows")
    p.add_argument("--check", action="store_true",
                   help="change nothing; exit 1 if the doc differs from the artifacts")
    args = p.parse_args(argv)
    text = args.doc.read_text() if args.doc.is_file() else "# Reliability\n"
    new = text
    for section in ("server", "agent", "compose"):
        path = args.artifacts / f"{section}.json"
        if not path.is_file():
            print(f"{section}: no figures at {path} (run its tests first); section kept")
            continue
        data = json.loads(path.read_text())
        missing = [k for k in data.get("expected", []) if k not in {r["key"] for r in data["rows"]}]
        if missing and not args.partial:
            print(f"{section}: the last run lacks rows {missing} (a subset or a failure); "
                  "section kept (--partial writes it anyway)")
            continue
        new = splice(new, section, render(section, data))
        print(f"{section}: {len(data['rows'])} rows from {path}")
    if args.check:
        return 0 if new == text else 1
    if new != text:
        args.doc.write_text(new)
        print(f"wrote {args.doc}")
    else:
        print(f"{args.doc} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
