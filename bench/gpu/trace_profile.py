#!/usr/bin/env python3
"""Where one profiled Reflex chunk's time goes, from ktrace.c's timeline.

run_all.sh's `trace` stage runs `reflex bench --profile-chunk` with bench/gpu/ktrace.so injected
(CUDA_INJECTION64_PATH): every kernel, memcpy and memset with its GPU start and end, and the
profiler range around the extra chunk (observe + act + the actions' read-back). Unlike ncu,
kernels run as they normally do (graph replays included), so the GPU's idle time inside the
range is measured, not inferred: the launch gaps and host work the GPU waits on.

    python3 bench/gpu/trace_profile.py TRACE.csv > trace.md

Split: act starts at the first merge-gather kernel; the loop is the kernels of graph replays
(graph id != 0) in act. Categories as in kernel_profile.py.
"""
import csv
import sys
from collections import defaultdict

from kernel_profile import category


def read(path):
    ranges, events, names = [], [], {}
    with open(path, newline="") as f:
        for row in csv.reader(f):
            if not row:
                continue
            tag = row[0]
            if tag == "R":
                ranges.append((int(row[1]), int(row[2])))
            elif tag == "K":
                # start, end, kind, name id, graph id, grid, block
                events.append((int(row[1]), int(row[2]), "K", int(row[5]), int(row[4]), row[6], row[7]))
            elif tag in ("C", "S"):
                label = f"memcpy kind {row[5]}" if tag == "C" else "memset"
                events.append((int(row[1]), int(row[2]), tag, label, 0, row[4], ""))
            elif tag == "N":
                names[int(row[1])] = row[2]
    return ranges, events, names


def union_ns(intervals):
    """Length of the union of [start, end) intervals."""
    total, cur_s, cur_e = 0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    if cur_e is not None:
        total += cur_e - cur_s
    return total


def label(ev, names):
    if ev[2] == "K":
        return names.get(ev[3], f"kernel #{ev[3]}")
    return ev[3]


def cat_of(ev, names):
    if ev[2] == "C":
        return "memcpy"
    if ev[2] == "S":
        return "memset"
    return category(label(ev, names))


def section(title, evs, t0, t1, names):
    wall = t1 - t0
    busy = union_ns([(max(s, t0), min(e, t1)) for s, e, *_ in evs if e > t0 and s < t1])
    ksum = sum(e - s for s, e, *_ in evs)
    out = [
        f"### {title}: {wall / 1e6:.3f} ms wall, {len(evs)} GPU ops",
        "",
        f"- GPU busy (union of op intervals): {busy / 1e6:.3f} ms ({100 * busy / max(wall, 1):.1f}%)",
        f"- GPU idle (launch gaps, host work, waits): {(wall - busy) / 1e6:.3f} ms ({100 * (wall - busy) / max(wall, 1):.1f}%)",
        f"- sum of op durations: {ksum / 1e6:.3f} ms (above the busy time where ops overlap)",
        "",
        "| category | ops | total ms | mean µs | share of wall |",
        "|---|---|---|---|---|",
    ]
    by = defaultdict(lambda: [0, 0])
    for ev in evs:
        c = by[cat_of(ev, names)]
        c[0] += 1
        c[1] += ev[1] - ev[0]
    for cat, (n, ns) in sorted(by.items(), key=lambda kv: -kv[1][1]):
        out.append(f"| {cat} | {n} | {ns / 1e6:.3f} | {ns / n / 1e3:.1f} | {100 * ns / max(wall, 1):.1f}% |")
    out.append(f"| idle | – | {(wall - busy) / 1e6:.3f} | – | {100 * (wall - busy) / max(wall, 1):.1f}% |")
    out += ["", "| op (first 70 chars) | grid | block | count | total ms | mean µs |", "|---|---|---|---|---|---|"]
    k = defaultdict(lambda: [0, 0])
    for ev in evs:
        e = k[(label(ev, names)[:70], ev[5], ev[6])]
        e[0] += 1
        e[1] += ev[1] - ev[0]
    for (name, grid, block), (n, ns) in sorted(k.items(), key=lambda kv: -kv[1][1])[:20]:
        out.append(f"| `{name}` | {grid} | {block} | {n} | {ns / 1e6:.3f} | {ns / n / 1e3:.1f} |")
    return "\n".join(out) + "\n"


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    ranges, events, names = read(sys.argv[1])
    if not ranges:
        sys.exit(f"{sys.argv[1]}: no profiler range (was --profile-chunk given?)")
    t0, t1 = ranges[-1]
    evs = sorted(e for e in events if e[0] >= t0 and e[0] < t1)
    if not evs:
        sys.exit(f"{sys.argv[1]}: no GPU work inside the range")
    split = next((e[0] for e in evs if e[2] == "K" and cat_of(e, names) == "merge gather"), t1)
    observe = [e for e in evs if e[0] < split]
    act = [e for e in evs if e[0] >= split]
    loop = [e for e in act if e[2] == "K" and e[4] != 0]
    print(f"# One profiled Reflex chunk: {sys.argv[1]}\n")
    print(f"Range {(t1 - t0) / 1e6:.3f} ms (observe + act + the read-back), {len(evs)} GPU ops; "
          f"{len(ranges)} range(s) in the trace, the last one is used.\n")
    print(section("observe (up to the first merge gather)", observe, t0, split, names))
    print(section("act (merge, per-chunk work, the loop, the read-back)", act, split, t1, names))
    if loop:
        print(section("the loop (graph replay kernels)", loop, loop[0][0], max(e[1] for e in loop), names))


if __name__ == "__main__":
    main()
