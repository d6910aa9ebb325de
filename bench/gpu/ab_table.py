#!/usr/bin/env python3
"""The interleaved A/B of run_all.sh's ``ab`` stage as one markdown table.

    python3 bench/gpu/ab_table.py DIR RUN [RUN ...]

Reads ``DIR/ab_<run>_<round>.json`` (``reflex bench`` reports, one process per run and round)
and prints, per run, the Reflex row's loop (``act_stages_ms.denoise``, the mean over the measured
chunks), act p50 and chunk p50 of every round, their means, the loop's and the chunk's ratio to
the first RUN's means (above 1: slower than the first), the mean ``prepare`` stage, and the
distinct ``last_actions_fnv`` digests of the rounds (one digest for runs that must give the same
bits, with one seed). Rounds interleave the runs,
so the card's drift falls on all of them alike; only runs of the same call compare.
"""

import glob
import json
import os
import re
import sys

from table import num


def reflex_row(path):
    """(loop ms, act p50 ms, chunk p50 ms, prepare ms, last actions' digest) of the report's
    Reflex row, or None."""
    try:
        with open(path) as f:
            rep = json.load(f)
    except (OSError, ValueError):
        return None
    for r in rep.get("inference") or []:
        if r.get("strategy") != "Reflex":
            continue
        st = r.get("act_stages_ms") or {}
        act, chunk = r.get("act_ms") or {}, r.get("chunk_ms") or {}
        return (
            num(st.get("denoise")),
            num(act.get("p50")),
            num(chunk.get("p50")),
            num(st.get("prepare")),
            r.get("last_actions_fnv"),
        )
    return None


def rounds(d, run):
    """[(round, (loop, act, chunk, prepare, digest))] in round order."""
    out = []
    for p in glob.glob(os.path.join(d, f"ab_{run}_*.json")):
        m = re.fullmatch(rf"ab_{re.escape(run)}_(\d+)\.json", os.path.basename(p))
        row = reflex_row(p) if m else None
        if row:
            out.append((int(m.group(1)), row))
    return sorted(out)


def mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def fmt(x, spec=".3f"):
    return "–" if x is None else format(x, spec)


def table(d, runs):
    lines = [
        "| run | rounds | loop ms per round | loop mean | act p50 mean | chunk p50 mean | loop ÷ first | chunk ÷ first | prepare mean | last actions (FNV) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    base = None
    for run in runs:
        rs = rounds(d, run)
        loop = mean([r[1][0] for r in rs])
        act = mean([r[1][1] for r in rs])
        chunk = mean([r[1][2] for r in rs])
        prepare = mean([r[1][3] for r in rs])
        digests = " / ".join(dict.fromkeys(r[1][4] for r in rs if r[1][4])) or "–"
        if base is None:
            base = (loop, chunk)
        ratio = [None if b in (None, 0) or x is None else x / b for x, b in zip((loop, chunk), base)]
        per = " / ".join(fmt(r[1][0]) for r in rs) or "not run"
        lines.append(
            f"| {run} | {len(rs)} | {per} | {fmt(loop)} | {fmt(act, '.2f')} | {fmt(chunk, '.2f')} "
            f"| {fmt(ratio[0])} | {fmt(ratio[1])} | {fmt(prepare, '.2f')} | {digests} |"
        )
    return "\n".join(lines)


def main(argv):
    if len(argv) < 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    d, runs = argv[1], list(dict.fromkeys(argv[2:]))
    print(table(d, runs))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
