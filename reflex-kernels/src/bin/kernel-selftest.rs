//! GPU self-test of every fused kernel (run on the device; needs the `cuda` feature).
//!
//! Each kernel runs through the public API on fresh seeded random inputs, with every output it
//! allocates poisoned with NaN first (so an unwritten element fails), and is compared with
//! (a) its plain-ops reference run on the same device in f32 and (b) an f64 oracle on the host,
//! both fed the same (dtype-rounded) inputs. Errors are `‖got − want‖₂ / ‖want‖₂`. Tolerances:
//! f32 1e-5, bf16 1e-2; 2e-3 in f32 where burn's matmul is part of the computation (its f32
//! path may run on TF32 tensor cores). Prints a table, writes JSON, exits non-zero on failure.
//!
//! Usage: `kernel-selftest [--seed N] [--json PATH] [--quick] [--only GROUP[,GROUP…]] [--dtype f32|bf16]
//! [--device cuda|cpu]` (groups: rms_norm, adaptive, layer_norm, glu, activation, residual, rope,
//! merge, attention, packed, gemm, prefetch, mlp; `--quick` drops the largest shapes; `--device cpu`, with the
//! `cubecl-cpu` feature, runs everything on cubecl's CPU runtime through burn's cubecl backend)

mod shared;

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_kernels::oracle::{self, Rng, widen};
use reflex_kernels::{GatherPlan, GluActivation, PackedGateUp, PackedQkv, reference};
use shared::*;

/// One comparison.
struct Check {
    kernel: &'static str,
    case: String,
    dtype: DType,
    vs_ref: (f64, f64),
    vs_f64: (f64, f64),
    tol: f64,
}

impl Check {
    fn pass(&self) -> bool {
        self.vs_ref.0 < self.tol && self.vs_f64.0 < self.tol
    }
}

fn tol(dtype: DType, matmul: bool) -> f64 {
    match (dtype, matmul) {
        (DType::F32, false) => 1e-5,
        (DType::F32, true) => 2e-3,
        _ => 1e-2,
    }
}

struct Suite {
    device: Device,
    rng: Rng,
    checks: Vec<Check>,
    quick: bool,
}

impl Suite {
    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        kernel: &'static str,
        case: String,
        dtype: DType,
        got: &[f64],
        reference: &[f64],
        want: &[f64],
        matmul: bool,
    ) {
        self.record_tol(
            kernel,
            case,
            dtype,
            got,
            reference,
            want,
            tol(dtype, matmul),
        );
    }

    /// [`Suite::record`] with an explicit tolerance.
    #[allow(clippy::too_many_arguments)]
    fn record_tol(
        &mut self,
        kernel: &'static str,
        case: String,
        dtype: DType,
        got: &[f64],
        reference: &[f64],
        want: &[f64],
        tol: f64,
    ) {
        let c = Check {
            kernel,
            case,
            dtype,
            vs_ref: oracle::errors(got, reference),
            vs_f64: oracle::errors(got, want),
            tol,
        };
        println!(
            "  {:<20} {:<34} {:<5} ref {:.2e}  f64 {:.2e} (max {:.2e})  {}",
            c.kernel,
            c.case,
            shared::dtype_name(c.dtype),
            c.vs_ref.0,
            c.vs_f64.0,
            c.vs_f64.1,
            if c.pass() { "ok" } else { "FAIL" }
        );
        self.checks.push(c);
    }

    fn rms_norm(&mut self, dtype: DType) {
        let mut cases = vec![
            (DYN, EXPERT, true),
            (816, VLM, true),
            (7, 1000, true),
            (3, 13, true),
            (DYN, 960, false),
            (5, 13, false),
        ];
        if self.quick {
            cases.retain(|c| c.0 * c.1 < 1 << 20);
        }
        for (rows, d, unit_offset) in cases {
            let dev = self.device.clone();
            let (x, xv) = normal(&mut self.rng, [rows, d], 3.0, &dev, dtype);
            let (w, wv) = normal(&mut self.rng, [d], 0.3, &dev, dtype);
            let got = host(reflex_kernels::rms_norm(x, w, 1e-6, unit_offset).unwrap());
            let r = host(reference::rms_norm(
                f32_tensor(&xv, [rows, d], &dev),
                f32_tensor(&wv, [d], &dev),
                1e-6,
                unit_offset,
            ));
            let want = oracle::rms_norm(&widen(&xv), &widen(&wv), d, 1e-6, unit_offset);
            let name = if unit_offset {
                "rms_norm(gemma)"
            } else {
                "rms_norm(llama)"
            };
            self.record(
                name,
                format!("[{rows}, {d}]"),
                dtype,
                &got,
                &r,
                &want,
                false,
            );
            // The residual add fused in front: `x + y` (rounded) and its norm.
            let (x, xv) = normal(&mut self.rng, [rows, d], 3.0, &dev, dtype);
            let (y, yv) = normal(&mut self.rng, [rows, d], 1.0, &dev, dtype);
            let (w, wv) = normal(&mut self.rng, [d], 0.3, &dev, dtype);
            let (sum, normed) =
                reflex_kernels::residual_rms_norm(x, y, w, 1e-6, unit_offset).unwrap();
            let sv = round_to(
                &xv.iter().zip(&yv).map(|(a, b)| a + b).collect::<Vec<_>>(),
                dtype,
            );
            let rs = reference::gated_residual(
                f32_tensor(&xv, [rows, d], &dev),
                f32_tensor(&yv, [rows, d], &dev),
                None,
            );
            let rn = host(reference::rms_norm(
                f32_tensor(&sv, [rows, d], &dev),
                f32_tensor(&wv, [d], &dev),
                1e-6,
                unit_offset,
            ));
            let want_n = oracle::rms_norm(&widen(&sv), &widen(&wv), d, 1e-6, unit_offset);
            let case = format!("[{rows}, {d}] unit_offset {unit_offset}");
            let want_s = widen(&sv);
            self.record(
                "residual_rms_norm.sum",
                case.clone(),
                dtype,
                &host(sum),
                &host(rs),
                &want_s,
                false,
            );
            self.record(
                "residual_rms_norm",
                case,
                dtype,
                &host(normed),
                &rn,
                &want_n,
                false,
            );
        }
    }

    fn adaptive(&mut self, dtype: DType) {
        for (b, t, d, cb) in [(1usize, DYN, EXPERT, 1usize), (2, 3, 13, 2)] {
            let dev = self.device.clone();
            let (x, xv) = normal(&mut self.rng, [b, t, d], 2.0, &dev, dtype);
            let (m, mv) = normal(&mut self.rng, [cb, 3 * d], 0.5, &dev, dtype);
            let got = host(
                reflex_kernels::adaptive_norm(
                    x,
                    m.clone().narrow(1, 0, d),
                    m.narrow(1, d, d),
                    1e-6,
                )
                .unwrap(),
            );
            let mt = f32_tensor(&mv, [cb, 3 * d], &dev);
            let r = host(reference::adaptive_norm(
                f32_tensor(&xv, [b, t, d], &dev),
                mt.clone().narrow(1, 0, d),
                mt.narrow(1, d, d),
                1e-6,
            ));
            let pick = |o: usize| -> Vec<f64> {
                widen(&mv)
                    .chunks(3 * d)
                    .flat_map(|r| r[o..o + d].to_vec())
                    .collect()
            };
            let want = oracle::adaptive_norm(&widen(&xv), &pick(0), &pick(d), t, d, 1e-6);
            self.record(
                "adaptive_norm",
                format!("[{b}, {t}, {d}] mod views"),
                dtype,
                &got,
                &r,
                &want,
                false,
            );
            // The gated residual fused in front (Pi0.5's expert): `x + y·gate`, then the norm
            // under the same modulation.
            let (x, xv) = normal(&mut self.rng, [b, t, d], 2.0, &dev, dtype);
            let (y, yv) = normal(&mut self.rng, [b, t, d], 1.0, &dev, dtype);
            let (g, gv) = normal(&mut self.rng, [cb, 1, d], 0.5, &dev, dtype);
            let (sum, out, _) = reflex_kernels::residual_adaptive_norm(
                x,
                y,
                g,
                &m_dev(&mv, cb, d, &dev, dtype),
                1e-6,
            )
            .unwrap();
            let sv: Vec<f32> = round_to(
                &(0..b * t * d)
                    .map(|i| {
                        let gi = (i / (t * d)) % cb * d + i % d;
                        xv[i] + round_to(&[yv[i] * gv[gi]], dtype)[0]
                    })
                    .collect::<Vec<_>>(),
                dtype,
            );
            let rs = reference::gated_residual(
                f32_tensor(&xv, [b, t, d], &dev),
                f32_tensor(&yv, [b, t, d], &dev),
                Some(f32_tensor(&gv, [cb, 1, d], &dev)),
            );
            let rn = host(reference::adaptive_norm(
                f32_tensor(&sv, [b, t, d], &dev),
                mt_narrow(&mv, cb, d, 0, &dev),
                mt_narrow(&mv, cb, d, d, &dev),
                1e-6,
            ));
            let want_n = oracle::adaptive_norm(&widen(&sv), &pick(0), &pick(d), t, d, 1e-6);
            let case = format!("[{b}, {t}, {d}] gate rows {cb}");
            self.record(
                "residual_adaptive.sum",
                case.clone(),
                dtype,
                &host(sum),
                &host(rs),
                &widen(&sv),
                false,
            );
            self.record(
                "residual_adaptive",
                case,
                dtype,
                &host(out),
                &rn,
                &want_n,
                false,
            );
        }
        for (b, t, d, c, cb) in [(1usize, DYN, EXPERT, EXPERT, 1usize), (2, 5, 24, 17, 2)] {
            let dev = self.device.clone();
            let (x, xv) = normal(&mut self.rng, [b, t, d], 2.0, &dev, dtype);
            let (cond, cv) = normal(&mut self.rng, [cb, c], 1.0, &dev, dtype);
            let (w, wv) = normal(&mut self.rng, [c, 3 * d], 0.03, &dev, dtype);
            let (bias, bv) = normal(&mut self.rng, [3 * d], 0.1, &dev, dtype);
            let (out, gate) =
                reflex_kernels::fused_adaptive_norm(x, cond, w, Some(bias), 1e-6).unwrap();
            let (ro, rg) = reference::fused_adaptive_norm(
                f32_tensor(&xv, [b, t, d], &dev),
                f32_tensor(&cv, [cb, c], &dev),
                f32_tensor(&wv, [c, 3 * d], &dev),
                Some(f32_tensor(&bv, [3 * d], &dev)),
                1e-6,
            );
            let m = oracle::linear(&widen(&cv), &widen(&wv), Some(&widen(&bv)), c, 3 * d);
            let pick = |o: usize| -> Vec<f64> {
                m.chunks(3 * d).flat_map(|r| r[o..o + d].to_vec()).collect()
            };
            let want = oracle::adaptive_norm(&widen(&xv), &pick(0), &pick(d), t, d, 1e-6);
            // The reference's modulation is a burn matmul.
            self.record(
                "fused_adaln.out",
                format!("[{b}, {t}, {d}] cond {c}"),
                dtype,
                &host(out),
                &host(ro),
                &want,
                true,
            );
            self.record(
                "fused_adaln.gate",
                format!("[{cb}, 1, {d}]"),
                dtype,
                &host(gate),
                &host(rg),
                &pick(2 * d),
                true,
            );
        }
    }

    /// SigLIP's LayerNorms (Pi0's `[512, 1152]`, SmolVLA's `[1024, 768]`), gamma around 1 and a
    /// beta; a column view of a wider buffer (read in place); rows of mean 100 against a spread
    /// of 1 (f32: the unit tests' 1.5e-4, which a one-pass variance misses); a ragged width
    /// without beta. Every case is small, `--quick` keeps them all.
    fn layer_norm(&mut self, dtype: DType) {
        // (rows, d, row mean, beta, column view)
        let cases = [
            (IMAGE_TOKENS, SIGLIP, 0.0, true, false),
            (SMOLVLA_PATCHES, SMOLVLA_SIGLIP, 0.0, true, false),
            (IMAGE_TOKENS, SIGLIP, 0.0, true, true),
            (IMAGE_TOKENS, SIGLIP, 100.0, true, false),
            (5, 13, 0.0, false, false),
        ];
        for (rows, d, mean, with_beta, view) in cases {
            let dev = self.device.clone();
            // A view starts 8 columns into rows of d + 16: 16-byte aligned for bf16 and f32.
            let (pad, off) = if view { (16, 8) } else { (0, 0) };
            let (wide, wv) = normal_around(&mut self.rng, [rows, d + pad], mean, 1.0, &dev, dtype);
            let x = wide.narrow(1, off, d);
            let xv: Vec<f32> = wv
                .chunks(d + pad)
                .flat_map(|r| r[off..off + d].to_vec())
                .collect();
            let (g, gv) = normal_around(&mut self.rng, [d], 1.0, 0.3, &dev, dtype);
            let (b, bv) = normal(&mut self.rng, [d], 0.5, &dev, dtype);
            let beta = with_beta.then_some(b);
            let got = host(reflex_kernels::layer_norm(x, g, beta, 1e-6).unwrap());
            let r = host(reference::layer_norm(
                f32_tensor(&xv, [rows, d], &dev),
                f32_tensor(&gv, [d], &dev),
                with_beta.then(|| f32_tensor(&bv, [d], &dev)),
                1e-6,
            ));
            let bw = widen(&bv);
            let want = oracle::layer_norm(
                &widen(&xv),
                &widen(&gv),
                with_beta.then_some(&bw[..]),
                d,
                1e-6,
            );
            let mut case = format!("[{rows}, {d}]");
            if view {
                case += &format!(" view of [{rows}, {}]", d + pad);
            }
            if mean != 0.0 {
                case += &format!(" mean {mean}");
            }
            if !with_beta {
                case += " no beta";
            }
            let tol = match dtype {
                DType::F32 if mean != 0.0 => 1.5e-4,
                _ => tol(dtype, false),
            };
            self.record_tol("layer_norm", case, dtype, &got, &r, &want, tol);
        }
    }

    /// SigLIP's MLP activation on fc1's output (Pi0's `[512, 4304]`, SmolVLA's `[1024, 3072]`),
    /// tanh GELU and SiLU, plus a ragged column view. A few MB each: `--quick` keeps them all.
    fn activation(&mut self, dtype: DType) {
        let cases = [
            (IMAGE_TOKENS, SIGLIP_MLP, false),
            (SMOLVLA_PATCHES, SMOLVLA_SIGLIP_MLP, false),
            (5, 13, true),
        ];
        for (rows, m, view) in cases {
            for act in [GluActivation::GeluTanh, GluActivation::Silu] {
                let dev = self.device.clone();
                // The view is the right half of rows of 2m (odd m: vector width 1).
                let (wide_m, off) = if view { (2 * m, m) } else { (m, 0) };
                let (wide, wv) = normal(&mut self.rng, [rows, wide_m], 2.5, &dev, dtype);
                let xv: Vec<f32> = wv
                    .chunks(wide_m)
                    .flat_map(|r| r[off..off + m].to_vec())
                    .collect();
                let got = host(reflex_kernels::activation(wide.narrow(1, off, m), act).unwrap());
                let r = host(reference::activation(f32_tensor(&xv, [rows, m], &dev), act));
                let want = oracle::activation(&widen(&xv), act);
                let name = match act {
                    GluActivation::GeluTanh => "activation(gelu_tanh)",
                    GluActivation::Silu => "activation(silu)",
                };
                let case = if view {
                    format!("[{rows}, {m}] view of [{rows}, {wide_m}]")
                } else {
                    format!("[{rows}, {m}]")
                };
                self.record(name, case, dtype, &got, &r, &want, false);
            }
        }
    }

    fn glu(&mut self, dtype: DType) {
        let mut cases = vec![
            (DYN, EXPERT_MLP, GluActivation::GeluTanh),
            (DYN, EXPERT_MLP, GluActivation::Silu),
            (FRAME, VLM_MLP, GluActivation::GeluTanh),
            (5, 13, GluActivation::GeluTanh),
            (5, 13, GluActivation::Silu),
        ];
        if self.quick {
            cases.retain(|c| c.0 * c.1 < 1 << 20);
        }
        for (rows, m, act) in cases {
            let dev = self.device.clone();
            // gate | up packed side by side, as PackedGateUp's matmul writes them.
            let (both, bv) = normal(&mut self.rng, [rows, 2 * m], 2.0, &dev, dtype);
            let got = host(
                reflex_kernels::glu(both.clone().narrow(1, 0, m), both.narrow(1, m, m), act)
                    .unwrap(),
            );
            let bt = f32_tensor(&bv, [rows, 2 * m], &dev);
            let r = host(reference::glu(
                bt.clone().narrow(1, 0, m),
                bt.narrow(1, m, m),
                act,
            ));
            let g: Vec<f64> = widen(&bv)
                .chunks(2 * m)
                .flat_map(|r| r[..m].to_vec())
                .collect();
            let u: Vec<f64> = widen(&bv)
                .chunks(2 * m)
                .flat_map(|r| r[m..].to_vec())
                .collect();
            let name = match act {
                GluActivation::GeluTanh => "glu(geglu_tanh)",
                GluActivation::Silu => "glu(swiglu)",
            };
            self.record(
                name,
                format!("[{rows}, {m}] packed views"),
                dtype,
                &got,
                &r,
                &oracle::glu(&g, &u, act),
                false,
            );
        }
    }

    fn residual(&mut self, dtype: DType) {
        for (shape, g_rows) in [
            ([1usize, DYN, EXPERT], 1usize),
            ([1, FRAME, VLM], 0),
            ([3, 5, 13], 3),
        ] {
            let dev = self.device.clone();
            let (x, xv) = normal(&mut self.rng, shape, 1.0, &dev, dtype);
            let (y, yv) = normal(&mut self.rng, shape, 1.0, &dev, dtype);
            let d = shape[2];
            let (g, gv) = normal(&mut self.rng, [g_rows.max(1), 1, d], 0.5, &dev, dtype);
            let gate = (g_rows > 0).then_some(g);
            let got = host(reflex_kernels::gated_residual(x, y, gate).unwrap());
            let rg = (g_rows > 0).then(|| f32_tensor(&gv, [g_rows, 1, d], &dev));
            let r = host(reference::gated_residual(
                f32_tensor(&xv, shape, &dev),
                f32_tensor(&yv, shape, &dev),
                rg,
            ));
            let gw = widen(&gv);
            let want = oracle::gated_residual(
                &widen(&xv),
                &widen(&yv),
                (g_rows > 0).then_some(&gw[..]),
                d,
            );
            self.record(
                "gated_residual",
                format!("{shape:?} gate rows {g_rows}"),
                dtype,
                &got,
                &r,
                &want,
                false,
            );
        }
    }

    /// RoPE rows `[rows, hd/2]` computed in f32 as reflex-cache's table does.
    fn cos_sin(
        &self,
        positions: &[usize],
        hd: usize,
    ) -> (Tensor<2>, Tensor<2>, Vec<f64>, Vec<f64>) {
        let half = hd / 2;
        let ts: Vec<f32> = (0..half)
            .map(|i| 10000f32.powf((2.0 / hd as f32) * i as f32))
            .collect();
        let (mut c, mut s) = (Vec::new(), Vec::new());
        for &p in positions {
            for t in &ts {
                let a = p as f32 / t;
                c.push(a.cos());
                s.push(a.sin());
            }
        }
        let n = positions.len();
        (
            f32_tensor(&c, [n, half], &self.device),
            f32_tensor(&s, [n, half], &self.device),
            widen(&c),
            widen(&s),
        )
    }

    fn rope(&mut self, dtype: DType) {
        let dev = self.device.clone();
        // Q and K views of a packed QKV output [DYN, H + 2, hd], rotated at D's positions.
        let (qkv, qv) = normal(
            &mut self.rng,
            [DYN, HEADS + 2 * KV_HEADS, HEAD_DIM],
            1.0,
            &dev,
            dtype,
        );
        let positions: Vec<usize> = (4 * FRAME..4 * FRAME + DYN).collect();
        let (cos, sin, c64, s64) = self.cos_sin(&positions, HEAD_DIM);
        let qf = f32_tensor(&qv, [DYN, HEADS + 2, HEAD_DIM], &dev);
        for (name, start, heads) in [("q view", 0, HEADS), ("k view", HEADS, KV_HEADS)] {
            let got = host(
                reflex_kernels::rope(qkv.clone().narrow(1, start, heads), &cos, &sin).unwrap(),
            );
            let r = host(reference::rotate_half(
                qf.clone().narrow(1, start, heads),
                &cos,
                &sin,
            ));
            let dense: Vec<f64> = widen(&qv)
                .chunks((HEADS + 2) * HEAD_DIM)
                .flat_map(|row| row[start * HEAD_DIM..(start + heads) * HEAD_DIM].to_vec())
                .collect();
            let want = oracle::rope(&dense, &c64, &s64, DYN, heads, HEAD_DIM);
            self.record(
                "rope",
                format!("[{DYN}, {heads}, {HEAD_DIM}] {name}"),
                dtype,
                &got,
                &r,
                &want,
                false,
            );
        }
        let (x, xv) = normal(&mut self.rng, [2, 5, 3, 12], 1.0, &dev, dtype);
        let (cos, sin, c64, s64) = self.cos_sin(&[0, 1, 9, 9, 100], 12);
        let got = host(reflex_kernels::rope(x, &cos, &sin).unwrap());
        let r = host(reference::rotate_half(
            f32_tensor(&xv, [2, 5, 3, 12], &dev),
            &cos,
            &sin,
        ));
        let want = oracle::rope(&widen(&xv), &c64, &s64, 5, 3, 12);
        self.record(
            "rope",
            "[2, 5, 3, 12]".into(),
            dtype,
            &got,
            &r,
            &want,
            false,
        );
    }

    fn merge(&mut self, dtype: DType) {
        // (frames, frame rows, kv heads, hd, ring slot order, dst start, ring as strided views):
        // the last is the denoising loop's write of D, K and V read from the packed QKV output.
        let cases: [MergeCase; 3] = [
            (4, FRAME, KV_HEADS, HEAD_DIM, vec![1, 2, 3, 0], 0, false),
            (3, 3, 2, 12, vec![2, 0, 1], 2, false),
            (1, DYN, KV_HEADS, HEAD_DIM, vec![0], FRAME, true),
        ];
        for (n, f, kvh, hd, slots, dst, packed) in cases {
            let dev = self.device.clone();
            let ring_rows = n * f;
            let merged_rows = dst + n * f + DYN;
            let row = kvh * hd;
            let (ring_k, rk) = normal(&mut self.rng, [ring_rows, kvh, hd], 1.0, &dev, dtype);
            let (ring_v, rv) = normal(&mut self.rng, [ring_rows, kvh, hd], 1.0, &dev, dtype);
            let (ring_k, ring_v, q, qv_host) = if packed {
                // [rows, 8·hd | K | V], viewed back as Q, K and V (no copies).
                let (q, qv) = normal(&mut self.rng, [ring_rows, 8 * hd], 1.0, &dev, dtype);
                let all = Tensor::cat(
                    vec![
                        q,
                        ring_k.reshape([ring_rows, row]),
                        ring_v.reshape([ring_rows, row]),
                    ],
                    1,
                );
                let view = |at: usize, w: usize, h: usize| {
                    all.clone().narrow(1, at, w).reshape([ring_rows, h, hd])
                };
                (
                    view(8 * hd, row, kvh),
                    view(8 * hd + row, row, kvh),
                    Some(view(0, 8 * hd, 8)),
                    qv,
                )
            } else {
                (ring_k, ring_v, None, Vec::new())
            };
            let src: Vec<usize> = slots.iter().flat_map(|s| s * f..(s + 1) * f).collect();
            // Poison the plan's rows of the merged buffer; the others must stay as they were.
            let mut init = round_to(&self.rng.normals(merged_rows * row, 1.0), dtype);
            init[dst * row..(dst + src.len()) * row]
                .iter_mut()
                .for_each(|v| *v = f32::NAN);
            // Two separate buffers (a cast to the same dtype would alias them).
            let mk =
                Tensor::<3>::from_data(TensorData::new(init.clone(), [merged_rows, kvh, hd]), &dev)
                    .cast(dtype);
            let mv =
                Tensor::<3>::from_data(TensorData::new(init.clone(), [merged_rows, kvh, hd]), &dev)
                    .cast(dtype);
            let positions: Vec<usize> = (dst..dst + src.len()).collect();
            let (cos, sin, c64, s64) = self.cos_sin(&positions, hd);
            // A merge zeroes `D` (the rows after the window) in the same launch; the loop's `D`
            // write (packed) zeroes nothing.
            let zeroed = if packed {
                0..0
            } else {
                dst + src.len()..merged_rows
            };
            let plan = GatherPlan::new(src.clone(), dst, cos.clone(), sin.clone())
                .unwrap()
                .with_zeroed(zeroed.clone());
            // Fresh buffers for the query variant (the gather below writes `mk`, `mv` in place).
            let copies = q
                .as_ref()
                .map(|_| (mk.clone().add_scalar(0.0), mv.clone().add_scalar(0.0)));
            let (gk, gv) = reflex_kernels::merge_gather(mk, mv, &ring_k, &ring_v, &plan).unwrap();
            let (gk, gv) = (host(gk), host(gv));
            let span = dst * row..(dst + src.len()) * row;
            if let (Some(q), Some((mk, mv))) = (q, copies) {
                // The loop's write with its queries rotated in the same launch: K and V the
                // gather's bits; Q the RoPE kernel's values (NVRTC may contract the rotation into
                // FMAs differently in the two kernels: one bf16 rounding apart, H100 2026-12-14).
                let (qk, qv, qq) =
                    reflex_kernels::merge_gather_query(mk, mv, &ring_k, &ring_v, q.clone(), &plan)
                        .unwrap();
                let roped = host(reflex_kernels::rope(q, &cos, &sin).unwrap());
                let want_q = oracle::rope(&widen(&qv_host), &c64, &s64, src.len(), 8, hd);
                let case = format!("{} rows, 8 heads + kv {kvh}×{hd}", src.len());
                self.record(
                    "merge_query.q",
                    format!("{case} ≈ rope kernel"),
                    dtype,
                    &host(qq),
                    &roped,
                    &want_q,
                    false,
                );
                let case = format!("{case}, bits");
                for (what, got, want) in [
                    ("merge_query.k", host(qk), gk.clone()),
                    ("merge_query.v", host(qv), gv.clone()),
                ] {
                    self.record_tol(
                        what,
                        case.clone(),
                        dtype,
                        &got,
                        &want,
                        &want,
                        f64::MIN_POSITIVE,
                    );
                }
            }
            let f32_init = || {
                Tensor::<3>::from_data(TensorData::new(init.clone(), [merged_rows, kvh, hd]), &dev)
            };
            let (rk_t, rv_t) = reference::merge_gather(
                f32_init(),
                f32_init(),
                &f32_tensor(&rk, [ring_rows, kvh, hd], &dev),
                &f32_tensor(&rv, [ring_rows, kvh, hd], &dev),
                &plan,
            );
            let (rk_h, rv_h) = (host(rk_t), host(rv_t));
            let gathered = |v: &[f32]| -> Vec<f64> {
                src.iter()
                    .flat_map(|&r| widen(&v[r * row..(r + 1) * row]))
                    .collect()
            };
            let want_k = oracle::rope(&gathered(&rk), &c64, &s64, src.len(), kvh, hd);
            let want_v = gathered(&rv);
            let case = format!("{n}×{f} rows, kv {kvh}×{hd}, slots {slots:?}, packed {packed}");
            self.record(
                "merge_gather.k",
                case.clone(),
                dtype,
                &gk[span.clone()],
                &rk_h[span.clone()],
                &want_k,
                false,
            );
            self.record(
                "merge_gather.v",
                case.clone(),
                dtype,
                &gv[span.clone()],
                &rv_h[span.clone()],
                &want_v,
                false,
            );
            // The zeroed rows: exactly zero, in K and V.
            if !zeroed.is_empty() {
                let z = zeroed.start * row..zeroed.end * row;
                let got: Vec<f64> = gk[z.clone()]
                    .iter()
                    .chain(&gv[z.clone()])
                    .copied()
                    .collect();
                let zeros = vec![0.0; got.len()];
                self.record_tol(
                    "merge_gather.zero",
                    case.clone(),
                    dtype,
                    &got,
                    &zeros,
                    &zeros,
                    f64::MIN_POSITIVE,
                );
            }
            // Rows outside the plan and the zeroed rows: untouched (compared as values; NaN
            // nowhere there).
            let kept = |v: &[f64], init: &[f64]| -> (Vec<f64>, Vec<f64>) {
                (0..merged_rows)
                    .filter(|r| !(dst..dst + src.len()).contains(r) && !zeroed.contains(r))
                    .flat_map(|r| (r * row..(r + 1) * row).map(|i| (v[i], init[i])))
                    .unzip()
            };
            let (outside, init_out) = kept(&gk, &widen(&init));
            self.record(
                "merge_gather.rest",
                case,
                dtype,
                &outside,
                &init_out,
                &init_out,
                false,
            );
        }
    }

    fn attention(&mut self, dtype: DType) {
        let mut frames = vec![1usize, 4, 10];
        if self.quick {
            // The two layouts the bench times: one frame and a full window.
            frames.remove(1);
        }
        for n in frames {
            let dev = self.device.clone();
            let tk = n * FRAME + DYN;
            // Q a view of a packed QKV output; K/V the active rows of a merged buffer.
            let (qkv, qv) = normal(
                &mut self.rng,
                [1, DYN, HEADS + 2, HEAD_DIM],
                1.0,
                &dev,
                dtype,
            );
            let q = qkv.narrow(2, 0, HEADS);
            let (k, kv) = normal(
                &mut self.rng,
                [1, tk + 7, KV_HEADS, HEAD_DIM],
                1.0,
                &dev,
                dtype,
            );
            let (v, vv) = normal(
                &mut self.rng,
                [1, tk + 7, KV_HEADS, HEAD_DIM],
                1.0,
                &dev,
                dtype,
            );
            let (k, v) = (k.narrow(1, 0, tk), v.narrow(1, 0, tk));
            let allow = pi0_allow(n, 6);
            let mask = mask_tensor(&allow, DYN, tk, &dev);
            let got = host(
                reflex_kernels::dynamic_attention(q.clone(), k.clone(), v.clone(), Some(&mask))
                    .unwrap(),
            );
            // The same mask laid out once for many calls (what the loop's plan holds).
            let prepared = reflex_kernels::attention_mask(mask.clone());
            let got_prepared = host(
                reflex_kernels::dynamic_attention(q.clone(), k.clone(), v.clone(), Some(&prepared))
                    .unwrap(),
            );
            // The kernel's variants: split partials in the operand type
            // (`set_attention_partials_16bit`), the scores in four mma chains
            // (`set_attention_s_chains4`).
            let variant = |part16: bool, chains4: bool, db: bool| {
                attention_variant(part16, chains4, db, || {
                    reflex_kernels::dynamic_attention(
                        q.clone(),
                        k.clone(),
                        v.clone(),
                        Some(&prepared),
                    )
                    .map(host)
                })
                .unwrap()
            };
            // Each switch on, then off, with the others at their defaults: `(on, off)`.
            let on_off = |get: fn() -> bool, set: fn(bool), db: bool| {
                (
                    with_switch(get, set, true, || variant(true, false, db)),
                    with_switch(get, set, false, || variant(true, false, db)),
                )
            };
            use reflex_kernels as rk;
            let (lanes, one_lane) = on_off(
                rk::attention_combine_lanes,
                rk::set_attention_combine_lanes,
                true,
            );
            // V's columns over two CTAs per row block (`set_attention_head_split`), the planner
            // aiming at `ctas` resident CTAs per SM.
            let head_split = |on: bool, ctas: usize| {
                with_switch(
                    rk::attention_ctas_per_sm,
                    rk::set_attention_ctas_per_sm,
                    ctas,
                    || {
                        with_switch(
                            rk::attention_head_split,
                            rk::set_attention_head_split,
                            on,
                            || variant(true, false, true),
                        )
                    },
                )
            };
            let ctas = rk::attention_ctas_per_sm();
            let variants = [
                (
                    "single-buffered, f32 partials",
                    variant(false, false, false),
                ),
                (
                    "single-buffered, 16-bit partials",
                    variant(true, false, false),
                ),
                (
                    "single-buffered, four S chains",
                    variant(false, true, false),
                ),
                ("double-buffered, f32 partials", variant(false, false, true)),
                ("combine over lanes", lanes),
                ("combine, one lane", one_lane),
                ("double-buffered, head split", head_split(true, ctas)),
                (
                    "double-buffered, head split, 3 CTAs/SM",
                    head_split(true, 3),
                ),
            ];
            // K and V prefetched into L2 (`set_attention_kv_prefetch`): a hint; the mask loaded
            // a tile ahead (`set_attention_mask_lookahead`, on by default) and the next tile's
            // copies issued before S (`set_attention_kv_early`): the same values. So the same
            // bits with each as without, on both kernels; and V's columns over two CTAs.
            let prefetched = [
                (
                    "double-buffered: K/V prefetch",
                    on_off(
                        rk::attention_kv_prefetch,
                        rk::set_attention_kv_prefetch,
                        true,
                    ),
                ),
                (
                    "single-buffered: K/V prefetch",
                    on_off(
                        rk::attention_kv_prefetch,
                        rk::set_attention_kv_prefetch,
                        false,
                    ),
                ),
                (
                    "double-buffered: mask lookahead",
                    on_off(
                        rk::attention_mask_lookahead,
                        rk::set_attention_mask_lookahead,
                        true,
                    ),
                ),
                (
                    "single-buffered: mask lookahead",
                    on_off(
                        rk::attention_mask_lookahead,
                        rk::set_attention_mask_lookahead,
                        false,
                    ),
                ),
                (
                    "double-buffered: early K/V copies",
                    on_off(rk::attention_kv_early, rk::set_attention_kv_early, true),
                ),
                // At twice the slots the split plan halves back to the default's own key
                // splits (tc_plan's tests), so the same bits as one CTA per row block.
                (
                    "double-buffered: head split at twice the slots",
                    (head_split(true, 2 * ctas), head_split(false, ctas)),
                ),
            ];
            let qd: Vec<f32> = qv
                .chunks((HEADS + 2) * HEAD_DIM)
                .flat_map(|r| r[..HEADS * HEAD_DIM].to_vec())
                .collect();
            let kd = &kv[..tk * HEAD_DIM];
            let vd = &vv[..tk * HEAD_DIM];
            let r = host(reference::attention(
                f32_tensor(&qd, [1, DYN, HEADS, HEAD_DIM], &dev),
                f32_tensor(kd, [1, tk, 1, HEAD_DIM], &dev),
                f32_tensor(vd, [1, tk, 1, HEAD_DIM], &dev),
                Some(&mask),
            ));
            let want = oracle::attention(
                &widen(&qd),
                &widen(kd),
                &widen(vd),
                Some(&allow),
                [1, DYN, tk, HEADS, 1, HEAD_DIM],
            );
            self.record(
                "dynamic_attention",
                format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] over {tk} keys"),
                dtype,
                &got,
                &r,
                &want,
                true,
            );
            self.record(
                "dynamic_attention",
                format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] over {tk} keys, attention_mask"),
                dtype,
                &got_prepared,
                &r,
                &want,
                true,
            );
            for (label, got) in &variants {
                self.record(
                    "dynamic_attention",
                    format!("q [1, {DYN}, {HEADS}, {HEAD_DIM}] over {tk} keys, {label}"),
                    dtype,
                    got,
                    &r,
                    &want,
                    true,
                );
            }
            for (label, (got, plain)) in &prefetched {
                self.record_tol(
                    "dynamic_attention",
                    format!("{tk} keys, {label} bits"),
                    dtype,
                    got,
                    plain,
                    plain,
                    f64::MIN_POSITIVE,
                );
            }
        }
        // Odd cases: GQA, per-batch masks with an empty row, hd 64, 128 and 72, no mask, and the
        // prefix shapes.
        for (b, tq, tk, h, kvh, hd, masked) in [
            (2usize, 3usize, 37usize, 4usize, 2usize, 64usize, true),
            (1, 5, 300, 4, 1, 128, false),
            // SigLIP's encoder: two images, 16 heads of 72 (padded to 128 by the mma kernel).
            (2, 256, 256, 16, 16, 72, false),
            // The VLM's prefix: 560 tokens over themselves.
            (1, 560, 560, 8, 1, 256, true),
        ] {
            let dev = self.device.clone();
            let (q, qv) = normal(&mut self.rng, [b, tq, h, hd], 1.0, &dev, dtype);
            let (k, kv) = normal(&mut self.rng, [b, tk, kvh, hd], 1.0, &dev, dtype);
            let (v, vv) = normal(&mut self.rng, [b, tk, kvh, hd], 1.0, &dev, dtype);
            let mut allow = self.rng.bools(b * tq * tk, 0.6);
            allow[..tk].iter_mut().for_each(|a| *a = false);
            let out_mask: Vec<bool> = allow.iter().map(|a| !a).collect();
            let mask =
                Tensor::<4, Bool>::from_data(TensorData::new(out_mask, [b, 1, tq, tk]), &dev);
            let m = masked.then_some(&mask);
            // The single-buffered kernel too (the default, double-buffered, takes head dims that
            // pad to 128 or more).
            let got_sb = attention_variant(true, false, false, || {
                reflex_kernels::dynamic_attention(q.clone(), k.clone(), v.clone(), m).map(host)
            })
            .unwrap();
            let got = host(reflex_kernels::dynamic_attention(q, k, v, m).unwrap());
            let r = host(reference::attention(
                f32_tensor(&qv, [b, tq, h, hd], &dev),
                f32_tensor(&kv, [b, tk, kvh, hd], &dev),
                f32_tensor(&vv, [b, tk, kvh, hd], &dev),
                m,
            ));
            let want = oracle::attention(
                &widen(&qv),
                &widen(&kv),
                &widen(&vv),
                masked.then_some(&allow[..]),
                [b, tq, tk, h, kvh, hd],
            );
            self.record(
                "dynamic_attention",
                format!("[{b}, {tq}, {h}/{kvh}, {hd}] {tk} keys mask {masked}"),
                dtype,
                &got,
                &r,
                &want,
                true,
            );
            self.record(
                "dynamic_attention",
                format!("[{b}, {tq}, {h}/{kvh}, {hd}] {tk} keys mask {masked}, single-buffered"),
                dtype,
                &got_sb,
                &r,
                &want,
                true,
            );
        }
    }

    /// [`reflex_kernels::prefetch_l2`] changes nothing: the expert's QKV projection gives the
    /// same bits after its weight (and four more tensors: two launches, one of them a strided
    /// view, which is skipped) was prefetched, and the prefetched tensors read back unchanged.
    fn prefetch(&mut self, dtype: DType) {
        let dev = self.device.clone();
        let qkv = (HEADS + 2 * KV_HEADS) * HEAD_DIM;
        let (x, _) = normal(&mut self.rng, [DYN, EXPERT], 1.0, &dev, dtype);
        let (lin, wv) = self.linear(EXPERT, qkv, dtype);
        let (o, ov) = normal(&mut self.rng, [HEADS * HEAD_DIM, EXPERT], 0.03, &dev, dtype);
        let (gu, _) = normal(&mut self.rng, [EXPERT, 2 * EXPERT_MLP], 0.03, &dev, dtype);
        let (down, _) = normal(&mut self.rng, [EXPERT_MLP, EXPERT], 0.03, &dev, dtype);
        let before = host(reflex_kernels::linear(&lin, x.clone()));
        reflex_kernels::prefetch_l2(&[
            lin.weight.val(),
            o.clone(),
            gu.clone(),
            down,
            gu.narrow(1, 8, EXPERT_MLP),
        ]);
        let after = host(reflex_kernels::linear(&lin, x));
        self.record_tol(
            "prefetch_l2",
            "qkv GEMM bits after a prefetch".into(),
            dtype,
            &after,
            &before,
            &before,
            f64::MIN_POSITIVE,
        );
        let mut got = host(lin.weight.val());
        got.extend(host(o));
        let want = [widen(&wv), widen(&ov)].concat();
        self.record_tol(
            "prefetch_l2",
            "prefetched tensors unchanged".into(),
            dtype,
            &got,
            &want,
            &want,
            f64::MIN_POSITIVE,
        );
    }

    fn linear(&mut self, d_in: usize, d_out: usize, dtype: DType) -> (Linear, Vec<f32>) {
        let (w, wv) = normal(
            &mut self.rng,
            [d_in, d_out],
            0.03,
            &self.device.clone(),
            dtype,
        );
        (
            Linear {
                weight: Param::from_tensor(w),
                bias: None,
            },
            wv,
        )
    }

    /// [`reflex_kernels::linear`]: the tensor-core GEMM in bf16 (and once in f16), burn's
    /// `Linear` in f32. Cases cover split K (the expert's few rows against wide K), ragged M, N
    /// and K tails, a bias, the wide tile, a 3-D input, and a column-view weight.
    fn gemm(&mut self, dtype: DType) {
        let mut cases = vec![
            (DYN, EXPERT, (HEADS + 2 * KV_HEADS) * HEAD_DIM, false),
            (DYN, EXPERT_MLP, EXPERT, false),
            (DYN, HEADS * HEAD_DIM, EXPERT, true),
            (1, EXPERT, 2 * EXPERT, true),
            (3, 72, 40, true),
            (130, 200, 136, true),
            (256, SIGLIP, 512, true),
            (200, SIGLIP_MLP, 136, false),
        ];
        // The f64 oracle is a host loop: keep each case to a few hundred million products.
        if self.quick {
            cases.retain(|c| c.0 * c.1 * c.2 < 1 << 27);
        }
        let mut dtypes = vec![dtype];
        if dtype == DType::BF16 {
            dtypes.push(DType::F16);
        }
        let dev = self.device.clone();
        // Both GEMMs `linear` may run: cuBLASLt (where it loads) and the tensor-core kernel.
        for cublas in [true, false] {
            reflex_kernels::set_cublaslt(cublas);
            for &dt in &dtypes {
                for &(m, k, n, with_bias) in &cases {
                    // f16 shares the bf16 code but its mma and conversions: the small cases suffice.
                    if dt == DType::F16 && m * k * n >= 1 << 27 {
                        continue;
                    }
                    let (x, xv) = normal(&mut self.rng, [m, k], 1.0, &dev, dt);
                    let (w, wv) = normal(&mut self.rng, [k, n], 0.03, &dev, dt);
                    let (b, bv) = normal(&mut self.rng, [n], 0.5, &dev, dt);
                    let lin = Linear {
                        weight: Param::from_tensor(w),
                        bias: with_bias.then(|| Param::from_tensor(b)),
                    };
                    let bias_f64 = with_bias.then(|| widen(&bv));
                    let want = oracle::linear(&widen(&xv), &widen(&wv), bias_f64.as_deref(), k, n);
                    let r = {
                        let y = f32_tensor(&xv, [m, k], &dev).matmul(f32_tensor(&wv, [k, n], &dev));
                        host(if with_bias {
                            y + f32_tensor(&bv, [n], &dev).unsqueeze::<2>()
                        } else {
                            y
                        })
                    };
                    let got = host(reflex_kernels::linear(&lin, x.clone()));
                    let group = gemm_group(cublas, m);
                    let case = format!(
                        "[{m}, {k}]·[{k}, {n}]{}",
                        if with_bias { " + b" } else { "" }
                    );
                    self.record(group, case.clone(), dt, &got, &r, &want, true);
                    if !cublas {
                        // Splits summed in a cluster: the reduce kernel's bits; and twice the
                        // splits (two CTAs per SM aimed at), summed in a cluster.
                        let cluster = gemm_variant(true, false, 1, || {
                            host(reflex_kernels::linear(&lin, x.clone()))
                        });
                        self.record_tol(
                            "linear tc cluster",
                            format!("{case} = reduce kernel, bits"),
                            dt,
                            &cluster,
                            &got,
                            &got,
                            f64::MIN_POSITIVE,
                        );
                        let two = gemm_variant(true, false, 2, || {
                            host(reflex_kernels::linear(&lin, x.clone()))
                        });
                        let c2 = format!("{case}, 2 CTAs/SM");
                        self.record("linear tc cluster", c2, dt, &two, &r, &want, true);
                    }
                    if m == 130 {
                        // The same rows as [2, 65, K]; and the weight as a column view of a wider one.
                        let got3 =
                            host(reflex_kernels::linear(&lin, x.clone().reshape([2, 65, k])));
                        self.record(
                            group,
                            format!("[2, 65, {k}]·[{k}, {n}]"),
                            dt,
                            &got3,
                            &r,
                            &want,
                            true,
                        );
                        let wide = Tensor::cat(vec![lin.weight.val(), lin.weight.val()], 1);
                        let view = Linear {
                            weight: Param::from_tensor(wide.narrow(1, n, n)),
                            bias: lin.bias.clone(),
                        };
                        let gotv = host(reflex_kernels::linear(&view, x.clone()));
                        self.record(
                            group,
                            format!("[{m}, {k}]·view[{k}, {n}]"),
                            dt,
                            &gotv,
                            &r,
                            &want,
                            true,
                        );
                        // A checkpoint's layout: the [N, K] matrix transposed as a strided view.
                        let wt: Vec<f32> = (0..k * n).map(|i| wv[(i % k) * n + i / k]).collect();
                        let transposed = Linear {
                            weight: Param::from_tensor(
                                f32_tensor(&wt, [n, k], &dev).cast(dt).swap_dims(0, 1),
                            ),
                            bias: lin.bias.clone(),
                        };
                        let gott = host(reflex_kernels::linear(&transposed, x.clone()));
                        self.record(
                            group,
                            format!("[{m}, {k}]·[{n}, {k}]ᵀ"),
                            dt,
                            &gott,
                            &r,
                            &want,
                            true,
                        );
                    }
                }
            }
        }
        reflex_kernels::set_cublaslt(true);
    }
    fn packed(&mut self, dtype: DType) {
        let dev = self.device.clone();
        let (x, xv) = normal(&mut self.rng, [DYN, EXPERT], 1.0, &dev, dtype);
        let (q, qw) = self.linear(EXPERT, HEADS * HEAD_DIM, dtype);
        let (k, kw) = self.linear(EXPERT, KV_HEADS * HEAD_DIM, dtype);
        let (v, vw) = self.linear(EXPERT, KV_HEADS * HEAD_DIM, dtype);
        let packed = PackedQkv::new(q, k, v, HEADS, KV_HEADS, HEAD_DIM).unwrap();
        assert!(packed.is_packed(), "a CUDA device packs");
        let (pq, pk, pv) = packed.forward::<2, 3>(x).unwrap();
        let xf = f32_tensor(&xv, [DYN, EXPERT], &dev);
        for (name, got, w, n) in [
            ("q", pq, qw, HEADS * HEAD_DIM),
            ("k", pk, kw, HEAD_DIM),
            ("v", pv, vw, HEAD_DIM),
        ] {
            let r = host(xf.clone().matmul(f32_tensor(&w, [EXPERT, n], &dev)));
            let want = oracle::linear(&widen(&xv), &widen(&w), None, EXPERT, n);
            self.record(
                "packed_qkv",
                format!("[{DYN}, {EXPERT}] → {name}"),
                dtype,
                &host(got),
                &r,
                &want,
                true,
            );
        }
        let (g, gw) = self.linear(EXPERT, EXPERT_MLP, dtype);
        let (u, uw) = self.linear(EXPERT, EXPERT_MLP, dtype);
        let mlp = PackedGateUp::new(g, u, GluActivation::GeluTanh).unwrap();
        assert!(mlp.is_packed());
        let (x, xv) = normal(&mut self.rng, [DYN, EXPERT], 1.0, &dev, dtype);
        let got = host(mlp.forward(x).unwrap());
        let xf = f32_tensor(&xv, [DYN, EXPERT], &dev);
        let r = host(reference::glu(
            xf.clone()
                .matmul(f32_tensor(&gw, [EXPERT, EXPERT_MLP], &dev)),
            xf.clone()
                .matmul(f32_tensor(&uw, [EXPERT, EXPERT_MLP], &dev)),
            GluActivation::GeluTanh,
        ));
        let gl = oracle::linear(&widen(&xv), &widen(&gw), None, EXPERT, EXPERT_MLP);
        let ul = oracle::linear(&widen(&xv), &widen(&uw), None, EXPERT, EXPERT_MLP);
        let want = oracle::glu(&gl, &ul, GluActivation::GeluTanh);
        self.record(
            "packed_gate_up",
            format!("[{DYN}, {EXPERT}] → {EXPERT_MLP}"),
            dtype,
            &got,
            &r,
            &want,
            true,
        );
        // The GLU in the GEMM's epilogue: without splits, and with three splits summed in a
        // cluster (two CTAs per SM aimed at); both activations.
        for (act, acts) in [
            (GluActivation::GeluTanh, "gelu"),
            (GluActivation::Silu, "silu"),
        ] {
            let mlp = PackedGateUp::new(
                Linear {
                    weight: Param::from_tensor(
                        f32_tensor(&gw, [EXPERT, EXPERT_MLP], &dev).cast(dtype),
                    ),
                    bias: None,
                },
                Linear {
                    weight: Param::from_tensor(
                        f32_tensor(&uw, [EXPERT, EXPERT_MLP], &dev).cast(dtype),
                    ),
                    bias: None,
                },
                act,
            )
            .unwrap();
            let r = host(reference::glu(
                xf.clone()
                    .matmul(f32_tensor(&gw, [EXPERT, EXPERT_MLP], &dev)),
                xf.clone()
                    .matmul(f32_tensor(&uw, [EXPERT, EXPERT_MLP], &dev)),
                act,
            ));
            let want = oracle::glu(&gl, &ul, act);
            let xd = f32_tensor(&xv, [DYN, EXPERT], &dev).cast(dtype);
            for (cluster, ctas, v) in [(false, 1, "one split"), (true, 2, "3 splits, cluster")] {
                let got = gemm_variant(cluster, true, ctas, || {
                    host(mlp.forward(xd.clone()).unwrap())
                });
                self.record(
                    "gate_up glu epilogue",
                    format!("[{DYN}, {EXPERT}] → {EXPERT_MLP} {acts}, {v}"),
                    dtype,
                    &got,
                    &r,
                    &want,
                    true,
                );
            }
        }
    }
}

impl Suite {
    /// [`reflex_kernels::mlp_glu`], the fused MLP (16-bit only): against the reference and the
    /// f64 oracle; bitwise against the tensor-core GEMM's unfused path (the GLU epilogue, then
    /// the down GEMM and its reduce), and the same bits at 1 and 4 CTAs per SM and with each way
    /// of asking L2 for its weights. Every call is another launch, so each also checks that the last one left
    /// its counters zero (a poisoned output otherwise).
    fn mlp(&mut self, dtype: DType) {
        use reflex_kernels::mlp_plan::MlpPrefetch;
        use reflex_kernels::{GateUpWeights, GemmStrategy};
        if dtype == DType::F32 {
            return;
        }
        let dev = self.device.clone();
        let mut cases = vec![
            (DYN, EXPERT, EXPERT_MLP, GluActivation::GeluTanh),
            (7, EXPERT, EXPERT_MLP, GluActivation::Silu),
        ];
        if !self.quick {
            // Five down splits of 1,664 (26 K tiles; the last one short).
            cases.push((DYN, 2048, 8192, GluActivation::GeluTanh));
        }
        for (m, d, f, act) in cases {
            let (g, gw) = self.linear(d, f, dtype);
            let (u, uw) = self.linear(d, f, dtype);
            let (down, dw) = self.linear(f, d, dtype);
            let packed = PackedGateUp::packed(g, u, act).unwrap();
            let GateUpWeights::Packed(gate_up) = &packed.weights else {
                unreachable!("packed")
            };
            let (x, xv) = normal(&mut self.rng, [m, d], 1.0, &dev, dtype);
            let xf = f32_tensor(&xv, [m, d], &dev);
            let r = host(
                reference::glu(
                    xf.clone().matmul(f32_tensor(&gw, [d, f], &dev)),
                    xf.matmul(f32_tensor(&uw, [d, f], &dev)),
                    act,
                )
                .matmul(f32_tensor(&dw, [f, d], &dev)),
            );
            let gl = oracle::linear(&widen(&xv), &widen(&gw), None, d, f);
            let ul = oracle::linear(&widen(&xv), &widen(&uw), None, d, f);
            let want = oracle::linear(&oracle::glu(&gl, &ul, act), &widen(&dw), None, f, d);
            let fused = |ctas: usize, pf: MlpPrefetch| {
                use reflex_kernels as rk;
                let y = with_switch(rk::mlp_ctas_per_sm, rk::set_mlp_ctas_per_sm, ctas, || {
                    with_switch(rk::mlp_prefetch, rk::set_mlp_prefetch, pf, || {
                        with_switch(rk::fused_mlp, rk::set_fused_mlp, true, || {
                            rk::mlp_glu(gate_up, &down, &x, act)
                        })
                    })
                });
                // Declined (`None`): NaN, so every check of it fails.
                y.map_or_else(|| vec![f64::NAN; m * d], host)
            };
            let case = format!("[{m}, {d}] → {f} → {d}");
            let got = fused(2, MlpPrefetch::Off);
            self.record("mlp_glu fused", case.clone(), dtype, &got, &r, &want, true);
            let unfused = gemm_variant(false, true, 1, || {
                let h = reflex_kernels::linear_glu(gate_up, &x, act).expect("the GLU epilogue");
                host(
                    reflex_kernels::matmul(h, down.weight.val(), GemmStrategy::TensorCore).unwrap(),
                )
            });
            let bits = f64::MIN_POSITIVE;
            self.record_tol(
                "mlp_glu fused",
                format!("{case} = unfused tensor-core, bits"),
                dtype,
                &got,
                &unfused,
                &unfused,
                bits,
            );
            for (ctas, pf, v) in [
                (1, MlpPrefetch::Off, "1 CTA/SM"),
                (
                    1,
                    MlpPrefetch::Down,
                    "1 CTA/SM, down requested (the defaults)",
                ),
                (4, MlpPrefetch::Off, "4 CTAs/SM"),
                (2, MlpPrefetch::Bulk, "bulk L2 requests"),
                (2, MlpPrefetch::Lines, "L2 line requests"),
                (2, MlpPrefetch::Whole, "whole weights requested"),
                (2, MlpPrefetch::Down, "down requested"),
            ] {
                let other = fused(ctas, pf);
                self.record_tol(
                    "mlp_glu fused",
                    format!("{case}, {v} bits"),
                    dtype,
                    &other,
                    &got,
                    &got,
                    bits,
                );
            }
        }
        // Off, or with more rows than one skinny tile, it declines (the caller's unfused path).
        let (g, _) = self.linear(EXPERT, EXPERT_MLP, dtype);
        let (u, _) = self.linear(EXPERT, EXPERT_MLP, dtype);
        let (down, _) = self.linear(EXPERT_MLP, EXPERT, dtype);
        let packed = PackedGateUp::packed(g, u, GluActivation::GeluTanh).unwrap();
        let GateUpWeights::Packed(gate_up) = &packed.weights else {
            unreachable!("packed")
        };
        let act = GluActivation::GeluTanh;
        let try_run = |rows: usize, on: bool| {
            let x = Tensor::<2>::zeros([rows, EXPERT], &dev).cast(dtype);
            with_switch(
                reflex_kernels::fused_mlp,
                reflex_kernels::set_fused_mlp,
                on,
                || reflex_kernels::mlp_glu(gate_up, &down, &x, act).is_some(),
            )
        };
        let declined = [(65, true), (DYN, false)]
            .iter()
            .all(|&(rows, on)| !try_run(rows, on));
        let ok = [0.0];
        let bad = [1.0];
        self.record_tol(
            "mlp_glu fused",
            "declines 65 rows, and when off".into(),
            dtype,
            if declined { &ok } else { &bad },
            &ok,
            &ok,
            f64::MIN_POSITIVE,
        );
    }
}

fn main() {
    let mut seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    let mut json = None;
    let mut quick = false;
    let mut only: Option<String> = None;
    let mut device_name = String::from("cuda");
    let mut dtypes = vec![DType::F32, DType::BF16];
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seed" => seed = args.next().and_then(|s| s.parse().ok()).expect("--seed N"),
            "--json" => json = args.next(),
            "--quick" => quick = true,
            "--only" => only = args.next(),
            "--device" => device_name = args.next().expect("--device cuda|cpu"),
            "--dtype" => {
                dtypes = match args.next().as_deref() {
                    Some("f32") => vec![DType::F32],
                    Some("bf16") => vec![DType::BF16],
                    _ => vec![DType::F32, DType::BF16],
                }
            }
            other => panic!("unknown argument {other}"),
        }
    }
    println!("reflex-kernels self-test: seed {seed}");
    println!(
        "errors are ‖got − want‖₂/‖want‖₂ against the device reference (f32) and an f64 oracle"
    );
    println!(
        "tolerances: f32 1e-5 (2e-3 where burn's matmul is involved: its f32 path may use TF32), bf16 1e-2"
    );
    reflex_kernels::poison_outputs(true);
    let device = match device_name.as_str() {
        // cubecl's CPU runtime through burn's cubecl backend: the whole dispatch path off-GPU.
        #[cfg(feature = "cubecl-cpu")]
        "cpu" => Device::cpu(),
        "cuda" => Device::cuda(0),
        other => panic!("unknown device {other} (cpu needs the cubecl-cpu feature)"),
    };
    println!("device: {device_name}");
    let mut suite = Suite {
        device,
        rng: Rng::new(seed),
        checks: Vec::new(),
        quick,
    };
    type Group = fn(&mut Suite, DType);
    let groups: [(&'static str, Group); 13] = [
        ("rms_norm", Suite::rms_norm),
        ("adaptive", Suite::adaptive),
        ("layer_norm", Suite::layer_norm),
        ("glu", Suite::glu),
        ("activation", Suite::activation),
        ("residual", Suite::residual),
        ("rope", Suite::rope),
        ("merge", Suite::merge),
        ("attention", Suite::attention),
        ("packed", Suite::packed),
        ("gemm", Suite::gemm),
        ("prefetch", Suite::prefetch),
        ("mlp", Suite::mlp),
    ];
    for dtype in dtypes {
        println!("== {} ==", shared::dtype_name(dtype));
        for (name, group) in groups {
            if only
                .as_ref()
                .is_some_and(|o| !o.split(',').any(|g| g == name))
            {
                continue;
            }
            // A panicking group (a kernel that fails to compile or launch) is a failed check; the
            // other groups still run.
            let r =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| group(&mut suite, dtype)));
            if let Err(e) = r {
                let msg = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                println!("  {name}: PANIC {msg}");
                suite.checks.push(Check {
                    kernel: name,
                    case: format!("panicked: {}", msg.lines().next().unwrap_or("")),
                    dtype,
                    vs_ref: (f64::INFINITY, f64::INFINITY),
                    vs_f64: (f64::INFINITY, f64::INFINITY),
                    tol: tol(dtype, false),
                });
            }
        }
    }
    let failed = suite.checks.iter().filter(|c| !c.pass()).count();
    println!();
    println!(
        "| kernel | case | dtype | rel err vs device ref | rel err vs f64 | max abs vs f64 | tol | result |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for c in &suite.checks {
        println!(
            "| {} | {} | {} | {:.2e} | {:.2e} | {:.2e} | {:.0e} | {} |",
            c.kernel,
            c.case,
            shared::dtype_name(c.dtype),
            c.vs_ref.0,
            c.vs_f64.0,
            c.vs_f64.1,
            c.tol,
            if c.pass() { "pass" } else { "FAIL" }
        );
    }
    println!();
    println!(
        "{} checks, {} failed (seed {seed})",
        suite.checks.len(),
        failed
    );
    println!("cuBLASLt: {:?}", reflex_kernels::cublaslt_status());
    if let Some(path) = json {
        let rows: Vec<serde_json::Value> = suite
            .checks
            .iter()
            .map(|c| {
                serde_json::json!({
                    "kernel": c.kernel, "case": c.case, "dtype": shared::dtype_name(c.dtype),
                    "rel_vs_ref": c.vs_ref.0, "rel_vs_f64": c.vs_f64.0, "max_abs_vs_f64": c.vs_f64.1,
                    "tol": c.tol, "pass": c.pass(),
                })
            })
            .collect();
        let doc = serde_json::json!({ "seed": seed, "checks": rows, "failed": failed });
        std::fs::write(&path, serde_json::to_string_pretty(&doc).unwrap()).expect("write json");
    }
    if failed > 0 {
        std::process::exit(1);
    }
}

/// The kernel name a `linear` check of `rows` rows records: which GEMM actually ran it.
/// A merge check: frames, frame rows, kv heads, hd, ring slot order, dst start, strided ring.
type MergeCase = (usize, usize, usize, usize, Vec<usize>, usize, bool);

/// The modulation buffer `[cb, 3·d]` on the device, in `dtype`.
fn m_dev(mv: &[f32], cb: usize, d: usize, dev: &Device, dtype: DType) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(mv.to_vec(), [cb, 3 * d]), dev).cast(dtype)
}

/// Columns `at..at + d` of the f32 modulation `[cb, 3·d]`.
fn mt_narrow(mv: &[f32], cb: usize, d: usize, at: usize, dev: &Device) -> Tensor<2> {
    f32_tensor(mv, [cb, 3 * d], dev).narrow(1, at, d)
}

fn gemm_group(cublas: bool, rows: usize) -> &'static str {
    match (cublas, reflex_kernels::cublaslt_status()) {
        (true, _) if rows < reflex_kernels::cublaslt_min_rows() => "linear tensor-core (few rows)",
        (true, reflex_kernels::CublasStatus::Active) => "linear cublaslt",
        (true, _) => "linear (cuBLASLt did not run: tensor-core)",
        (false, _) => "linear tensor-core",
    }
}

/// Runs `f` with the GEMM's variant switches set (splits summed in a cluster, the GLU in the
/// gate/up epilogue, CTAs per SM the split planner aims at), then restores them.
fn gemm_variant<T>(cluster: bool, glu: bool, ctas: usize, f: impl FnOnce() -> T) -> T {
    let was = (
        reflex_kernels::gemm_cluster_reduce(),
        reflex_kernels::gemm_glu(),
        reflex_kernels::gemm_ctas_per_sm(),
    );
    reflex_kernels::set_gemm_cluster_reduce(cluster);
    reflex_kernels::set_gemm_glu(glu);
    reflex_kernels::set_gemm_ctas_per_sm(ctas);
    let y = f();
    reflex_kernels::set_gemm_cluster_reduce(was.0);
    reflex_kernels::set_gemm_glu(was.1);
    reflex_kernels::set_gemm_ctas_per_sm(was.2);
    y
}

/// Runs `f` with one of the kernels' switches or knobs (`get`, `set`) at `on`, then restores it.
fn with_switch<S: Copy, T>(get: fn() -> S, set: fn(S), on: S, f: impl FnOnce() -> T) -> T {
    let was = get();
    set(on);
    let y = f();
    set(was);
    y
}

/// Runs `f` with the attention kernel's variant switches set, then restores them.
fn attention_variant<T>(part16: bool, chains4: bool, db: bool, f: impl FnOnce() -> T) -> T {
    let was = (
        reflex_kernels::attention_partials_16bit(),
        reflex_kernels::attention_s_chains4(),
        reflex_kernels::attention_double_buffer(),
    );
    reflex_kernels::set_attention_partials_16bit(part16);
    reflex_kernels::set_attention_s_chains4(chains4);
    reflex_kernels::set_attention_double_buffer(db);
    let y = f();
    reflex_kernels::set_attention_partials_16bit(was.0);
    reflex_kernels::set_attention_s_chains4(was.1);
    reflex_kernels::set_attention_double_buffer(was.2);
    y
}
