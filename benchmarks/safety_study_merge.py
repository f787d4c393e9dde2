"""Merge the ``scenarios.json`` of a scenario study run in chunks (``cfw safety scenarios --set first_run=…``).

Usage::

    python benchmarks/safety_study_merge.py out/c0/scenarios.json out/c1/scenarios.json … --out merged/

writes ``merged/scenarios.json``, ``scenarios.txt`` and ``scenarios.png`` as one ``cfw safety scenarios`` would.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("parts", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    from safety_gpu import summarize_study
    from train._cmd_safety import plot_study, summary_text

    parts = [json.loads(f.read_text()) for f in a.parts]
    records = [r for part in parts for r in part["records"]]
    keys = {(r["run"], r["variant"]) for r in records}
    if len(keys) != len(records):
        raise SystemExit("the chunks overlap (a run appears twice): check their first_run / runs")
    sd_cm = 100 * parts[0]["config"]["separation_m"]
    merged = {"records": records, "summary": summarize_study(records, sd_cm), "config": parts[0]["config"],
              "chunks": [str(f) for f in a.parts]}  # fmt: skip
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "scenarios.json").write_text(json.dumps(merged) + "\n")
    text = summary_text(merged["summary"])
    (a.out / "scenarios.txt").write_text(text + "\n")
    plot_study(merged, sd_cm, a.out / "scenarios.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
