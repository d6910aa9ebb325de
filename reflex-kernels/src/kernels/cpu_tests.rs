//! The kernels on cubecl's CPU runtime (feature `cubecl-cpu`, never in CI): every launcher on
//! fresh random f32 inputs against the f64 oracles, outputs poisoned with NaN first, with the
//! CPU runtime's plane width of 1 and two units per cube exercising the loops that a GPU's wide
//! planes and cubes skip. This is what is checked before a kernel goes to the GPU.

// cubecl re-exports its `Runtime` trait only here; this is test code for a local runtime.
use cubecl::__private::Runtime;
use cubecl::ir::{ElemType, FloatKind, IntKind};
use cubecl::prelude::*;
use cubecl::std::tensor::TensorHandle;
use cubecl_cpu::CpuRuntime;

use super::attention::AttentionShape;
use super::norm::{LayerNormRows, MODE_ADAPTIVE, MODE_GEMMA, MODE_LLAMA, ResidualRowNorm, RowNorm};
use super::{elementwise, gemv, merge, pick_vector};
use crate::GluActivation;
use crate::oracle::{self, Rng, widen};

const F32: ElemType = ElemType::Float(FloatKind::F32);

fn client() -> Client {
    CpuRuntime::client(&Default::default())
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn upload(c: &Client, v: &[f32], shape: &[usize]) -> TensorHandle {
    TensorHandle::new_contiguous(shape.to_vec(), c.create_from_slice(&bytes(v)), F32)
}

/// A buffer of NaNs: an element the kernel does not write fails the comparison.
fn poisoned(c: &Client, shape: &[usize]) -> TensorHandle {
    upload(c, &vec![f32::NAN; shape.iter().product()], shape)
}

/// A strided view `[rows, cols]` at `offset` elements into `h`, rows `stride` apart.
fn view(h: &TensorHandle, rows: usize, cols: usize, stride: usize, offset: usize) -> TensorBinding {
    let handle = h.handle.clone().offset_start((offset * 4) as u64);
    TensorHandle::new(handle, vec![rows, cols], vec![stride, 1], F32).binding()
}

fn read(c: &Client, h: &TensorHandle) -> Vec<f64> {
    let b = c.read_one_unchecked(h.handle.clone());
    b.chunks(4)
        .map(|x| f64::from(f32::from_le_bytes([x[0], x[1], x[2], x[3]])))
        .collect()
}

fn check(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let (rel, max) = oracle::errors(got, want);
    assert!(rel < tol, "{what}: rel {rel:e} (max abs {max:e})");
}

#[test]
fn row_norms_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(11);
    for (rows, d) in [(5usize, 40usize), (3, 13), (4, 8)] {
        let x = rng.normals(rows * (d + 3), 2.0);
        let w = rng.normals(d, 0.3);
        // x rows are `d + 3` apart: a strided view.
        let xh = upload(&c, &x, &[rows, d + 3]);
        let x_dense: Vec<f32> = x.chunks(d + 3).flat_map(|r| r[..d].to_vec()).collect();
        for mode in [MODE_GEMMA, MODE_LLAMA] {
            let out = poisoned(&c, &[rows, d]);
            let norm = RowNorm {
                rows,
                d,
                x_stride: d + 3,
                mod_stride: 0,
                rows_per_batch: rows,
                epsilon: 1e-6,
                mode,
                vector: pick_vector(4, &[d, d + 3]),
            };
            let wh = upload(&c, &w, &[d]);
            norm.launch(
                &c,
                view(&xh, rows, d, d + 3, 0),
                wh.clone().binding(),
                wh.binding(),
                out.clone().binding(),
                [F32, F32],
            );
            let want = oracle::rms_norm(&widen(&x_dense), &widen(&w), d, 1e-6, mode == MODE_GEMMA);
            check(
                &format!("rms mode {mode} {rows}x{d}"),
                &read(&c, &out),
                &want,
                2e-6,
            );
        }
        // Adaptive: two batches, modulation rows `3d` apart (scale at 0, shift at d).
        let b = if rows.is_multiple_of(2) { 2 } else { 1 };
        let t = rows / b;
        let m = rng.normals(b * 3 * d, 0.5);
        let mh = upload(&c, &m, &[b, 3 * d]);
        let out = poisoned(&c, &[rows, d]);
        let norm = RowNorm {
            rows,
            d,
            x_stride: d + 3,
            mod_stride: if b == 1 { 0 } else { 3 * d },
            rows_per_batch: t,
            epsilon: 1e-6,
            mode: MODE_ADAPTIVE,
            vector: pick_vector(4, &[d, d + 3, 3 * d]),
        };
        norm.launch(
            &c,
            view(&xh, rows, d, d + 3, 0),
            view(&mh, b, d, 3 * d, 0),
            view(&mh, b, d, 3 * d, d),
            out.clone().binding(),
            [F32, F32],
        );
        let pick = |o: usize| -> Vec<f64> {
            widen(&m)
                .chunks(3 * d)
                .flat_map(|r| r[o..o + d].to_vec())
                .collect()
        };
        let want = oracle::adaptive_norm(&widen(&x_dense), &pick(0), &pick(d), t, d, 1e-6);
        check(
            &format!("adaptive {rows}x{d}"),
            &read(&c, &out),
            &want,
            2e-6,
        );
    }
}

#[test]
fn residual_row_norms_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(12);
    for (rows, d) in [(5usize, 40usize), (3, 13), (4, 8)] {
        let x = rng.normals(rows * (d + 3), 2.0);
        let y = rng.normals(rows * d, 1.0);
        let w = rng.normals(d, 0.3);
        // x strided (rows `d + 3` apart), y dense.
        let xh = upload(&c, &x, &[rows, d + 3]);
        let yh = upload(&c, &y, &[rows, d]);
        let x_dense: Vec<f32> = x.chunks(d + 3).flat_map(|r| r[..d].to_vec()).collect();
        let sum: Vec<f64> = x_dense
            .iter()
            .zip(&y)
            .map(|(a, b)| f64::from(a + b))
            .collect();
        let plain = |mode| ResidualRowNorm {
            rows,
            d,
            x_stride: d + 3,
            y_stride: d,
            gate_stride: 0,
            mod_stride: 0,
            rows_per_batch: rows,
            epsilon: 1e-6,
            mode,
            vector: pick_vector(4, &[d, d + 3]),
        };
        for mode in [MODE_GEMMA, MODE_LLAMA] {
            let (sum_out, out) = (poisoned(&c, &[rows, d]), poisoned(&c, &[rows, d]));
            let wh = upload(&c, &w, &[d]);
            plain(mode).launch(
                &c,
                view(&xh, rows, d, d + 3, 0),
                yh.clone().binding(),
                None,
                wh.clone().binding(),
                wh.binding(),
                sum_out.clone().binding(),
                out.clone().binding(),
                [F32, F32],
            );
            check(
                &format!("sum mode {mode} {rows}x{d}"),
                &read(&c, &sum_out),
                &sum,
                1e-12,
            );
            let want = oracle::rms_norm(&sum, &widen(&w), d, 1e-6, mode == MODE_GEMMA);
            check(
                &format!("residual rms mode {mode} {rows}x{d}"),
                &read(&c, &out),
                &want,
                2e-6,
            );
        }
        // Gated residual + adaptive norm (Pi0.5): one modulation buffer [1, 3d] holding scale,
        // shift and gate.
        let m = rng.normals(3 * d, 0.5);
        let mh = upload(&c, &m, &[1, 3 * d]);
        let gsum: Vec<f32> = x_dense
            .iter()
            .zip(&y)
            .enumerate()
            .map(|(i, (a, b))| a + b * m[2 * d + i % d])
            .collect();
        let (sum_out, out) = (poisoned(&c, &[rows, d]), poisoned(&c, &[rows, d]));
        ResidualRowNorm {
            mode: MODE_ADAPTIVE,
            vector: pick_vector(4, &[d, d + 3, 3 * d]),
            ..plain(MODE_ADAPTIVE)
        }
        .launch(
            &c,
            view(&xh, rows, d, d + 3, 0),
            yh.clone().binding(),
            Some(view(&mh, 1, d, 3 * d, 2 * d)),
            view(&mh, 1, d, 3 * d, 0),
            view(&mh, 1, d, 3 * d, d),
            sum_out.clone().binding(),
            out.clone().binding(),
            [F32, F32],
        );
        // The runtime may contract `x + y·g` into one FMA: 1 ulp.
        check(
            &format!("gated sum {rows}x{d}"),
            &read(&c, &sum_out),
            &widen(&gsum),
            1e-6,
        );
        let want = oracle::adaptive_norm(
            &widen(&gsum),
            &widen(&m[..d]),
            &widen(&m[d..2 * d]),
            rows,
            d,
            1e-6,
        );
        check(
            &format!("residual adaptive {rows}x{d}"),
            &read(&c, &out),
            &want,
            2e-6,
        );
    }
}

#[test]
fn layer_norm_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(14);
    // (rows, d, row mean): the last case's mean dwarfs its spread (the two-pass variance).
    for (rows, d, mean) in [
        (5usize, 40usize, 0.5f32),
        (3, 13, 0.0),
        (4, 8, -1.0),
        (3, 64, 100.0),
    ] {
        let x: Vec<f32> = rng
            .normals(rows * (d + 3), 1.5)
            .iter()
            .map(|v| v + mean)
            .collect();
        let g: Vec<f32> = rng.normals(d, 0.3).iter().map(|v| v + 1.0).collect();
        let b = rng.normals(d, 0.5);
        let xh = upload(&c, &x, &[rows, d + 3]);
        let x_dense: Vec<f32> = x.chunks(d + 3).flat_map(|r| r[..d].to_vec()).collect();
        for with_beta in [true, false] {
            let out = poisoned(&c, &[rows, d]);
            let norm = LayerNormRows {
                rows,
                d,
                x_stride: d + 3,
                epsilon: 1e-6,
                vector: pick_vector(4, &[d, d + 3]),
            };
            norm.launch(
                &c,
                view(&xh, rows, d, d + 3, 0),
                upload(&c, &g, &[d]).binding(),
                with_beta.then(|| upload(&c, &b, &[d]).binding()),
                out.clone().binding(),
                [F32, F32],
            );
            let bw = widen(&b);
            let want = oracle::layer_norm(
                &widen(&x_dense),
                &widen(&g),
                with_beta.then_some(&bw[..]),
                d,
                1e-6,
            );
            let tol = if mean.abs() > 10.0 { 5e-5 } else { 2e-6 };
            check(
                &format!("layer_norm {rows}x{d} mean {mean} beta {with_beta}"),
                &read(&c, &out),
                &want,
                tol,
            );
        }
    }
}

#[test]
fn gemv_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(12);
    for (rows, k, n, bias) in [
        (2usize, 17usize, 24usize, true),
        (1, 33, 12, false),
        (1, 8, 7, true),
    ] {
        let cond = rng.normals(rows * k, 1.0);
        let w = rng.normals(k * n, 0.3);
        let b = rng.normals(n, 0.1);
        let out = poisoned(&c, &[rows, n]);
        let bh = bias.then(|| upload(&c, &b, &[n]).binding());
        gemv::launch_gemv(
            &c,
            upload(&c, &cond, &[rows, k]).binding(),
            upload(&c, &w, &[k, n]).binding(),
            bh,
            out.clone().binding(),
            [rows, k, n],
            pick_vector(4, &[n]),
            F32,
        );
        let bw = widen(&b);
        let want = oracle::linear(&widen(&cond), &widen(&w), bias.then_some(&bw[..]), k, n);
        check(
            &format!("gemv {rows}x{k}x{n}"),
            &read(&c, &out),
            &want,
            2e-6,
        );
    }
}

#[test]
fn elementwise_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(13);
    for (rows, m) in [(3usize, 20usize), (2, 7)] {
        // gate | up packed in one [rows, 2m] buffer, as a packed projection writes them.
        let both = rng.normals(rows * 2 * m, 2.0);
        let bh = upload(&c, &both, &[rows, 2 * m]);
        let g: Vec<f64> = widen(&both)
            .chunks(2 * m)
            .flat_map(|r| r[..m].to_vec())
            .collect();
        let u: Vec<f64> = widen(&both)
            .chunks(2 * m)
            .flat_map(|r| r[m..].to_vec())
            .collect();
        for (act, code) in [
            (GluActivation::GeluTanh, elementwise::ACT_GELU_TANH),
            (GluActivation::Silu, elementwise::ACT_SILU),
        ] {
            let out = poisoned(&c, &[rows, m]);
            let v = pick_vector(4, &[m, 2 * m]);
            elementwise::launch_glu(
                &c,
                view(&bh, rows, m, 2 * m, 0),
                view(&bh, rows, m, 2 * m, m),
                out.clone().binding(),
                [rows, m, 2 * m, 2 * m],
                v,
                code,
                F32,
            );
            check(
                &format!("glu {act:?} {rows}x{m}"),
                &read(&c, &out),
                &oracle::glu(&g, &u, act),
                2e-6,
            );
        }
        // The plain activation on the gate half, in place.
        for (act, code) in [
            (GluActivation::GeluTanh, elementwise::ACT_GELU_TANH),
            (GluActivation::Silu, elementwise::ACT_SILU),
        ] {
            let out = poisoned(&c, &[rows, m]);
            elementwise::launch_activation(
                &c,
                view(&bh, rows, m, 2 * m, 0),
                out.clone().binding(),
                [rows, m, 2 * m],
                pick_vector(4, &[m, 2 * m]),
                code,
                F32,
            );
            check(
                &format!("activation {act:?} {rows}x{m}"),
                &read(&c, &out),
                &oracle::activation(&g, act),
                2e-6,
            );
        }
        // Residual with a per-batch gate, a broadcast gate and none.
        let x = rng.normals(rows * m, 1.0);
        let y = rng.normals(rows * m, 1.0);
        for g_rows in [0usize, 1, rows] {
            let gate = rng.normals(g_rows.max(1) * m, 0.5);
            let out = poisoned(&c, &[rows, m]);
            let gh = (g_rows > 0).then(|| upload(&c, &gate, &[g_rows, m]).binding());
            let gs = if g_rows > 1 { m } else { 0 };
            elementwise::launch_residual(
                &c,
                upload(&c, &x, &[rows, m]).binding(),
                upload(&c, &y, &[rows, m]).binding(),
                gh,
                out.clone().binding(),
                [rows, m, m, m, gs, rows / g_rows.max(1)],
                pick_vector(4, &[m]),
                F32,
            );
            let gw = widen(&gate);
            let want =
                oracle::gated_residual(&widen(&x), &widen(&y), (g_rows > 0).then_some(&gw[..]), m);
            check(
                &format!("residual g_rows={g_rows}"),
                &read(&c, &out),
                &want,
                1e-7,
            );
        }
    }
}

#[test]
fn rope_and_merge_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(14);
    let (s, h, hd) = (5usize, 3usize, 16usize);
    let half = hd / 2;
    let positions: Vec<usize> = vec![0, 3, 7, 7, 40];
    let (c64, s64) = oracle::rope_table(&positions, hd, 10000.0);
    let cos: Vec<f32> = c64.iter().map(|v| *v as f32).collect();
    let sin: Vec<f32> = s64.iter().map(|v| *v as f32).collect();
    // x: heads 1..=h of an [s, h + 2, hd] buffer (a strided view, like Q out of a packed QKV).
    let x = rng.normals(s * (h + 2) * hd, 1.0);
    let xh = upload(&c, &x, &[s, h + 2, hd]);
    let xv = TensorHandle::new(
        xh.handle.clone().offset_start((hd * 4) as u64),
        vec![1, s, h, hd],
        vec![0, (h + 2) * hd, hd, 1],
        F32,
    )
    .binding();
    let out = poisoned(&c, &[1, s, h, hd]);
    let v = pick_vector(4, &[half, (h + 2) * hd, hd]);
    elementwise::launch_rope(
        &c,
        xv,
        upload(&c, &cos, &[s, half]).binding(),
        upload(&c, &sin, &[s, half]).binding(),
        out.clone().binding(),
        [1, s, h, half, 0, (h + 2) * hd, hd],
        v,
        F32,
    );
    let dense: Vec<f64> = widen(&x)
        .chunks((h + 2) * hd)
        .flat_map(|r| r[hd..(h + 1) * hd].to_vec())
        .collect();
    check(
        "rope",
        &read(&c, &out),
        &oracle::rope(&dense, &c64, &s64, s, h, hd),
        2e-6,
    );

    // Merge: 5 plan rows from a 9-row ring into rows 2..7 of an 8-row merged buffer; the ring
    // first contiguous, then K and V as strided views of one packed buffer (as the loop's K/V
    // columns of the QKV output: [rows, (2 + 2·kvh)·hd], K at column hd·2, V after it).
    let (kvh, ring_rows, merged_rows) = (2usize, 9usize, 8usize);
    let src: Vec<usize> = vec![6, 7, 8, 0, 1];
    let row = kvh * hd;
    let idx: Vec<u8> = src.iter().flat_map(|r| (*r as i32).to_le_bytes()).collect();
    for packed in [false, true] {
        let rk = rng.normals(ring_rows * row, 1.0);
        let rv = rng.normals(ring_rows * row, 1.0);
        let mk0 = rng.normals(merged_rows * row, 1.0);
        let mkh = upload(&c, &mk0, &[merged_rows, kvh, hd]);
        let mvh = upload(&c, &mk0, &[merged_rows, kvh, hd]);
        let rows = TensorHandle::new_contiguous(
            vec![src.len()],
            c.create_from_slice(&idx),
            ElemType::Int(IntKind::I32),
        );
        let (kb, vb, strides) = if packed {
            let width = 2 * hd + 2 * row;
            let mut buf = rng.normals(ring_rows * width, 1.0);
            for r in 0..ring_rows {
                buf[r * width + 2 * hd..r * width + 2 * hd + row]
                    .copy_from_slice(&rk[r * row..(r + 1) * row]);
                buf[r * width + 2 * hd + row..(r + 1) * width]
                    .copy_from_slice(&rv[r * row..(r + 1) * row]);
            }
            let bh = upload(&c, &buf, &[ring_rows, width]);
            let at = |start: usize| {
                TensorHandle::new(
                    bh.handle.clone().offset_start((start * 4) as u64),
                    vec![ring_rows, kvh, hd],
                    vec![width, hd, 1],
                    F32,
                )
                .binding()
            };
            (at(2 * hd), at(2 * hd + row), [width, hd])
        } else {
            (
                upload(&c, &rk, &[ring_rows, kvh, hd]).binding(),
                upload(&c, &rv, &[ring_rows, kvh, hd]).binding(),
                [row, hd],
            )
        };
        merge::launch_merge(
            &c,
            mkh.clone().binding(),
            mvh.clone().binding(),
            kb,
            vb,
            rows.binding(),
            upload(&c, &cos, &[s, half]).binding(),
            upload(&c, &sin, &[s, half]).binding(),
            [src.len(), kvh, half, 2],
            [strides, strides],
            pick_vector(4, &[half, strides[0], strides[1]]),
            [F32, ElemType::Int(IntKind::I32)],
        );
        let gathered_k: Vec<f64> = src
            .iter()
            .flat_map(|&r| widen(&rk[r * row..(r + 1) * row]))
            .collect();
        let gathered_v: Vec<f64> = src
            .iter()
            .flat_map(|&r| widen(&rv[r * row..(r + 1) * row]))
            .collect();
        let got_k = read(&c, &mkh);
        let got_v = read(&c, &mvh);
        check(
            &format!("merge k (packed {packed})"),
            &got_k[2 * row..7 * row],
            &oracle::rope(&gathered_k, &c64, &s64, s, kvh, hd),
            2e-6,
        );
        check(
            &format!("merge v (packed {packed})"),
            &got_v[2 * row..7 * row],
            &gathered_v,
            1e-12,
        );
        assert_eq!(
            &got_k[..2 * row],
            &widen(&mk0[..2 * row])[..],
            "rows before the plan untouched"
        );
        assert_eq!(
            &got_k[7 * row..],
            &widen(&mk0[7 * row..])[..],
            "rows after the plan untouched"
        );
    }
}

#[test]
fn attention_on_the_cpu_runtime() {
    let c = client();
    let mut rng = Rng::new(15);
    // (batch, tq, tk, heads, kv heads, hd, mask batches): splits and direct, GQA, masks.
    for (b, tq, tk, h, kvh, hd, mb) in [
        (1usize, 3usize, 150usize, 4usize, 1usize, 16usize, 1usize),
        (2, 2, 40, 4, 2, 8, 2),
        (1, 51, 20, 2, 1, 8, 0),
    ] {
        let q = rng.normals(b * tq * h * hd, 1.0);
        let k = rng.normals(b * tk * kvh * hd, 1.0);
        let v = rng.normals(b * tk * kvh * hd, 1.0);
        let mut allow = rng.bools(mb.max(1) * tq * tk, 0.7);
        if mb > 0 {
            allow[..tk].iter_mut().for_each(|a| *a = false);
        }
        let masked: Vec<u8> = allow.iter().map(|a| u8::from(!a)).collect();
        let out = poisoned(&c, &[b, tq, h, hd]);
        let shape = AttentionShape {
            batch: b,
            tq,
            tk,
            heads: h,
            kv_heads: kvh,
            head_dim: hd,
            q_strides: [tq * h * hd, h * hd, hd],
            k_strides: [tk * kvh * hd, kvh * hd, hd],
            v_strides: [tk * kvh * hd, kvh * hd, hd],
            mask_batch_stride: if mb > 1 { tq * tk } else { 0 },
            vector: pick_vector(4, &[hd]),
        };
        let u8t = ElemType::UInt(cubecl::ir::UIntKind::U8);
        let mask = (mb > 0).then(|| {
            let hm =
                TensorHandle::new_contiguous(vec![mb, tq, tk], c.create_from_slice(&masked), u8t);
            (hm.binding(), u8t)
        });
        shape.launch(
            &c,
            upload(&c, &q, &[b, tq, h, hd]).binding(),
            upload(&c, &k, &[b, tk, kvh, hd]).binding(),
            upload(&c, &v, &[b, tk, kvh, hd]).binding(),
            mask,
            out.clone().binding(),
            F32,
        );
        let want = oracle::attention(
            &widen(&q),
            &widen(&k),
            &widen(&v),
            (mb > 0).then_some(&allow[..]),
            [b, tq, tk, h, kvh, hd],
        );
        check(
            &format!("attention b={b} tq={tq} tk={tk} h={h}/{kvh} hd={hd}"),
            &read(&c, &out),
            &want,
            2e-6,
        );
    }
}
