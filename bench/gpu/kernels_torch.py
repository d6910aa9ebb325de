"""PyTorch eager equivalents of reflex-kernels' fused kernels, at the same Pi0 shapes.

Times each computation the way LeRobot's PyTorch code writes it (eager ops, bf16 and f32),
plus PyTorch's own fused op where one exists (F.rms_norm, scaled_dot_product_attention).
CUDA events around `iters` back-to-back calls, after a warm-up; the median of `reps` samples.

Usage: python3 kernels_torch.py OUT.json [--reps N] [--iters N]
"""

import json
import math
import sys

import torch
import torch.nn.functional as F

DYN, EXPERT, VLM, EXPERT_MLP, VLM_MLP = 51, 1024, 2048, 4096, 16384
HEADS, KV_HEADS, HEAD_DIM, FRAME = 8, 1, 256, 2 * 256 + 48
SIGLIP, SIGLIP_MLP, IMAGE_TOKENS = 1152, 4304, 2 * 256
# kernel-bench's GEMM_SHAPES (reflex-kernels/src/bin/shared/mod.rs): (what, M, K, N)
GEMM_SHAPES = [
    ("siglip qkvo", IMAGE_TOKENS, SIGLIP, SIGLIP),
    ("siglip fc1", IMAGE_TOKENS, SIGLIP, SIGLIP_MLP),
    ("siglip fc2", IMAGE_TOKENS, SIGLIP_MLP, SIGLIP),
    ("projector", IMAGE_TOKENS, SIGLIP, VLM),
    ("vlm q/o", FRAME, VLM, HEADS * HEAD_DIM),
    ("vlm k/v", FRAME, VLM, HEAD_DIM),
    ("vlm qkv", FRAME, VLM, (HEADS + 2 * KV_HEADS) * HEAD_DIM),
    ("vlm gate_up", FRAME, VLM, 2 * VLM_MLP),
    ("vlm down", FRAME, VLM_MLP, VLM),
    ("expert q", DYN, EXPERT, HEADS * HEAD_DIM),
    ("expert qkv", DYN, EXPERT, (HEADS + 2 * KV_HEADS) * HEAD_DIM),
    ("expert k/v", DYN, EXPERT, HEAD_DIM),
    ("expert o", DYN, HEADS * HEAD_DIM, EXPERT),
    ("expert gate_up", DYN, EXPERT, 2 * EXPERT_MLP),
    ("expert down", DYN, EXPERT_MLP, EXPERT),
]
MASK_VALUE = -2.3819763e38


def timed(fn, reps, iters):
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    samples = []
    for _ in range(reps):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        for _ in range(iters):
            fn()
        b.record()
        torch.cuda.synchronize()
        samples.append(a.elapsed_time(b) * 1000.0 / iters)
    samples.sort()
    return samples[len(samples) // 2]


def rms_gemma(x, w, eps=1e-6):
    xf = x.float()
    n = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)
    return (n * (1.0 + w.float())).to(x.dtype)


def adaptive(x, scale, shift, eps=1e-6):
    xf = x.float()
    n = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)
    return (n * (1.0 + scale.float()) + shift.float()).to(x.dtype)


def fused_adaln(x, cond, w, b, eps=1e-6):
    m = F.linear(cond, w, b)
    d = x.shape[-1]
    scale, shift, gate = m[:, :d], m[:, d : 2 * d], m[:, 2 * d :]
    return adaptive(x, scale[:, None], shift[:, None], eps), gate[:, None].to(x.dtype)


def gelu_tanh(x):
    return F.gelu(x.float(), approximate="tanh").to(x.dtype)


def rope(x, cos, sin):
    xf = x.float()
    half = x.shape[-1] // 2
    x1, x2 = xf[..., :half], xf[..., half:]
    c, s = cos[:, None, :], sin[:, None, :]
    return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], -1).to(x.dtype)


def merge(mk, mv, rk, rv, src, cos, sin):
    k = rk.index_select(0, src)
    mk[: src.numel()] = rope(k, cos, sin)
    mv[: src.numel()] = rv.index_select(0, src)


def attention_eager(q, k, v, masked):
    # LeRobot's PI0 eager attention: expand KV, scores in the activation dtype, f32 softmax.
    b, tq, h, hd = q.shape
    kvh = k.shape[2]
    k = k.repeat_interleave(h // kvh, dim=2)
    v = v.repeat_interleave(h // kvh, dim=2)
    qt, kt, vt = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
    s = (qt @ kt.transpose(2, 3)) * hd ** -0.5
    s = s.float().masked_fill(masked, MASK_VALUE)
    p = torch.softmax(s, -1).to(q.dtype)
    return (p @ vt).transpose(1, 2)


def attention_sdpa(q, k, v, allowed):
    h, kvh = q.shape[2], k.shape[2]
    k = k.repeat_interleave(h // kvh, dim=2)
    v = v.repeat_interleave(h // kvh, dim=2)
    return F.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=allowed
    ).transpose(1, 2)


def pi0_allowed(frames, pad, dev):
    ctx = frames * FRAME
    tk = ctx + DYN
    j = torch.arange(tk, device=dev)
    allow = torch.zeros(DYN, tk, dtype=torch.bool, device=dev)
    allow[:, :ctx] = (j[:ctx] % FRAME) < FRAME - pad
    allow[0, ctx] = True
    allow[1:, ctx:] = True
    return allow[None, None]


def main():
    out = sys.argv[1]
    reps = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 31
    iters = int(sys.argv[sys.argv.index("--iters") + 1]) if "--iters" in sys.argv else 20
    dev = torch.device("cuda")
    torch.manual_seed(0)
    rows = []
    for dtype, name in [(torch.bfloat16, "bf16"), (torch.float32, "f32")]:
        r = lambda *s, scale=1.0: (torch.randn(*s, device=dev) * scale).to(dtype)

        def add(kernel, shape, eager, fused=None):
            e = timed(eager, reps, iters)
            f = timed(fused, reps, iters) if fused else None
            rows.append({"kernel": kernel, "shape": shape, "dtype": name, "torch_eager_us": e, "torch_fused_us": f})
            print(f"  {kernel:<18} {shape:<30} {name:<5} eager {e:9.1f} us" + (f"   fused op {f:9.1f} us" if f else ""))

        for rws, d in [(DYN, EXPERT), (816, VLM)]:
            x, w = r(rws, d, scale=2.0), r(d, scale=0.3)
            w1 = (1.0 + w.float()).to(dtype)
            add("rms_norm", f"[{rws}, {d}]", lambda: rms_gemma(x, w), lambda: F.rms_norm(x, (d,), w1, 1e-6))
        x = r(1, DYN, EXPERT, scale=2.0)
        m = r(1, 3 * EXPERT, scale=0.5)
        sc, sh = m[:, None, :EXPERT], m[:, None, EXPERT : 2 * EXPERT]
        add("adaptive_norm", f"[1, {DYN}, {EXPERT}]", lambda: adaptive(x, sc, sh))
        cond, w, b = r(1, EXPERT), r(3 * EXPERT, EXPERT, scale=0.03), r(3 * EXPERT, scale=0.1)
        add("fused_adaln", f"[1, {DYN}, {EXPERT}] cond {EXPERT}", lambda: fused_adaln(x, cond, w, b))
        for rws, mm in [(DYN, EXPERT_MLP), (FRAME, VLM_MLP)]:
            both = r(rws, 2 * mm, scale=2.0)
            g, u = both[:, :mm], both[:, mm:]
            add("geglu", f"[{rws}, {mm}]", lambda: gelu_tanh(g) * u)
        x, y, g = r(1, DYN, EXPERT), r(1, DYN, EXPERT), r(1, 1, EXPERT, scale=0.5)
        add("gated_residual", f"[1, {DYN}, {EXPERT}]", lambda: x + y * g)
        qkv = r(DYN, HEADS + 2, HEAD_DIM)
        q = qkv[:, :HEADS]
        pos = torch.arange(DYN, device=dev, dtype=torch.float32)
        ts = 10000.0 ** ((2.0 / HEAD_DIM) * torch.arange(HEAD_DIM // 2, device=dev, dtype=torch.float32))
        ang = pos[:, None] / ts[None]
        cos, sin = ang.cos(), ang.sin()
        add("rope", f"q [{DYN}, {HEADS}, {HEAD_DIM}] view", lambda: rope(q, cos, sin))
        n, rws = 4, 4 * FRAME
        rk, rv = r(rws, 1, HEAD_DIM), r(rws, 1, HEAD_DIM)
        mk, mv = r(rws + DYN, 1, HEAD_DIM), r(rws + DYN, 1, HEAD_DIM)
        src = torch.cat([torch.arange(s * FRAME, (s + 1) * FRAME) for s in [1, 2, 3, 0]]).to(dev)
        ang = torch.arange(rws, device=dev, dtype=torch.float32)[:, None] / ts[None]
        mc, ms = ang.cos(), ang.sin()
        add("merge_gather", f"{n}×{FRAME} rows, 1×{HEAD_DIM}, 2 runs", lambda: merge(mk, mv, rk, rv, src, mc, ms))
        for frames in [1, 4, 10]:
            tk = frames * FRAME + DYN
            qkv = r(1, DYN, HEADS + 2, HEAD_DIM)
            q = qkv[:, :, :HEADS]
            k, v = r(1, tk, 1, HEAD_DIM), r(1, tk, 1, HEAD_DIM)
            allowed = pi0_allowed(frames, 6, dev)
            masked = ~allowed
            add(
                "attention",
                f"q [1, {DYN}, {HEADS}, {HEAD_DIM}] × {tk} keys",
                lambda: attention_eager(q, k, v, masked),
                lambda: attention_sdpa(q, k, v, allowed),
            )
        x = r(DYN, EXPERT)
        wq, wk, wv = r(HEADS * HEAD_DIM, EXPERT, scale=0.03), r(HEAD_DIM, EXPERT, scale=0.03), r(HEAD_DIM, EXPERT, scale=0.03)
        wqkv = torch.cat([wq, wk, wv], 0)
        add(
            "packed_qkv",
            f"[{DYN}, {EXPERT}] → (8+2)×{HEAD_DIM}",
            lambda: (F.linear(x, wq), F.linear(x, wk), F.linear(x, wv)),
            lambda: F.linear(x, wqkv).view(DYN, HEADS + 2, HEAD_DIM).split([HEADS, 1, 1], 1),
        )
        wg, wu = r(EXPERT_MLP, EXPERT, scale=0.03), r(EXPERT_MLP, EXPERT, scale=0.03)
        wgu = torch.cat([wg, wu], 0)

        def packed_mlp():
            gu = F.linear(x, wgu)
            return gelu_tanh(gu[:, :EXPERT_MLP]) * gu[:, EXPERT_MLP:]

        add("packed_gate_up", f"[{DYN}, {EXPERT}] → 2×{EXPERT_MLP}", lambda: gelu_tanh(F.linear(x, wg)) * F.linear(x, wu), packed_mlp)
        # cuBLAS (torch.matmul) on the projections' exact shapes, [M, K] @ [K, N] as burn stores them.
        for what, m_, k_, n_ in GEMM_SHAPES:
            a, w_ = r(m_, k_), r(k_, n_, scale=0.03)
            add("gemm", f"{what} {m_}×{k_}·{k_}×{n_}", lambda: a @ w_)
    doc = {
        "device": torch.cuda.get_device_name(),
        "torch": torch.__version__,
        "method": f"CUDA events, warm-up 3, median of {reps} samples x {iters} calls",
        "rows": rows,
    }
    with open(out, "w") as f:
        json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
