"""Print a crossing's braking-study summary and where its report is.

Usage::

    python -m lib.report_summary <crossing>

Reads ``data/processed/<crossing>/summary.json`` (stage 80) and prints, per quantity, n, mean,
sd, the central interval, empirical quantiles, bootstrap CI, tolerance interval and the
Shapiro-Wilk result, then the threshold shares and the path of ``report.html``. Exit status 1
with a message naming the missing file when the summary does not exist.
"""
from __future__ import annotations

import argparse
import json
import sys

from . import paths
from . import report as R
from . import stats as S


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lib.report_summary", description=__doc__.split("\n")[0])
    ap.add_argument("crossing", help="crossing name (data/processed/<crossing>/summary.json)")
    args = ap.parse_args(argv)
    f = paths.processed_file(args.crossing, "summary.json")
    if not f.is_file():
        raw = paths.raw_dir(args.crossing)
        hint = "" if raw.is_dir() else f" (and there is no raw data in {raw})"
        print(f"{f}: summary not found; run the pipeline for crossing {args.crossing!r} first"
              f"{hint}", file=sys.stderr)
        return 1
    with open(f, encoding="utf-8") as fh:
        summary = json.load(fh)
    import pandas as pd

    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(f"Braking study {args.crossing}: {summary.get('n_events')} events "
              "(decelerations in m/s^2, positive)")
        print(S.summary_frame(summary).to_string(index=False))
        for q, d in summary["quantities"].items():
            nm = d.get("normality", {})
            print(f"\n{q}: {nm.get('verdict', '')}")
            th = S.thresholds_frame(d.get("thresholds", []), q)
            if len(th):
                print(R.readable(th[["threshold", "m/s^2", "share above [%]",
                                     "share inside [%]", "t test p (mean = thr)"]], 1)
                      .to_string(index=False))
    rep = paths.processed_file(args.crossing, "report.html")
    print(f"\nreport: {rep}" + ("" if rep.is_file() else "  (not rendered yet)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
