"""Joins kernel-bench's JSON (Rust: fused, separate burn ops) with kernels_torch.py's JSON into
one markdown table with ratios. Usage: python3 combine.py RUST.json TORCH.json [OUT.md]"""

import json
import sys


def main():
    rust = json.load(open(sys.argv[1]))
    torch = json.load(open(sys.argv[2]))
    t = {(r["kernel"], r["shape"], r["dtype"]): r for r in torch["rows"]}
    lines = [
        f"Card: {torch['device']}; torch {torch['torch']}. Rust: {rust['method']}. Torch: {torch['method']}.",
        "",
        "| kernel | shape | dtype | fused (ours) µs | burn ops µs | torch eager µs | torch fused op µs | burn ops / fused | torch eager / fused |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    gemm = [r for r in rust["rows"] if r["kernel"] == "gemm"]
    tc = {(r["shape"], r["dtype"]): r["fused_us"] for r in rust["rows"] if r["kernel"] == "gemm_tc"}
    for r in rust["rows"]:
        if r["kernel"] in ("gemm", "gemm_tc"):
            continue
        k = (r["kernel"], r["shape"], r["dtype"])
        tr = t.get(k, {})
        te, tf = tr.get("torch_eager_us"), tr.get("torch_fused_us")
        fmt = lambda v: f"{v:.1f}" if v is not None else "–"
        ratio = lambda v: f"{v / r['fused_us']:.2f}×" if v is not None else "–"
        lines.append(
            f"| {r['kernel']} | {r['shape']} | {r['dtype']} | {r['fused_us']:.1f} | {r['burn_ops_us']:.1f} | {fmt(te)} | {fmt(tf)} | {ratio(r['burn_ops_us'])} | {ratio(te)} |"
        )
    if gemm:
        lines += [
            "",
            "GEMM, the projections' exact shapes: reflex's tensor-core GEMM (the path every model projection takes), burn's autotuned matmul, cubek's default strategy (burn without autotune) and torch.matmul (cuBLAS), same card.",
            "",
            "| shape (M×K·K×N) | dtype | tensor-core µs | TFLOP/s | burn autotuned µs | TFLOP/s | default strategy µs | cuBLAS µs | cuBLAS TFLOP/s | autotuned ÷ tensor-core | tensor-core ÷ cuBLAS time |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in gemm:
            dims = r["shape"].split()[-1].replace("·", "×").split("×")
            m, k, n = int(dims[0]), int(dims[1]), int(dims[3])
            flop = 2.0 * m * k * n
            tr = t.get(("gemm", r["shape"], r["dtype"]), {})
            cu = tr.get("torch_eager_us")
            b, d = r["fused_us"], r["burn_ops_us"]
            c = tc.get((r["shape"], r["dtype"]))
            tc_cells = f"{c:.1f} | {flop / c / 1e6:.1f}" if c else "– | –"
            cu_cells = f"{cu:.1f} | {flop / cu / 1e6:.1f}" if cu else "– | –"
            speed = f"{b / c:.2f}×" if c else "–"
            vs_cu = f"{c / cu:.2f}×" if c and cu else "–"
            lines.append(f"| {r['shape']} | {r['dtype']} | {tc_cells} | {b:.1f} | {flop / b / 1e6:.1f} | {d:.1f} | {cu_cells} | {speed} | {vs_cu} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if len(sys.argv) > 3:
        open(sys.argv[3], "w").write(text)


if __name__ == "__main__":
    main()
