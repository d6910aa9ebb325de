#!/usr/bin/env python3
"""Issue 10's one table: Reflex / Standard / NaiveCache (``reflex bench --random ... --json``) next to
LeRobot 0.6.1 (bench/gpu/lerobot_peer.py), with GPU memory from run_all.sh's nvidia-smi logs, and
the issue's targets, each with its measured value and met / not met (nothing is asserted).

Usage: python3 bench/gpu/table.py DIR [DIR ...] > table.md

Each DIR is an $OUT of bench/gpu/run_all.sh. A file name found in several DIRs is taken from the
last one, so pass the older call first. What is read (all optional; whatever is missing is
reported as missing):

* ``reflex_<run>.json``: ``BenchReport`` of reflex-cli (Workload flattened: model, device, dtype,
  window, frame_tokens, chunk_size; ``inference`` rows of strategy / act_ms / observe_ms as
  Percentiles {count, mean, p50, p95, p99, max}, act_stages_ms {prefill, merge, prepare, denoise}
  means; ``window_sweep`` points of window / standard_ms /
  reflex_ms / cache_bytes). <run> is pi0 (N=10, with the N sweep 1,10), pi05, smolvla, pi0_n1 and
  pi0_f32 (N=1).
* ``lerobot_*.json``: lerobot_peer.py's {"rows": [...]}; chunk_ms {p50, p95, mean, min, max, n},
  split.{prefix_ms, denoise_loop_ms}, peak_mem_bytes, workload.cameras.
* ``<step>.mem.csv`` (nvidia-smi ``timestamp, memory.used`` in MiB, polled during the step) and
  ``status.tsv`` / ``status-<start>.tsv`` (step, status, rc, wall_s, timeout_s, gpu_mem_peak_mib,
  gpu_mem_base_mib; the later line of a step wins).
* ``gpu.txt`` (``date_utc:`` and ``gpu: name, driver, ...`` lines).
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
import time

TARGET_N1_MS = 11.0  # 2x the DESIGN.md §7 floor
TARGET_N10_VS_STANDARD = 5.0
TARGET_N10_VS_N1 = 1.2
TARGET_DENOISE_MS = 3.0

WORKLOADS = [
    # id, label, reflex run file, where N=1 of PI0 may also come from the pi0 run's sweep
    ("pi0_n1", "Pi0 N=1"),
    ("pi0_n10", "Pi0 N=10"),
    ("pi05_n1", "Pi0.5 N=1"),
    ("smolvla_n1", "SmolVLA N=1"),
    ("pi0_n1_f32", "Pi0 N=1 (f32)"),
    ("pi0_n1_nocapture", "Pi0 N=1 (loop op by op, no graph)"),
    ("pi0_n1_nocublas", "Pi0 N=1 (tensor-core GEMM, no cuBLASLt)"),
    ("pi0_n10_nocublas", "Pi0 N=10 (tensor-core GEMM, no cuBLASLt)"),
    ("pi0_n1_cupti", "Pi0 N=1 (CUPTI left attached after the stream probe)"),
    ("pi0_n1_mk32", "Pi0 N=1 (attention splits of >= 32 keys)"),
    ("pi0_n1_mk16", "Pi0 N=1 (attention splits of >= 16 keys)"),
    ("pi0_n1_lt1", "Pi0 N=1 (cuBLASLt for every projection)"),
    ("pi0_n10_lt1", "Pi0 N=10 (cuBLASLt for every projection)"),
    ("pi0_n1_sb", "Pi0 N=1 (previous attention: single-buffered, f32 partials)"),
    ("pi0_n10_sb", "Pi0 N=10 (previous attention: single-buffered, f32 partials)"),
    ("pi0_n10_p32", "Pi0 N=10 (double-buffered attention, f32 partials)"),
    ("pi0_n1_cl", "Pi0 N=1 (GEMM splits summed in a cluster)"),
    ("pi0_n1_glu", "Pi0 N=1 (cluster splits + GLU in the gate/up epilogue)"),
    ("pi0_n1_cl2", "Pi0 N=1 (cluster + GLU, GEMM splits for 2 CTAs/SM)"),
    ("pi0_n10_glu", "Pi0 N=10 (cluster splits + GLU in the gate/up epilogue)"),
    ("pi0_n10_mk320", "Pi0 N=10 (attention splits of >= 320 keys)"),
    ("pi0_n10_mk240", "Pi0 N=10 (attention splits of >= 240 keys)"),
    ("pi0_n10_mk480", "Pi0 N=10 (attention splits of >= 480 keys)"),
    ("pi0_n1_pf", "Pi0 N=1 (L2 prefetch of the layer's weights)"),
    ("pi0_n1_pfattn", "Pi0 N=1 (L2 prefetch of o_proj and gate/up only)"),
    ("pi0_n10_pf", "Pi0 N=10 (L2 prefetch of the layer's weights)"),
    ("pi0_n10_pfkv", "Pi0 N=10 (L2 prefetch of the layer and the next layer's K/V)"),
    ("pi05_n1_pf", "Pi0.5 N=1 (L2 prefetch of the layer's weights)"),
    ("smolvla_n1_pf", "SmolVLA N=1 (L2 prefetch of the layer's weights)"),
    ("pi0_n1_g2", "Pi0 N=1 (GEMM splits for 2 CTAs/SM)"),
    ("pi0_n1_g4", "Pi0 N=1 (GEMM splits for 4 CTAs/SM)"),
    ("pi0_n1_pfg2", "Pi0 N=1 (GEMM splits for 2 CTAs/SM, L2 prefetch)"),
    ("pi0_n1_glu1", "Pi0 N=1 (GLU in the gate/up epilogue, no cluster)"),
    ("pi0_n1_r65", "Pi0 N=1 (cuBLASLt from 65 rows, the earlier rule)"),
]
MAIN = ("pi0_n1", "pi0_n10", "pi05_n1", "smolvla_n1")
REFLEX_RUNS = {  # run name -> the workload of its inference table
    "pi0": "pi0_n10",
    "pi0_n1": "pi0_n1",
    "pi05": "pi05_n1",
    "smolvla": "smolvla_n1",
    "pi0_f32": "pi0_n1_f32",
    "pi0_nocapture": "pi0_n1_nocapture",
    "pi0_n1_nocublas": "pi0_n1_nocublas",
    "pi0_nocublas": "pi0_n10_nocublas",
    "pi0_n1_cupti": "pi0_n1_cupti",
    "pi0_n1_mk32": "pi0_n1_mk32",
    "pi0_n1_mk16": "pi0_n1_mk16",
    "pi0_n1_lt1": "pi0_n1_lt1",
    "pi0_lt1": "pi0_n10_lt1",
    "pi0_n1_sb": "pi0_n1_sb",
    "pi0_sb": "pi0_n10_sb",
    "pi0_p32": "pi0_n10_p32",
    "pi0_n1_cl": "pi0_n1_cl",
    "pi0_n1_glu": "pi0_n1_glu",
    "pi0_n1_cl2": "pi0_n1_cl2",
    "pi0_glu": "pi0_n10_glu",
    "pi0_mk320": "pi0_n10_mk320",
    "pi0_mk240": "pi0_n10_mk240",
    "pi0_mk480": "pi0_n10_mk480",
    "pi0_n1_pf": "pi0_n1_pf",
    "pi0_n1_pfattn": "pi0_n1_pfattn",
    "pi0_pf": "pi0_n10_pf",
    "pi0_pfkv": "pi0_n10_pfkv",
    "pi05_pf": "pi05_n1_pf",
    "smolvla_pf": "smolvla_n1_pf",
    "pi0_n1_g2": "pi0_n1_g2",
    "pi0_n1_g4": "pi0_n1_g4",
    "pi0_n1_pfg2": "pi0_n1_pfg2",
    "pi0_n1_glu1": "pi0_n1_glu1",
    "pi0_n1_r65": "pi0_n1_r65",
}
# Every run but the three the table is built on may be missing without a "not run" row.
OPTIONAL_RUNS = tuple(r for r in REFLEX_RUNS if r not in ("pi0", "pi05", "smolvla"))


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------


def collect(dirs):
    """{file name: path}, later dirs winning."""
    files = {}
    for d in dirs:
        for p in sorted(glob.glob(os.path.join(d, "*"))):
            if os.path.isfile(p):
                files[os.path.basename(p)] = p
    return files


def load_json(path):
    try:
        with open(path) as f:
            return json.load(f), None
    except (OSError, ValueError) as e:
        return None, f"{type(e).__name__}: {e}"


def read_status(dirs):
    """step -> dict, from every status.tsv (later lines and later dirs win)."""
    st = {}
    for d in dirs:
        # status-<start>.tsv: earlier calls kept by run_all.sh's stash; status.tsv: this folder's call
        for p in sorted(glob.glob(os.path.join(d, "status-*.tsv"))) + [os.path.join(d, "status.tsv")]:
            if os.path.isfile(p):
                read_status_file(p, st)
    return st


def read_status_file(p, st):
    with open(p) as f:
        lines = f.read().splitlines()
    if not lines:
        return
    head = lines[0].split("\t")
    for line in lines[1:]:
        cells = line.split("\t")
        if len(cells) >= 2:
            st.pop(cells[0], None)  # re-insert: the Steps table lists steps in the order last run
            st[cells[0]] = dict(zip(head, cells))


def mem_peak_mib(files, status, step):
    """(peak MiB over the step, MiB in use before it) from <step>.mem.csv / status.tsv."""
    peak = None
    p = files.get(f"{step}.mem.csv")
    if p:
        with open(p) as f:
            for line in f:
                parts = [x.strip() for x in line.split(",")]
                if len(parts) >= 2:
                    try:
                        v = float(parts[-1])
                    except ValueError:
                        continue
                    peak = v if peak is None else max(peak, v)
    s = status.get(step, {})
    if peak is None:
        peak = num(s.get("gpu_mem_peak_mib"))
        if peak == 0:
            peak = None
    base = num(s.get("gpu_mem_base_mib"))
    return peak, base


def num(x):
    try:
        v = float(x)
        return v if math.isfinite(v) else None
    except (TypeError, ValueError):
        return None


def gpu_info(files):
    info = {}
    p = files.get("gpu.txt")
    if p:
        with open(p) as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in ("date_utc", "gpu", "cuda_driver", "python", "host") and k not in info:
                    info[k] = v.strip()
    return info


# ------------------------------------------------------------------------------------------------
# rows
# ------------------------------------------------------------------------------------------------


def pct(p, key):
    return None if not isinstance(p, dict) else num(p.get(key))


def add(a, b):
    return None if a is None or b is None else a + b


def find_denoise(row):
    """A denoising-loop timing the Rust JSON may carry one day (any Percentiles field named *denoise*)."""
    for k, v in row.items():
        if "denoise" in k and isinstance(v, dict) and "p50" in v:
            return v
    for k in ("timing", "act_timing", "breakdown", "act_breakdown"):
        v = row.get(k)
        if isinstance(v, dict):
            d = find_denoise(v)
            if d:
                return d
    return None


def find_gpu_bytes(row):
    for k in ("gpu_peak_bytes", "peak_gpu_bytes", "device_peak_bytes", "gpu_mem_peak_bytes", "device_memory_peak_bytes"):
        if num(row.get(k)) is not None:
            return num(row.get(k))
    return None


def reflex_rows(run, rep, mem, note=""):
    """Rows of one reflex bench run's inference table (chunk = observe + act)."""
    out = []
    for r in rep.get("inference") or []:
        act, obs = r.get("act_ms"), r.get("observe_ms")
        stages = r.get("act_stages_ms") if isinstance(r.get("act_stages_ms"), dict) else None
        if stages and num(stages.get("denoise")) is not None:
            # means over the measured chunks, each stage waited for on the device
            den_v = num(stages.get("denoise"))
            rest = [num(stages.get(k)) for k in ("prefill", "merge", "prepare")]
            pre_v = None if None in rest or pct(obs, "mean") is None else pct(obs, "mean") + sum(rest)
        else:
            den_v, pre_v = pct(find_denoise(r), "p50"), None
        out.append(
            {
                "impl": str(r.get("strategy")),
                "src": f"reflex_{run}.json inference (N={rep.get('window')})",
                # a per-chunk (observe + act) Percentiles, should the JSON carry one, else the sums
                "chunk_p50": pct(r.get("chunk_ms"), "p50") if isinstance(r.get("chunk_ms"), dict) else add(pct(obs, "p50"), pct(act, "p50")),
                "chunk_p95": pct(r.get("chunk_ms"), "p95") if isinstance(r.get("chunk_ms"), dict) else add(pct(obs, "p95"), pct(act, "p95")),
                "act_p50": pct(act, "p50"),
                "act_p95": pct(act, "p95"),
                "obs_p50": pct(obs, "p50"),
                "n": pct(act, "count"),
                "denoise_p50": den_v,
                "prefix_p50": pre_v,
                "stages": stages,
                "mem": mem,
                "alloc_peak": find_gpu_bytes(r) or find_gpu_bytes(rep),
                "cache_bytes": num(r.get("cache_bytes")),
                "mse": num(r.get("mse_vs_oracle")),
                "encodes": num(r.get("encodes_per_chunk")),
                "note": note,
                "status": "ok",
            }
        )
    return out


def sweep_rows(run, rep, n, mem):
    """Act-only rows of the window sweep's point N (no observe there)."""
    for w in rep.get("window_sweep") or []:
        if w.get("window") == n:
            rows = []
            for impl, key in (("Standard", "standard_ms"), ("Reflex", "reflex_ms")):
                p = w.get(key)
                rows.append(
                    {
                        "impl": impl,
                        "src": f"reflex_{run}.json window_sweep N={n}",
                        "chunk_p50": None,
                        "chunk_p95": None,
                        "act_p50": pct(p, "p50"),
                        "act_p95": pct(p, "p95"),
                        "obs_p50": None,
                        "n": pct(p, "count"),
                        "denoise_p50": None,
                        "prefix_p50": None,
                        "mem": mem,
                        "alloc_peak": None,
                        "cache_bytes": num(w.get("cache_bytes")) if impl == "Reflex" else None,
                        "note": "act only †",
                        "status": "ok",
                        "act_only": True,
                    }
                )
            return rows
    return []


def stub(impl, src, status, note=""):
    return {"impl": impl, "src": src, "status": status, "note": note}


def lerobot_workload(row, fname):
    model = row.get("model") or ""
    cams = (row.get("workload") or {}).get("cameras")
    if cams is None:
        cams = 20 if fname.endswith("_n10.json") else 2
    dtype = row.get("dtype", "bf16")
    wid = f"{model}_n{10 if cams == 20 else 1}" if cams in (2, 20) else f"{model}_{cams}cams"
    if dtype != "bf16":
        wid += f"_{dtype}"
    return wid


def lerobot_rows(files, status):
    """{workload id: [row, ...]} from every lerobot_*.json."""
    by = {}
    for name in sorted(files):
        if not (name.startswith("lerobot_") and name.endswith(".json")):
            continue
        step = name[: -len(".json")]
        doc, err = load_json(files[name])
        rows = (doc or {}).get("rows") if isinstance(doc, dict) else None
        if not rows:
            continue
        mem = mem_peak_mib(files, status, step) if len(rows) == 1 else (None, None)
        for r in rows:
            wid = lerobot_workload(r, name)
            mode = r.get("mode", "eager")
            impl = "LeRobot eager" if mode == "eager" else "LeRobot compiled"
            wl = r.get("workload") or {}
            cams = wl.get("cameras")
            note = f"{cams} images + {wl.get('text_tokens')} text tokens in one prefix" if cams == 20 else ""
            if mode != "eager":
                note = (note + "; " if note else "") + mode.replace("compile:", "torch.compile ")
            if r.get("status") != "ok":
                err = r.get("error") or ""
                if not err:
                    tail = (r.get("error_tail") or "").strip().splitlines()
                    err = tail[-1] if tail else ""
                by.setdefault(wid, []).append(stub(impl, name, r.get("status", "failed"), err[:120]))
                continue
            ch = r.get("chunk_ms") or {}
            sp = r.get("split") or {}
            by.setdefault(wid, []).append(
                {
                    "impl": impl,
                    "src": name,
                    "chunk_p50": num(ch.get("p50")),
                    "chunk_p95": num(ch.get("p95")),
                    "act_p50": None,
                    "act_p95": None,
                    "obs_p50": None,
                    "n": num(ch.get("n")),
                    "denoise_p50": pct(sp.get("denoise_loop_ms"), "p50"),
                    "prefix_p50": pct(sp.get("prefix_ms"), "p50"),
                    "mem": mem,
                    "alloc_peak": num(r.get("peak_mem_bytes")),
                    "note": note,
                    "status": "ok",
                    "card": r.get("card"),
                    "versions": r.get("versions"),
                }
            )
    return by


def step_state(status, step, files, fname):
    """'missing' / 'failed (rc N)' / 'timeout' / 'skipped' / 'unreadable' for a run without rows."""
    s = status.get(step)
    if s and s.get("status") not in (None, "ok"):
        rc = s.get("rc")
        return f"{s['status']}" + (f" (rc {rc}, {s.get('wall_s')} s)" if rc not in (None, "-", "") else "")
    if fname in files:
        return "unreadable JSON"
    if s and s.get("status") == "ok":
        return "ok but no JSON"
    return "not run"


def build(files, status):
    table = {w: [] for w, _ in WORKLOADS}
    reports = {}
    for run, wid in REFLEX_RUNS.items():
        fname, step = f"reflex_{run}.json", f"reflex_{run}"
        rep, _ = load_json(files[fname]) if fname in files else (None, None)
        mem = mem_peak_mib(files, status, step)
        if isinstance(rep, dict) and rep.get("inference"):
            reports[run] = rep
            w = rep.get("window")
            if run == "pi0" and w == 1:  # the pi0 run made at N=1: it is then the N=1 workload
                wid = "pi0_n1"
            # which library ran the projections (builds before cuBLASLt carry no `gemm`)
            gemm = f"GEMM: {rep['gemm']}" if rep.get("gemm") else ""
            if rep.get("l2_prefetch"):  # builds before the prefetch carry none
                gemm += f"; L2 prefetch: {rep['l2_prefetch']}"
            if rep.get("gemm_ctas_per_sm", 1) != 1:
                gemm += f"; GEMM splits for {rep['gemm_ctas_per_sm']} CTAs/SM"
            table[wid].extend(reflex_rows(run, rep, mem, gemm))
        else:
            if run in OPTIONAL_RUNS and step not in status and fname not in files:
                continue  # optional runs
            table[wid].append(stub("Reflex", fname, step_state(status, step, files, fname)))
    # Pi0 N=1 from the pi0 run's sweep when there is no N=1 run.
    if not any(r.get("status") == "ok" for r in table["pi0_n1"]) and "pi0" in reports:
        rows = sweep_rows("pi0", reports["pi0"], 1, mem_peak_mib(files, status, "reflex_pi0"))
        if rows:
            table["pi0_n1"] = [r for r in table["pi0_n1"] if r.get("status") == "ok"] + rows
    for wid, rows in lerobot_rows(files, status).items():
        table.setdefault(wid, []).extend(rows)
    # LeRobot steps that left no JSON at all
    for name, s in status.items():
        if name.startswith("lerobot_") and f"{name}.json" not in files:
            m = name.split("_", 2)[-1]
            wid = "pi0_n10" if m.endswith("_n10") else f"{m.replace('_n10', '')}_n1"
            impl = "LeRobot compiled" if name.startswith("lerobot_compile") else "LeRobot eager"
            table.setdefault(wid, []).append(stub(impl, name, step_state(status, name, files, name + ".json")))
    return table, reports


# ------------------------------------------------------------------------------------------------
# printing
# ------------------------------------------------------------------------------------------------


def f2(x):
    return "–" if x is None else f"{x:.2f}"


def mem_cell(mem):
    peak, base = mem if mem else (None, None)
    if peak is None:
        return "–"
    if base is not None:
        return f"{(peak - base) / 1024:.2f}"
    return f"{peak / 1024:.2f}*"


def gib(b):
    return "–" if b is None else f"{b / 2**30:.2f}"


def order(rows):
    rank = {"Reflex": 0, "Standard": 1, "NaiveCache": 2, "LeRobot eager": 3, "LeRobot compiled": 4}
    return sorted(rows, key=lambda r: rank.get(r["impl"], 9))


def reflex_of(rows):
    for r in rows:
        if r["impl"] == "Reflex" and r.get("status") == "ok":
            return r
    return None


def basis(r):
    """(value, 'chunk'|'act') a ratio uses for row r."""
    if r.get("chunk_p50") is not None:
        return r["chunk_p50"], "chunk"
    if r.get("act_p50") is not None:
        return r["act_p50"], "act"
    return None, None


def ratio_cell(rx, r):
    if rx is None or r is rx or r.get("status") != "ok":
        return "–"
    a, ka = basis(rx)
    b, kb = basis(r)
    if a is None or b is None or b == 0:
        return "–"
    mark = "" if ka == kb else " ‡"
    if r["impl"].startswith("LeRobot") and ka == "act":
        mark = " ‡"  # Reflex act vs LeRobot's whole chunk
    return f"{a / b:.3f} ({b / a:.1f}×){mark}"


def main(argv):
    dirs = [os.path.normpath(d) for d in argv[1:] if os.path.isdir(d)]
    for d in argv[1:]:
        if not os.path.isdir(d):
            print(f"table.py: no folder {d}; ignored", file=sys.stderr)
    if not dirs:
        print(__doc__.split("\n\n")[0], file=sys.stderr)
        print("usage: table.py DIR [DIR ...]", file=sys.stderr)
        return 2
    files = collect(dirs)
    status = read_status(dirs)
    info = gpu_info(files)
    table, reports = build(files, status)
    lr_card = next((r.get("card") for rows in table.values() for r in rows if r.get("card")), None)
    card = lr_card or "unknown card"
    if info.get("gpu"):
        g = [x.strip() for x in info["gpu"].split(",")]
        card = g[0] + (f" (driver {g[1]}, {g[2]})" if len(g) >= 3 else "")
    out = []
    w = out.append
    w(f"# Issue 10: Reflex vs Standard vs LeRobot 0.6.1, one card\n")
    drv = f"; {info['cuda_driver']}" if info.get("cuda_driver") else ""
    w(f"Card: **{card}**{drv}; run {info.get('date_utc', 'date unknown')}; table made {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}.")
    rep0 = next(iter(reports.values()), None)
    if rep0:
        w(f"Reflex: `reflex bench --random`, device {rep0.get('device')}, H = {rep0.get('chunk_size')}, {rep0.get('chunks')} chunks after {rep0.get('warmup')} warm-up per strategy.")
    lv = next((r.get("versions") for rows in table.values() for r in rows if r.get("versions")), None)
    if lv:
        w(f"LeRobot: {lv.get('lerobot')} on torch {lv.get('torch')} (CUDA {lv.get('cuda')}), transformers {lv.get('transformers')}; `sample_actions` timed with CUDA events.")
    w("")
    w("| workload | impl | chunk p50 ms | chunk p95 ms | act p50 / p95 ms | observe p50 ms | prefix / denoise ms | GPU mem GiB | alloc peak GiB | Reflex ÷ row, p50 (speed-up) | note |")
    w("|---|---|---|---|---|---|---|---|---|---|---|")
    for wid, label in WORKLOADS:
        rows = order(table.get(wid, []))
        if not rows:
            if wid in MAIN:
                w(f"| {label} | – | missing | | | | | | | | no run |")
            continue
        rx = reflex_of(rows)
        for r in rows:
            if r.get("status") != "ok":
                w(f"| {label} | {r['impl']} | {r['status']} | | | | | | | | {r.get('note', '')} `{r['src']}` |")
                continue
            actc = "–" if r.get("act_p50") is None else f"{f2(r['act_p50'])} / {f2(r.get('act_p95'))}"
            brk = "–" if r.get("prefix_p50") is None and r.get("denoise_p50") is None else f"{f2(r.get('prefix_p50'))} / {f2(r.get('denoise_p50'))}"
            w(
                f"| {label} | {r['impl']} | {f2(r.get('chunk_p50'))} | {f2(r.get('chunk_p95'))} | {actc} | {f2(r.get('obs_p50'))} | {brk} "
                f"| {mem_cell(r.get('mem'))} | {gib(r.get('alloc_peak'))} | {ratio_cell(rx, r)} | {r.get('note', '')} |"
            )
    w("")
    w("- **chunk** (Reflex, Standard, NaiveCache) = observe p50 + act p50 (and observe p95 + act p95) of the")
    w("  bench's inference table: each chunk is one new frame observed, then one `act`. The JSON holds")
    w("  percentiles, not the samples, so these are sums of percentiles (the p95 sum bounds the p95 of the")
    w("  sum from above when the two are positively correlated). Reflex encodes the new frame in `observe`;")
    w("  Standard re-encodes the whole window in `act`. **act** alone is shown too. (A `chunk_ms` Percentiles")
    w("  in an inference row, if the bench ever writes one, is used instead of the sums.)")
    w("- **LeRobot chunk** = one `sample_actions` (vision + prefill + 10 flow steps), CUDA events; its")
    w("  prefix / denoise split (p50s) comes from events around each `denoise_step` (separate chunks).")
    w("- **prefix / denoise** of Reflex, Standard, NaiveCache: means from `act_stages_ms` (each stage waited")
    w("  for on the device): prefix = observe mean + act's prefill + merge + prepare; denoise = the Euler loop.")
    w("- † act only: the window sweep's N=1 point of the pi0 run (no separate N=1 run): Reflex's act excludes")
    w("  the frame encode done in observe, so it is a lower bound on Reflex's chunk. ‡ a ratio on unlike bases")
    w("  (act vs chunk): it flatters Reflex.")
    w("- **GPU mem** = the largest nvidia-smi memory.used polled (200 ms) during that process, minus the")
    w("  value just before it (`*`: no baseline, absolute). It includes the CUDA context and the allocators'")
    w("  reserved pools. One reflex bench process runs Standard, NaiveCache and Reflex together (and its")
    w("  N sweep), so the three share one figure: the process's peak, not Reflex's. **alloc peak** =")
    w("  `torch.cuda.max_memory_allocated()` (LeRobot) after the build: weights + activations.")
    w("- **Reflex ÷ row**: Reflex's p50 over this row's p50, on the chunk basis where both have it (< 1:")
    w("  Reflex is faster; in brackets, how many times).")
    w("")
    w("## Targets (issue 10; reported, not asserted)\n")
    for line in targets(table, reports):
        w(f"- {line}")
    w("")
    extra = details(reports)
    if extra:
        w("## Details from the Reflex runs\n")
        out.extend(extra)
        w("")
    w("## Steps\n")
    if status:
        w("| step | status | rc | wall s | timeout s | GPU mem peak MiB | before MiB |")
        w("|---|---|---|---|---|---|---|")
        for k, s in status.items():
            w(f"| {k} | {s.get('status', '')} | {s.get('rc', '')} | {s.get('wall_s', '')} | {s.get('timeout_s', '')} | {s.get('gpu_mem_peak_mib', '')} | {s.get('gpu_mem_base_mib', '')} |")
    else:
        w("(no status.tsv)")
    w("")
    w("Folders read (later wins): " + ", ".join(f"[{i + 1}] `{d}`" for i, d in enumerate(dirs)) + ".")
    w("JSON read: " + (", ".join(
        f"`{n}` [{dirs.index(os.path.dirname(p)) + 1}, {time.strftime('%H:%M:%SZ', time.gmtime(os.path.getmtime(p)))}]"
        for n, p in sorted(files.items()) if n.endswith(".json")) or "none") + ".")
    print("\n".join(out))
    return 0


def details(reports):
    out = []
    for run, rep in reports.items():
        sw = rep.get("window_sweep") or []
        parts = []
        for p in sw:
            s, r = pct(p.get("standard_ms"), "p50"), pct(p.get("reflex_ms"), "p50")
            rat = f", Standard ÷ Reflex {s / r:.2f}×" if s and r else ""
            parts.append(f"N={p.get('window')}: Standard {f2(s)}, Reflex {f2(r)} ms{rat}, Reflex cache {gib(num(p.get('cache_bytes')))} GiB")
        def split(r):
            st = r.get("act_stages_ms")
            if not isinstance(st, dict):
                return ""
            return ", act split prefill / merge / prepare / denoise " + " / ".join(f2(num(st.get(k))) for k in ("prefill", "merge", "prepare", "denoise")) + " ms (means)"

        inf = "; ".join(
            f"{r.get('strategy')}: {num(r.get('encodes_per_chunk')) or 0:.2f} encodes/chunk{split(r)}, cache {gib(num(r.get('cache_bytes')))} GiB, MSE vs Standard {num(r.get('mse_vs_oracle')) or 0:.2e}"
            for r in rep.get("inference") or []
        )
        rss = num(rep.get("peak_rss_bytes"))
        out.append(f"- `reflex_{run}.json` ({rep.get('model')}, {rep.get('dtype')}, N={rep.get('window')}, F={rep.get('frame_tokens')} tokens per frame): {inf}. Peak host RSS {gib(rss)} GiB.")
        if parts:
            n = pct(sw[0].get("reflex_ms") or sw[0].get("standard_ms"), "count")
            out.append(f"  - act p50 in the N sweep ({int(n or 0)} chunks per point): " + "; ".join(parts))
    return out


def verdict(ok):
    return "**met**" if ok else "**not met**"


def targets(table, reports):
    lines = []
    get = lambda wid, impl: next((r for r in table.get(wid, []) if r["impl"] == impl and r.get("status") == "ok"), None)

    # 1. Reflex Pi0 N=1 chunk <= 11 ms
    r1 = get("pi0_n1", "Reflex")
    if r1 is None:
        lines.append(f"Reflex Pi0 N=1 chunk ≤ {TARGET_N1_MS:g} ms (2× the DESIGN.md §7 floor): **not measured** (no Pi0 N=1 result).")
    elif r1.get("chunk_p50") is not None:
        v = r1["chunk_p50"]
        lines.append(f"Reflex Pi0 N=1 chunk ≤ {TARGET_N1_MS:g} ms: p50 {v:.2f} ms (p95 {f2(r1.get('chunk_p95'))}): {verdict(v <= TARGET_N1_MS)}.")
    else:
        v = r1["act_p50"]
        if v > TARGET_N1_MS:
            lines.append(f"Reflex Pi0 N=1 chunk ≤ {TARGET_N1_MS:g} ms: act alone p50 {v:.2f} ms (window sweep; observe not measured at N=1) already exceeds it: **not met**.")
        else:
            lines.append(f"Reflex Pi0 N=1 chunk ≤ {TARGET_N1_MS:g} ms: act alone p50 {v:.2f} ms (window sweep; the frame encode in observe is not measured at N=1): **undetermined** (act meets it; run `pi0_n1` for the chunk).")

    # 2. faster than LeRobot on every workload
    parts, all_ok, complete = [], True, True
    for wid, label in WORKLOADS:
        if wid not in MAIN:
            continue
        rx = get(wid, "Reflex")
        peers = [r for r in table.get(wid, []) if r["impl"].startswith("LeRobot") and r.get("status") == "ok"]
        if rx is None or not peers:
            complete = False
            why = "no Reflex" if rx is None else ("no LeRobot peer" + (" (LeRobot has no frame window; run_all's pi0_n10 peer feeds the window's 20 images and 480 text tokens)" if wid == "pi0_n10" else ""))
            parts.append(f"{label}: not measured ({why})")
            continue
        a, ka = basis(rx)
        for p in peers:
            faster = a < p["chunk_p50"]
            if ka != "chunk":
                # act is a lower bound of the chunk: slower on act means slower; faster is undetermined
                complete &= not faster
                all_ok &= faster
                parts.append(f"{label} vs {p['impl']}: Reflex act {a:.2f} (chunk not measured) vs {p['chunk_p50']:.2f} ms: {'undetermined' if faster else 'slower'}")
            else:
                all_ok &= faster
                parts.append(f"{label} vs {p['impl']}: {a:.2f} vs {p['chunk_p50']:.2f} ms ({p['chunk_p50'] / a:.1f}×{'' if faster else ', slower'})")
    measured = any(" vs " in p for p in parts)
    if not measured:
        v = "**not measured**"
    elif not all_ok:
        v = "**not met**"
    elif not complete:
        v = "**incomplete** (met where measured)"
    else:
        v = "**met**"
    lines.append("Reflex faster than LeRobot on every workload (chunk p50): " + "; ".join(parts) + f": {v}.")

    # 3. N=10: >= 5x faster than Standard N=10, and within 1.2x of Reflex N=1
    rx10, st10 = get("pi0_n10", "Reflex"), get("pi0_n10", "Standard")
    if rx10 and st10 and rx10.get("chunk_p50") and st10.get("chunk_p50"):
        s = st10["chunk_p50"] / rx10["chunk_p50"]
        extra = ""
        rep = reports.get("pi0")
        if rep:
            pt = next((p for p in rep.get("window_sweep") or [] if p.get("window") == 10), None)
            if pt and pct(pt.get("standard_ms"), "p50") and pct(pt.get("reflex_ms"), "p50"):
                extra = f"; act alone in the N sweep: {pct(pt['standard_ms'], 'p50') / pct(pt['reflex_ms'], 'p50'):.2f}×"
        lines.append(f"Reflex N=10 ≥ {TARGET_N10_VS_STANDARD:g}× faster than Standard N=10: Standard {st10['chunk_p50']:.2f} ÷ Reflex {rx10['chunk_p50']:.2f} ms = {s:.2f}× (chunk p50){extra}: {verdict(s >= TARGET_N10_VS_STANDARD)}.")
    else:
        lines.append(f"Reflex N=10 ≥ {TARGET_N10_VS_STANDARD:g}× faster than Standard N=10: **not measured** (no Pi0 N=10 run with both rows).")
    r1 = get("pi0_n1", "Reflex")
    if rx10 and r1:
        if r1.get("chunk_p50") is not None and rx10.get("chunk_p50"):
            q = rx10["chunk_p50"] / r1["chunk_p50"]
            lines.append(f"Reflex N=10 within {TARGET_N10_VS_N1:g}× of Reflex N=1: {rx10['chunk_p50']:.2f} ÷ {r1['chunk_p50']:.2f} ms = {q:.3f}× (chunk p50, separate runs): {verdict(q <= TARGET_N10_VS_N1)}.")
        else:
            rep = reports.get("pi0") or {}
            pts = {p.get("window"): pct(p.get("reflex_ms"), "p50") for p in rep.get("window_sweep") or []}
            if pts.get(10) and pts.get(1):
                q = pts[10] / pts[1]
                lines.append(f"Reflex N=10 within {TARGET_N10_VS_N1:g}× of Reflex N=1: act alone in the pi0 run's N sweep {pts[10]:.2f} ÷ {pts[1]:.2f} ms = {q:.3f}× (act basis; no N=1 chunk): {verdict(q <= TARGET_N10_VS_N1)} on act.")
            else:
                lines.append(f"Reflex N=10 within {TARGET_N10_VS_N1:g}× of Reflex N=1: **not measured**.")
    else:
        lines.append(f"Reflex N=10 within {TARGET_N10_VS_N1:g}× of Reflex N=1: **not measured** (a run is missing).")

    # 4. denoising loop <= 3 ms
    ds = [(label, get(wid, "Reflex")) for wid, label in WORKLOADS]
    have = [(label, r["denoise_p50"]) for label, r in ds if r and r.get("denoise_p50") is not None]
    peer = [(label, r["denoise_p50"]) for wid, label in WORKLOADS for r in table.get(wid, []) if r["impl"] == "LeRobot eager" and r.get("status") == "ok" and r.get("denoise_p50") is not None]
    peer_s = ("; LeRobot eager's loop for reference: " + ", ".join(f"{l} {v:.2f} ms" for l, v in peer)) if peer else ""
    if have:
        v1 = dict(have).get("Pi0 N=1")
        parts = ", ".join(f"{l} {v:.2f} ms" for l, v in have)
        v10 = dict(have).get("Pi0 N=10")
        if v1 is not None:
            v = verdict(v1 <= TARGET_DENOISE_MS) + " for Pi0 N=1"
        elif v10 is not None and v10 <= TARGET_DENOISE_MS:
            v = "**met** for Pi0 N=1 by way of N=10 (the N=10 loop attends a longer prefix, so it bounds N=1's from above)"
        else:
            v = "**not measured** for Pi0 N=1"
        lines.append(f"10-step denoising loop ≤ {TARGET_DENOISE_MS:g} ms (Reflex, mean of act_stages_ms.denoise): {parts}: {v}{peer_s}.")
    else:
        lines.append(f"10-step denoising loop ≤ {TARGET_DENOISE_MS:g} ms: **not measured**: no `act_stages_ms.denoise` in the Reflex JSON of Pi0 N=1{peer_s}.")

    # 5. peak memory flat in N beyond the cache
    rep10, rep1 = reports.get("pi0"), reports.get("pi0_n1")
    c, live = {}, {}
    if rep10:
        for p in rep10.get("window_sweep") or []:
            c[p.get("window")] = num(p.get("cache_bytes"))
            both = p.get("device_in_use_bytes") or [None, None]
            live[p.get("window")] = num(both[1]) if len(both) > 1 else None
    m10 = next((r.get("mem") for r in table.get("pi0_n10", []) if r["impl"] == "Reflex" and r.get("status") == "ok"), None)
    m1 = next((r.get("mem") for r in table.get("pi0_n1", []) if r["impl"] == "Reflex" and r.get("status") == "ok" and not r.get("act_only")), None)
    gpu10 = find_gpu_bytes(rx10) if rx10 else None
    gpu1 = find_gpu_bytes(r1) if r1 else None
    cache_d = (c[10] - c[1]) if c.get(10) is not None and c.get(1) is not None else None
    cache_s = f"Reflex cache N=1 {gib(c.get(1))} GiB, N=10 {gib(c.get(10))} GiB (+{gib(cache_d)})" if cache_d is not None else "Reflex cache bytes at N=1/N=10 not both known"
    if live.get(10) is not None and live.get(1) is not None and cache_d is not None:
        extra = (live[10] - live[1]) - cache_d
        lines.append(f"Peak memory flat in N beyond the cache: Reflex alone on the device (the pi0 run's N sweep, live bytes after each chunk: weights, cache, recorded graph and its buffers) N=1 {gib(live[1])}, N=10 {gib(live[10])} GiB; {cache_s}; growth beyond the cache {gib(extra)} GiB: {verdict(extra <= 0.05 * live[1])} (≤ 5 % of N=1 counted as flat).")
    elif gpu10 is not None and gpu1 is not None and cache_d is not None:
        extra = (gpu10 - gpu1) - cache_d
        lines.append(f"Peak memory flat in N beyond the cache: Reflex device peak N=1 {gib(gpu1)}, N=10 {gib(gpu10)} GiB; {cache_s}; growth beyond the cache {gib(extra)} GiB: {verdict(extra <= 0.05 * gpu1)} (≤ 5 % of the N=1 peak counted as flat).")
    elif m10 and m1 and m10[0] is not None and m1[0] is not None and cache_d is not None:
        d = (m10[0] - (m10[1] or 0)) - (m1[0] - (m1[1] or 0))
        extra_mib = d - cache_d / 2**20
        head = f"Peak memory flat in N beyond the cache: process GPU peak (nvidia-smi) N=10 run {mem_cell(m10)} GiB, N=1 run {mem_cell(m1)} GiB (+{d / 1024:.2f}); {cache_s}"
        if extra_mib <= 0.05 * (m1[0] - (m1[1] or 0)):
            lines.append(head + f"; growth beyond the cache {extra_mib / 1024:.2f} GiB (≤ 5 % of the N=1 process counted as flat): **met (indicative)**: these are process peaks, and both processes also ran Standard and NaiveCache; a per-strategy device peak in the JSON would make it exact.")
        else:
            lines.append(head + f"; growth beyond the cache {extra_mib / 1024:.2f} GiB, but the N=10 process also ran Standard (re-encoding 10 frames) and NaiveCache: **undetermined** (needs a per-strategy device peak in the JSON).")
    else:
        lines.append(f"Peak memory flat in N beyond the cache: **not measured** ({cache_s}; needs the pi0 and pi0_n1 runs' GPU memory, or a per-strategy device peak in the JSON).")
    return lines


if __name__ == "__main__":
    sys.exit(main(sys.argv))
