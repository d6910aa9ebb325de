//! Per-kernel microbenchmarks on the GPU (needs the `cuda` feature): each fused kernel against
//! the same computation as separate burn ops (the crate's references; burn's `LayerNorm::forward`
//! for the LayerNorm row), at Pi0's shapes, in bf16 and f32.
//!
//! Method: every variant is warmed up first (cubecl compiles and tunes on first use), then timed
//! as `reps` samples of `iters` back-to-back calls between two device syncs; a sample is the
//! wall time over `iters`, the reported figure the median sample. Host launch overhead is part
//! of every figure (this is what a non-captured loop pays).
//!
//! GEMM rows (`gemm`, `gemm_tc`): the projections' exact shapes (SigLIP and the VLM at
//! prefill, the expert in the loop), `M×K · K×N`: the tensor-core GEMM the models run, burn's
//! autotuned matmul and cubek's default strategy (burn without `autotune`); `kernels_torch.py`
//! times `torch.matmul` (cuBLAS) on the same shapes.
//!
//! Usage: `kernel-bench [--json PATH] [--md PATH] [--reps N] [--iters N]
//! [--only gemm|kernels|attention]` (`attention`: the loop's attention rows alone, bf16)

mod shared;

use std::time::Instant;

use burn::module::Param;
use burn::nn::{LayerNormConfig, Linear};
use burn::prelude::*;
use burn::tensor::DType;
use reflex_kernels::oracle::Rng;
use reflex_kernels::{GatherPlan, GemmStrategy, GluActivation, PackedGateUp, PackedQkv, reference};
use shared::*;

struct Bench {
    device: Device,
    rng: Rng,
    reps: usize,
    iters: usize,
    rows: Vec<(String, String, DType, f64, f64)>,
}

impl Bench {
    /// Median wall time per call in µs.
    fn time<T>(&self, mut f: impl FnMut() -> T) -> f64 {
        for _ in 0..3 {
            drop(f());
        }
        self.device.sync().expect("sync");
        let mut samples: Vec<f64> = (0..self.reps)
            .map(|_| {
                self.device.sync().expect("sync");
                let t0 = Instant::now();
                for _ in 0..self.iters {
                    drop(f());
                }
                self.device.sync().expect("sync");
                t0.elapsed().as_secs_f64() * 1e6 / self.iters as f64
            })
            .collect();
        samples.sort_by(f64::total_cmp);
        samples[samples.len() / 2]
    }

    fn pair<A, B>(
        &mut self,
        kernel: &str,
        shape: String,
        dtype: DType,
        fused: impl FnMut() -> A,
        sep: impl FnMut() -> B,
    ) {
        let timed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (self.time(fused), self.time(sep))
        }));
        let Ok((f, s)) = timed else {
            println!(
                "  {kernel:<18} {shape:<30} {:<5} PANIC (see above)",
                dtype_name(dtype)
            );
            return;
        };
        println!(
            "  {kernel:<18} {shape:<30} {:<5} fused {f:>9.1} µs   burn ops {s:>9.1} µs   ×{:.2}",
            dtype_name(dtype),
            s / f
        );
        self.rows.push((kernel.to_string(), shape, dtype, f, s));
    }

    fn t<const R: usize>(&mut self, shape: [usize; R], scale: f32, dtype: DType) -> Tensor<R> {
        normal(&mut self.rng, shape, scale, &self.device.clone(), dtype).0
    }

    fn cos_sin(&self, rows: usize, hd: usize) -> (Tensor<2>, Tensor<2>) {
        let half = hd / 2;
        let (mut c, mut s) = (Vec::new(), Vec::new());
        for p in 0..rows {
            for i in 0..half {
                let a = p as f32 / 10000f32.powf((2.0 / hd as f32) * i as f32);
                c.push(a.cos());
                s.push(a.sin());
            }
        }
        (
            f32_tensor(&c, [rows, half], &self.device),
            f32_tensor(&s, [rows, half], &self.device),
        )
    }

    /// Every projection shape of one Pi0 chunk (`GEMM_SHAPES`): the tensor-core GEMM, cuBLASLt
    /// (what the models run where it loads), burn's autotuned matmul (what they ran before) and cubek's default
    /// strategy (burn untuned).
    fn gemm(&mut self, dtype: DType) {
        for &(what, m, k, n) in GEMM_SHAPES {
            let x = self.t([m, k], 1.0, dtype);
            let w = self.t([k, n], 0.03, dtype);
            let run = |s| reflex_kernels::matmul(x.clone(), w.clone(), s).unwrap();
            let tc = self.time(|| run(GemmStrategy::TensorCore));
            let lt = self.time(|| run(GemmStrategy::CublasLt));
            let tuned = self.time(|| run(GemmStrategy::Autotuned));
            let default = self.time(|| run(GemmStrategy::Default));
            let shape = format!("{what} {m}×{k}·{k}×{n}");
            let tflops = |us: f64| 2.0 * (m * k * n) as f64 / us / 1e6;
            println!(
                "  {:<18} {shape:<30} {:<5} tensor-core {tc:>8.1} µs ({:.1} TFLOP/s)   cuBLASLt {lt:>8.1} µs ({:.1})   autotuned {tuned:>8.1} µs ({:.1})   default {default:>8.1} µs",
                "gemm",
                dtype_name(dtype),
                tflops(tc),
                tflops(lt),
                tflops(tuned),
            );
            self.rows
                .push(("gemm".into(), shape.clone(), dtype, tuned, default));
            // f32 falls back to the autotuned matmul: no tensor-core row.
            if dtype != DType::F32 {
                self.rows
                    .push(("gemm_tc".into(), shape.clone(), dtype, tc, tuned));
                // cuBLASLt against the tensor-core GEMM (the tensor-core GEMM again where
                // cuBLASLt did not load: the status line at the end says which).
                self.rows
                    .push(("gemm_cublaslt".into(), shape, dtype, lt, tc));
            }
        }
    }

    /// The loop's attention at Pi0's shapes over 1, 4 and 10 frames: the tensor-core kernel
    /// (its default and its variants) and the FFMA kernel it replaced.
    fn attention(&mut self, dtype: DType) {
        for frames in [1usize, 4, 10] {
            let tk = frames * FRAME + DYN;
            let qkv = self.t([1, DYN, HEADS + 2, HEAD_DIM], 1.0, dtype);
            let q = qkv.narrow(2, 0, HEADS);
            let k = self.t([1, tk, 1, HEAD_DIM], 1.0, dtype);
            let v = self.t([1, tk, 1, HEAD_DIM], 1.0, dtype);
            let mask = mask_tensor(&pi0_allow(frames, 6), DYN, tk, &self.device.clone());
            self.pair(
                "attention",
                format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] × {tk} keys"),
                dtype,
                || {
                    reflex_kernels::dynamic_attention(q.clone(), k.clone(), v.clone(), Some(&mask))
                        .unwrap()
                },
                || reference::attention(q.clone(), k.clone(), v.clone(), Some(&mask)),
            );
            if dtype != DType::F32 {
                // The kernel's other variants (the default: double-buffered, 16-bit partials):
                // (16-bit partials, four S chains, double buffer).
                for (label, part16, chains4, db) in [
                    ("attention_sb_f32", false, false, false),
                    ("attention_sb", true, false, false),
                    ("attention_sb_c4", true, true, false),
                    ("attention_db_f32", false, false, true),
                ] {
                    self.pair(
                        label,
                        format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] × {tk} keys"),
                        dtype,
                        || {
                            reflex_kernels::set_attention_s_chains4(chains4);
                            reflex_kernels::set_attention_partials_16bit(part16);
                            reflex_kernels::set_attention_double_buffer(db);
                            let y = reflex_kernels::dynamic_attention(
                                q.clone(),
                                k.clone(),
                                v.clone(),
                                Some(&mask),
                            );
                            reflex_kernels::set_attention_s_chains4(false);
                            reflex_kernels::set_attention_partials_16bit(true);
                            reflex_kernels::set_attention_double_buffer(true);
                            y.unwrap()
                        },
                        || reference::attention(q.clone(), k.clone(), v.clone(), Some(&mask)),
                    );
                }
                // The FFMA flash-decoding kernel the tensor-core one replaces, same inputs.
                self.pair(
                    "attention_ffma",
                    format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] × {tk} keys"),
                    dtype,
                    || {
                        let was = reflex_kernels::tensor_cores_enabled();
                        reflex_kernels::set_tensor_cores(false);
                        let y = reflex_kernels::dynamic_attention(
                            q.clone(),
                            k.clone(),
                            v.clone(),
                            Some(&mask),
                        );
                        reflex_kernels::set_tensor_cores(was);
                        y.unwrap()
                    },
                    || reference::attention(q.clone(), k.clone(), v.clone(), Some(&mask)),
                );
            }
        }
    }

    fn run(&mut self, dtype: DType) {
        for (rows, d) in [(DYN, EXPERT), (816, VLM)] {
            let x = self.t([rows, d], 2.0, dtype);
            let w = self.t([d], 0.3, dtype);
            self.pair(
                "rms_norm",
                format!("[{rows}, {d}]"),
                dtype,
                || reflex_kernels::rms_norm(x.clone(), w.clone(), 1e-6, true).unwrap(),
                || reference::rms_norm(x.clone(), w.clone(), 1e-6, true),
            );
        }
        // SigLIP's LayerNorm: burn's module as the models ran it, and through the kernel.
        let mut ln = LayerNormConfig::new(SIGLIP)
            .with_epsilon(1e-6)
            .init(&self.device.clone());
        ln.gamma = Param::from_tensor(self.t([SIGLIP], 0.3, dtype) + 1.0);
        ln.beta = Some(Param::from_tensor(self.t([SIGLIP], 0.5, dtype)));
        let x = self.t([1, IMAGE_TOKENS, SIGLIP], 2.0, dtype);
        self.pair(
            "layer_norm",
            format!("[1, {IMAGE_TOKENS}, {SIGLIP}] module"),
            dtype,
            || reflex_kernels::layer_norm_module(&ln, x.clone()).unwrap(),
            || ln.forward(x.clone()),
        );
        let h = self.t([1, IMAGE_TOKENS, SIGLIP_MLP], 2.0, dtype);
        self.pair(
            "gelu_tanh",
            format!("[1, {IMAGE_TOKENS}, {SIGLIP_MLP}]"),
            dtype,
            || reflex_kernels::activation(h.clone(), GluActivation::GeluTanh).unwrap(),
            || reference::gelu_tanh(h.clone()),
        );
        let x = self.t([1, DYN, EXPERT], 2.0, dtype);
        let m = self.t([1, 3 * EXPERT], 0.5, dtype);
        let (sc, sh) = (m.clone().narrow(1, 0, EXPERT), m.narrow(1, EXPERT, EXPERT));
        self.pair(
            "adaptive_norm",
            format!("[1, {DYN}, {EXPERT}]"),
            dtype,
            || reflex_kernels::adaptive_norm(x.clone(), sc.clone(), sh.clone(), 1e-6).unwrap(),
            || reference::adaptive_norm(x.clone(), sc.clone(), sh.clone(), 1e-6),
        );
        let cond = self.t([1, EXPERT], 1.0, dtype);
        let w = self.t([EXPERT, 3 * EXPERT], 0.03, dtype);
        let b = self.t([3 * EXPERT], 0.1, dtype);
        self.pair(
            "fused_adaln",
            format!("[1, {DYN}, {EXPERT}] cond {EXPERT}"),
            dtype,
            || {
                reflex_kernels::fused_adaptive_norm(
                    x.clone(),
                    cond.clone(),
                    w.clone(),
                    Some(b.clone()),
                    1e-6,
                )
                .unwrap()
            },
            || {
                reference::fused_adaptive_norm(
                    x.clone(),
                    cond.clone(),
                    w.clone(),
                    Some(b.clone()),
                    1e-6,
                )
            },
        );
        for (rows, mm) in [(DYN, EXPERT_MLP), (FRAME, VLM_MLP)] {
            let both = self.t([rows, 2 * mm], 2.0, dtype);
            let (g, u) = (both.clone().narrow(1, 0, mm), both.narrow(1, mm, mm));
            self.pair(
                "geglu",
                format!("[{rows}, {mm}]"),
                dtype,
                || reflex_kernels::glu(g.clone(), u.clone(), GluActivation::GeluTanh).unwrap(),
                || reference::glu(g.clone(), u.clone(), GluActivation::GeluTanh),
            );
        }
        let (x, y) = (
            self.t([1, DYN, EXPERT], 1.0, dtype),
            self.t([1, DYN, EXPERT], 1.0, dtype),
        );
        let g = self.t([1, 1, EXPERT], 0.5, dtype);
        self.pair(
            "gated_residual",
            format!("[1, {DYN}, {EXPERT}]"),
            dtype,
            || reflex_kernels::gated_residual(x.clone(), y.clone(), Some(g.clone())).unwrap(),
            || reference::gated_residual(x.clone(), y.clone(), Some(g.clone())),
        );
        let qkv = self.t([DYN, HEADS + 2, HEAD_DIM], 1.0, dtype);
        let q = qkv.narrow(1, 0, HEADS);
        let (cos, sin) = self.cos_sin(DYN, HEAD_DIM);
        self.pair(
            "rope",
            format!("q [{DYN}, {HEADS}, {HEAD_DIM}] view"),
            dtype,
            || reflex_kernels::rope(q.clone(), &cos, &sin).unwrap(),
            || reference::rotate_half(q.clone(), &cos, &sin),
        );
        // Merge: 4 frames, wrapped ring (two runs), into a merged buffer with room for D.
        let (n, rows) = (4, 4 * FRAME);
        let ring_k = self.t([rows, 1, HEAD_DIM], 1.0, dtype);
        let ring_v = self.t([rows, 1, HEAD_DIM], 1.0, dtype);
        let mut mk = self.t([rows + DYN, 1, HEAD_DIM], 1.0, dtype);
        let mut mv = self.t([rows + DYN, 1, HEAD_DIM], 1.0, dtype);
        let src: Vec<usize> = [1usize, 2, 3, 0]
            .iter()
            .flat_map(|s| s * FRAME..(s + 1) * FRAME)
            .collect();
        let (cos, sin) = self.cos_sin(rows, HEAD_DIM);
        let plan = GatherPlan::new(src, 0, cos, sin).unwrap();
        let fused = self.time(|| {
            let (k, v) =
                reflex_kernels::merge_gather(mk.extract(), mv.extract(), &ring_k, &ring_v, &plan)
                    .unwrap();
            mk = k;
            mv = v;
        });
        let sep = self.time(|| {
            let (k, v) =
                reference::merge_gather(mk.extract(), mv.extract(), &ring_k, &ring_v, &plan);
            mk = k;
            mv = v;
        });
        let shape = format!("{n}×{FRAME} rows, 1×{HEAD_DIM}, 2 runs");
        println!(
            "  {:<18} {shape:<30} {:<5} fused {fused:>9.1} µs   burn ops {sep:>9.1} µs   ×{:.2}",
            "merge_gather",
            dtype_name(dtype),
            sep / fused
        );
        self.rows
            .push(("merge_gather".into(), shape, dtype, fused, sep));
        self.attention(dtype);
        let lin = |b: &mut Self, i: usize, o: usize| Linear {
            weight: Param::from_tensor(b.t([i, o], 0.03, dtype)),
            bias: None,
        };
        let (lq, lk, lv) = (
            lin(self, EXPERT, HEADS * HEAD_DIM),
            lin(self, EXPERT, HEAD_DIM),
            lin(self, EXPERT, HEAD_DIM),
        );
        let packed =
            PackedQkv::packed(lq.clone(), lk.clone(), lv.clone(), HEADS, 1, HEAD_DIM).unwrap();
        let x = self.t([DYN, EXPERT], 1.0, dtype);
        self.pair(
            "packed_qkv",
            format!("[{DYN}, {EXPERT}] → (8+2)×{HEAD_DIM}"),
            dtype,
            || packed.forward::<2, 3>(x.clone()).unwrap(),
            || {
                (
                    lq.forward(x.clone()),
                    lk.forward(x.clone()),
                    lv.forward(x.clone()),
                )
            },
        );
        let (lg, lu) = (lin(self, EXPERT, EXPERT_MLP), lin(self, EXPERT, EXPERT_MLP));
        let mlp = PackedGateUp::packed(lg.clone(), lu.clone(), GluActivation::GeluTanh).unwrap();
        self.pair(
            "packed_gate_up",
            format!("[{DYN}, {EXPERT}] → 2×{EXPERT_MLP}"),
            dtype,
            || mlp.forward(x.clone()).unwrap(),
            || {
                reference::glu(
                    lg.forward(x.clone()),
                    lu.forward(x.clone()),
                    GluActivation::GeluTanh,
                )
            },
        );
    }
}

fn main() {
    let (mut json, mut md, mut reps, mut iters) = (None, None, 31usize, 20usize);
    let (mut kernels, mut gemm, mut attention_only) = (true, true, false);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--json" => json = args.next(),
            "--md" => md = args.next(),
            "--reps" => reps = args.next().and_then(|s| s.parse().ok()).expect("--reps N"),
            "--iters" => iters = args.next().and_then(|s| s.parse().ok()).expect("--iters N"),
            "--only" => match args.next().as_deref() {
                Some("gemm") => kernels = false,
                Some("kernels") => gemm = false,
                Some("attention") => (gemm, attention_only) = (false, true),
                _ => panic!("--only gemm|kernels|attention"),
            },
            other => panic!("unknown argument {other}"),
        }
    }
    println!(
        "reflex-kernels microbenchmarks: warm-up 3 calls, then median of {reps} samples of {iters} calls between device syncs (µs per call, host launch overhead included)"
    );
    let mut bench = Bench {
        device: Device::cuda(0),
        rng: Rng::new(7),
        reps,
        iters,
        rows: Vec::new(),
    };
    for dtype in [DType::BF16, DType::F32] {
        if attention_only {
            if dtype == DType::BF16 {
                println!("== bf16 ==");
                bench.attention(dtype);
            }
            continue;
        }
        println!("== {} ==", dtype_name(dtype));
        // A panic (a kernel that fails to compile or launch) ends this dtype's rows, not the run.
        if kernels
            && let Err(e) =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| bench.run(dtype)))
        {
            let msg = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()));
            println!("  PANIC: {}", msg.unwrap_or_default());
        }
        if gemm
            && let Err(e) =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| bench.gemm(dtype)))
        {
            let msg = e.downcast_ref::<String>().cloned();
            println!("  PANIC in gemm: {}", msg.unwrap_or_default());
        }
    }
    let mut table = String::from(
        "| kernel | shape | dtype | fused µs | separate burn ops µs | speedup |\n|---|---|---|---|---|---|\n",
    );
    for (k, s, d, f, sep) in &bench.rows {
        table.push_str(&format!(
            "| {k} | {s} | {} | {f:.1} | {sep:.1} | {:.2}× |\n",
            dtype_name(*d),
            sep / f
        ));
    }
    println!("\n{table}");
    println!("cuBLASLt: {:?}", reflex_kernels::cublaslt_status());
    if let Some(p) = md {
        std::fs::write(p, &table).expect("write md");
    }
    if let Some(p) = json {
        let rows: Vec<serde_json::Value> = bench
            .rows
            .iter()
            .map(|(k, s, d, f, sep)| serde_json::json!({"kernel": k, "shape": s, "dtype": dtype_name(*d), "fused_us": f, "burn_ops_us": sep}))
            .collect();
        let doc = serde_json::json!({"method": format!("warm-up 3, median of {reps} samples × {iters} calls, device sync around each sample"), "rows": rows});
        std::fs::write(p, serde_json::to_string_pretty(&doc).unwrap()).expect("write json");
    }
}
