#!/usr/bin/env python3
"""Per-kernel GPU time of one profiled Reflex chunk, from Nsight Compute's CSV.

run_all.sh's `profile` stage runs `reflex bench --profile-chunk` under
`ncu --profile-from-start off --metrics gpu__time_duration.sum --csv`, so the CSV holds the
kernels of exactly one chunk: the new frame's `observe`, then `act` (which starts with the
merge's gather kernel). ncu runs kernels one at a time, so these are each kernel's own time,
without launch gaps or overlap; the gap is the bench's measured stage time minus their sum.

    python3 bench/gpu/kernel_profile.py PROFILE.csv [BENCH.json] > profile.md

BENCH.json (optional): the same run's `reflex bench --json` (its measured chunk ran before the
range, with ncu attached but not profiling); its Reflex row's observe / act times give the gaps.
"""
import csv
import json
import re
import sys
from collections import defaultdict

# (category, pattern on the lower-cased kernel name); the first match wins.
CATEGORIES = [
    ("GEMM, tensor cores", r"reflex_gemm_tc"),
    # cuBLASLt's split-K reduce kernel (its name holds "cublaslt" too, so it goes first).
    ("GEMM, split-K reduce", r"reflex_gemm_reduce|splitkreduce"),
    # cuBLASLt's Hopper kernels are named nvjet_sm90_*.
    ("GEMM, cuBLASLt", r"^nvjet|cublaslt"),
    ("GEMM, burn/cubek", r"matmul|gemm|gemv"),
    ("attention, tensor cores", r"reflex_attn_tc"),
    ("attention, combine", r"reflex_attn_combine|attention_combine"),
    ("attention, FFMA", r"attention"),
    ("norms", r"norm"),
    ("GLU / GELU", r"glu|gelu|tanh"),
    ("RoPE", r"rope"),
    ("gated residual", r"residual"),
    ("merge gather", r"merge"),
    ("softmax / reductions", r"softmax|reduce|sum|mean|max"),
]
OTHER = "other (elementwise, casts, copies)"


def category(name):
    n = name.lower()
    for cat, pat in CATEGORIES:
        if re.search(pat, n):
            return cat
    return OTHER


def read(path):
    """[(id, name, grid, block, ns)] in launch order."""
    with open(path, newline="") as f:
        lines = [l for l in f if l.startswith('"')]
    rows = []
    for r in csv.DictReader(lines):
        if r.get("Metric Name") != "gpu__time_duration.sum":
            continue
        v = float(r["Metric Value"].replace(",", ""))
        unit = r.get("Metric Unit", "ns")
        scale = {"ns": 1.0, "nsecond": 1.0, "us": 1e3, "usecond": 1e3, "ms": 1e6, "msecond": 1e6}.get(unit, 1.0)
        rows.append((int(r["ID"]), r["Kernel Name"], r.get("Grid Size", ""), r.get("Block Size", ""), v * scale))
    rows.sort(key=lambda x: x[0])
    return rows


def split(rows):
    """(observe, act): act starts at the first merge-gather kernel (layer 0's prefix copy, just
    before it, lands in observe)."""
    for i, r in enumerate(rows):
        if category(r[1]) == "merge gather":
            return rows[:i], rows[i:]
    return rows, []


def table(rows, title, wall_ms=None):
    total = sum(r[4] for r in rows)
    out = [f"### {title}: {len(rows)} kernels, {total / 1e6:.2f} ms of kernel time"]
    if wall_ms is not None:
        gap = wall_ms - total / 1e6
        out[0] += f"; measured {wall_ms:.2f} ms with ncu attached but not profiling, so {gap:.2f} ms of launch gaps, host waits and ncu's own overhead"
    out += ["", "| category | kernels | total ms | mean µs | share |", "|---|---|---|---|---|"]
    by = defaultdict(lambda: [0, 0.0])
    for r in rows:
        c = by[category(r[1])]
        c[0] += 1
        c[1] += r[4]
    for cat, (n, ns) in sorted(by.items(), key=lambda kv: -kv[1][1]):
        out.append(f"| {cat} | {n} | {ns / 1e6:.3f} | {ns / n / 1e3:.1f} | {100 * ns / max(total, 1):.1f}% |")
    out += ["", "Top kernels (name, grid, block):", "", "| kernel | grid | block | launches | total ms | mean µs |", "|---|---|---|---|---|---|"]
    k = defaultdict(lambda: [0, 0.0])
    for r in rows:
        e = k[(r[1][:60], r[2], r[3])]
        e[0] += 1
        e[1] += r[4]
    for (name, grid, block), (n, ns) in sorted(k.items(), key=lambda kv: -kv[1][1])[:15]:
        out.append(f"| `{name}` | {grid} | {block} | {n} | {ns / 1e6:.3f} | {ns / n / 1e3:.1f} |")
    return "\n".join(out) + "\n"


def bench_times(path):
    """(observe p50, act p50, loop mean) ms of the Reflex row of a `reflex bench --json` report."""
    try:
        rep = json.load(open(path))
    except (OSError, ValueError):
        return None, None, None
    for row in rep.get("inference", []):
        if row.get("strategy") == "Reflex":
            obs = (row.get("observe_ms") or {}).get("p50")
            act = (row.get("act_ms") or {}).get("p50")
            loop = (row.get("act_stages_ms") or {}).get("denoise")
            return obs, act, loop
    return None, None, None


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    rows = read(sys.argv[1])
    if not rows:
        sys.exit(f"{sys.argv[1]}: no gpu__time_duration rows (did the profiler range open?)")
    obs_ms, act_ms, loop_ms = bench_times(sys.argv[2]) if len(sys.argv) > 2 else (None, None, None)
    observe, act = split(rows)
    print(f"# One profiled Reflex chunk: {sys.argv[1]}\n")
    print(table(observe, "observe (the new frame's encode)", obs_ms))
    print(table(act, "act (merge, per-chunk work, the loop)", act_ms))
    if loop_ms is not None:
        print(f"The bench's measured loop (`denoise`, ncu attached, not profiling): {loop_ms:.2f} ms; act's kernel time above includes the merge and the per-chunk work too.\n")


if __name__ == "__main__":
    main()
