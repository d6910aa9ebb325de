//! [`FusedOps`] for the cubecl backend: the kernels of [`crate::kernels`] on CUDA tensors.
//!
//! Each method checks the layouts it was handed (inner stride 1, vector alignment of every
//! stride and byte offset), copies an operand to contiguous memory only when its layout does not
//! fit, allocates a contiguous output and launches.

use burn::backend::cubecl::dtype_to_storage_type;
use burn::backend::tensor::{BoolTensor, FloatTensor, IntTensor};
use burn::tensor::DType;
use burn_cubecl::CubeBackend;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::kernel::matmul::{self, MatmulStrategy};
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl::ir::ElemType;

use crate::GluActivation;
use crate::cublas::layout::LtProblem;
use crate::kernels::attention::AttentionShape;
use crate::kernels::norm::{
    LayerNormRows, MODE_ADAPTIVE, MODE_GEMMA, MODE_LLAMA, ResidualRowNorm, RowNorm,
};
use crate::kernels::{
    attention_tc, elementwise, gemm_tc, gemv, merge, mlp_tc, pick_vector, poison, precompiled,
    prefetch_l2,
};
use crate::ops::FusedOps;
use crate::tc_plan::TcAttentionPlan;

/// Storage type of a tensor's dtype.
fn elem(t: &CubeTensor) -> ElemType {
    dtype_to_storage_type(t.dtype)
}

/// Byte offset of a view into its allocation, in elements.
fn offset_elems(t: &CubeTensor) -> usize {
    t.handle.offset_start.unwrap_or(0) as usize / t.dtype.size()
}

/// `t` with an inner (last-axis) stride of 1: as is when it already has one, else a contiguous
/// copy.
fn inner_unit(t: CubeTensor) -> CubeTensor {
    let s = t.meta.strides();
    let d = t.meta.shape();
    let n = d.num_dims();
    if n == 0 || s[n - 1] == 1 || d[n - 1] == 1 {
        t
    } else {
        into_contiguous(t)
    }
}

/// Whether every stride of `t` but the last (any, for a dim of size 1) and its byte offset keep
/// its rows 16-byte aligned (16-bit elements).
fn rows_16b(t: &CubeTensor) -> bool {
    let d = t.meta.shape();
    let s = t.meta.strides();
    let n = d.num_dims();
    (0..n.saturating_sub(1)).all(|i| d[i] == 1 || s[i].is_multiple_of(8))
        && offset_elems(t).is_multiple_of(8)
}

/// `t` (rank 2) as rows the tensor-core GEMM reads: inner stride 1, rows that do not overlap
/// (a row stride of at least the width), 16-byte aligned; a contiguous copy otherwise.
fn row_major_16b(t: CubeTensor) -> CubeTensor {
    let t = inner_unit(t);
    let (rows, cols, stride) = rows_of(&t);
    if rows_16b(&t) && (rows <= 1 || stride >= cols) {
        t
    } else {
        into_contiguous(t)
    }
}

/// An f32 workspace of `len` elements (NaN-filled while [`crate::switch::poison_outputs`] is on,
/// so a split that leaves part of it unwritten fails the self-test).
fn workspace(like: &CubeTensor, len: usize) -> CubeTensor {
    empty_like(like, vec![len], DType::F32)
}

/// Rows of a rank-2 view with inner stride 1: `(rows, cols, row stride)`.
fn rows_of(t: &CubeTensor) -> (usize, usize, usize) {
    let d = t.meta.shape();
    let s = t.meta.strides();
    let rows = d[0];
    // A single row's stride is meaningless: use the width.
    let stride = if rows <= 1 { d[1] } else { s[0] };
    (rows, d[1], stride)
}

/// A contiguous output like `shape` on `like`'s device (NaN-filled while
/// [`crate::switch::poison_outputs`] is on).
fn empty_like(like: &CubeTensor, shape: Vec<usize>, dtype: DType) -> CubeTensor {
    let out = empty_device_contiguous_dtype(
        like.client.clone(),
        like.device.clone(),
        shape.into(),
        dtype,
    );
    if crate::switch::poisoning() {
        let n = out.meta.num_elements();
        poison::launch_poison(&out.client, out.clone().binding(), n, elem(&out));
    }
    out
}

impl FusedOps for CubeBackend {
    fn rms_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epsilon: f64,
        unit_offset: bool,
    ) -> FloatTensor<Self> {
        let x = inner_unit(x);
        let w = into_contiguous(weight);
        let (rows, d, x_stride) = rows_of(&x);
        let vector = pick_vector(
            x.dtype.size().max(w.dtype.size()),
            &[d, x_stride, offset_elems(&x), offset_elems(&w)],
        );
        let out = empty_like(&x, vec![rows, d], x.dtype);
        let norm = RowNorm {
            rows,
            d,
            x_stride,
            mod_stride: 0,
            rows_per_batch: rows.max(1),
            epsilon: epsilon as f32,
            mode: if unit_offset { MODE_GEMMA } else { MODE_LLAMA },
            vector,
        };
        let tys = [elem(&x), elem(&w)];
        norm.launch(
            &x.client,
            x.clone().binding(),
            w.clone().binding(),
            w.binding(),
            out.clone().binding(),
            tys,
        );
        out
    }

    fn residual_rms_norm(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epsilon: f64,
        unit_offset: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let mode = if unit_offset { MODE_GEMMA } else { MODE_LLAMA };
        let rows = x.meta.shape()[0];
        residual_norm(x, y, None, weight, None, mode, rows, epsilon)
    }

    fn residual_adaptive_norm(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        rows_per_batch: usize,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (gate, shift) = (Some(gate), Some(shift));
        residual_norm(
            x,
            y,
            gate,
            scale,
            shift,
            MODE_ADAPTIVE,
            rows_per_batch,
            epsilon,
        )
    }

    fn adaptive_norm(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        rows_per_batch: usize,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        let x = inner_unit(x);
        let mut scale = inner_unit(scale);
        let mut shift = inner_unit(shift);
        let (rows, d, x_stride) = rows_of(&x);
        let (cb, _, mut s_stride) = rows_of(&scale);
        let (_, _, t_stride) = rows_of(&shift);
        if s_stride != t_stride {
            // The kernel walks both with one stride: make both contiguous.
            scale = into_contiguous(scale);
            shift = into_contiguous(shift);
            s_stride = d;
        }
        let mod_stride = if cb == 1 { 0 } else { s_stride };
        let vector = pick_vector(
            x.dtype.size().max(scale.dtype.size()),
            &[
                d,
                x_stride,
                s_stride,
                offset_elems(&x),
                offset_elems(&scale),
                offset_elems(&shift),
            ],
        );
        let out = empty_like(&x, vec![rows, d], x.dtype);
        let norm = RowNorm {
            rows,
            d,
            x_stride,
            mod_stride,
            rows_per_batch,
            epsilon: epsilon as f32,
            mode: MODE_ADAPTIVE,
            vector,
        };
        let tys = [elem(&x), elem(&scale)];
        norm.launch(
            &x.client,
            x.clone().binding(),
            scale.binding(),
            shift.binding(),
            out.clone().binding(),
            tys,
        );
        out
    }

    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        layer_norm(x, gamma, None, epsilon)
    }

    fn layer_norm_bias(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        layer_norm(x, gamma, Some(beta), epsilon)
    }

    fn modulation(cond: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        modulation(cond, weight, None)
    }

    fn modulation_bias(
        cond: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        modulation(cond, weight, Some(bias))
    }

    fn residual(x: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        let rows = x.meta.shape()[0];
        residual(x, y, None, rows)
    }

    fn gated_residual(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        rows_per_batch: usize,
    ) -> FloatTensor<Self> {
        residual(x, y, Some(gate), rows_per_batch)
    }

    fn matmul(x: FloatTensor<Self>, w: FloatTensor<Self>, tuned: bool) -> FloatTensor<Self> {
        let strategy = if tuned {
            MatmulStrategy::Autotune
        } else {
            MatmulStrategy::Cube
        };
        let dtype = x.dtype;
        // Both strategies launch for any float layout (cubek makes the operands contiguous
        // when it must); an error here is a cubek bug, not an input the caller can fix.
        matmul::matmul(x, w, None, strategy, dtype).expect("cubek matmul launch")
    }

    fn contiguous(x: FloatTensor<Self>) -> FloatTensor<Self> {
        into_contiguous(x)
    }

    fn contiguous_mask(mask: BoolTensor<Self>) -> BoolTensor<Self> {
        into_contiguous(mask)
    }

    fn linear(x: FloatTensor<Self>, w: FloatTensor<Self>, cublas: bool) -> FloatTensor<Self> {
        linear(x, w, None, cublas)
    }

    fn linear_bias(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        cublas: bool,
    ) -> FloatTensor<Self> {
        linear(x, w, Some(bias), cublas)
    }

    fn linear_glu(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        act: GluActivation,
    ) -> FloatTensor<Self> {
        linear_with(x, w, None, false, Some(act))
    }

    fn mlp_glu(
        x: FloatTensor<Self>,
        wgu: FloatTensor<Self>,
        wd: FloatTensor<Self>,
        act: GluActivation,
    ) -> FloatTensor<Self> {
        mlp_glu(x, wgu, wd, act)
    }

    fn prefetch_l2(
        a: FloatTensor<Self>,
        b: FloatTensor<Self>,
        c: FloatTensor<Self>,
        d: FloatTensor<Self>,
        used: usize,
    ) -> FloatTensor<Self> {
        prefetch_l2([a.clone(), b, c, d], used);
        a
    }

    fn attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        attention(q, k, v, None)
    }

    fn attention_masked(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        masked: BoolTensor<Self>,
    ) -> FloatTensor<Self> {
        attention(q, k, v, Some(masked))
    }
    fn glu(
        gate: FloatTensor<Self>,
        up: FloatTensor<Self>,
        act: GluActivation,
    ) -> FloatTensor<Self> {
        let gate = inner_unit(gate);
        let up = inner_unit(up);
        let (rows, cols, gs) = rows_of(&gate);
        let (_, _, us) = rows_of(&up);
        let vector = pick_vector(
            gate.dtype.size(),
            &[cols, gs, us, offset_elems(&gate), offset_elems(&up)],
        );
        let out = empty_like(&gate, vec![rows, cols], gate.dtype);
        let act = act_code(act);
        let ty = elem(&gate);
        elementwise::launch_glu(
            &gate.client.clone(),
            gate.binding(),
            up.binding(),
            out.clone().binding(),
            [rows, cols, gs, us],
            vector,
            act,
            ty,
        );
        out
    }

    fn activation(x: FloatTensor<Self>, act: GluActivation) -> FloatTensor<Self> {
        let x = inner_unit(x);
        let (rows, cols, xs) = rows_of(&x);
        let vector = pick_vector(x.dtype.size(), &[cols, xs, offset_elems(&x)]);
        let out = empty_like(&x, vec![rows, cols], x.dtype);
        let ty = elem(&x);
        elementwise::launch_activation(
            &x.client.clone(),
            x.binding(),
            out.clone().binding(),
            [rows, cols, xs],
            vector,
            act_code(act),
            ty,
        );
        out
    }

    fn rope(
        x: FloatTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let x = inner_unit(x);
        let cos = into_contiguous(cos);
        let sin = into_contiguous(sin);
        let d = x.meta.shape();
        let s = x.meta.strides();
        let (lead, seq, heads, hd) = (d[0], d[1], d[2], d[3]);
        let half = hd / 2;
        // Unit axes carry stale strides: replace them by any value that divides cleanly.
        let st = |i: usize| if d[i] == 1 { 0 } else { s[i] };
        let (sl, ss, sh) = (st(0), st(1), st(2));
        let vector = pick_vector(
            x.dtype.size().max(4),
            &[
                half,
                sl,
                ss,
                sh,
                offset_elems(&x),
                offset_elems(&cos),
                offset_elems(&sin),
            ],
        );
        let out = empty_like(&x, vec![lead, seq, heads, hd], x.dtype);
        let ty = elem(&x);
        elementwise::launch_rope(
            &x.client.clone(),
            x.binding(),
            cos.binding(),
            sin.binding(),
            out.clone().binding(),
            [lead, seq, heads, half, sl, ss, sh],
            vector,
            ty,
        );
        out
    }

    fn merge_gather(
        merged_k: FloatTensor<Self>,
        merged_v: FloatTensor<Self>,
        ring_k: FloatTensor<Self>,
        ring_v: FloatTensor<Self>,
        rows: IntTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
        dst_start: usize,
        zeroed: core::ops::Range<usize>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (k, v, _) = merge_rows(
            [merged_k, merged_v],
            [ring_k, ring_v],
            MergeExtra::Zero(zeroed),
            rows,
            [cos, sin],
            dst_start,
        );
        (k, v)
    }

    fn merge_gather_query(
        merged_k: FloatTensor<Self>,
        merged_v: FloatTensor<Self>,
        ring_k: FloatTensor<Self>,
        ring_v: FloatTensor<Self>,
        q: FloatTensor<Self>,
        rows: IntTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
        dst_start: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (k, v, q) = merge_rows(
            [merged_k, merged_v],
            [ring_k, ring_v],
            MergeExtra::Query(q),
            rows,
            [cos, sin],
            dst_start,
        );
        (k, v, q.expect("a query was given"))
    }
}

/// What the merge gather's launch does besides the K/V rows.
// Moved once into the launch, never stored: boxing the tensor would only add an allocation.
#[allow(clippy::large_enum_variant)]
enum MergeExtra {
    /// Rotates the rows' queries `[rows, H, hd]` (read in place when the head dim is
    /// unit-strided) into a new contiguous tensor.
    Query(CubeTensor),
    /// Sets these merged rows to zero (possibly none).
    Zero(core::ops::Range<usize>),
}

/// The merge gather's launch, with its [`MergeExtra`] in the same launch.
fn merge_rows(
    [merged_k, merged_v]: [CubeTensor; 2],
    [ring_k, ring_v]: [CubeTensor; 2],
    extra: MergeExtra,
    rows: CubeTensor,
    [cos, sin]: [CubeTensor; 2],
    dst_start: usize,
) -> (CubeTensor, CubeTensor, Option<CubeTensor>) {
    // Written in place: a shared or strided buffer is first copied into one of its own.
    let own = |t: CubeTensor| {
        if t.can_mut() && t.is_contiguous() && offset_elems(&t) == 0 {
            t
        } else {
            let c = into_contiguous(t);
            if c.can_mut() { c } else { c.copy() }
        }
    };
    let merged_k = own(merged_k);
    let merged_v = own(merged_v);
    // The source rows are read where they are (the loop's Q/K/V are views of the packed QKV
    // output): only the head dim must be unit-strided.
    let ring_k = inner_unit(ring_k);
    let ring_v = inner_unit(ring_v);
    let (q, zeroed) = match extra {
        MergeExtra::Query(q) => (Some(inner_unit(q)), 0..0),
        MergeExtra::Zero(rows) => (None, rows),
    };
    let rows = into_contiguous(rows);
    let cos = into_contiguous(cos);
    let sin = into_contiguous(sin);
    let d = merged_k.meta.shape();
    let (heads, hd) = (d[1], d[2]);
    let plan_rows = rows.meta.shape()[0];
    let half = hd / 2;
    // Unit axes carry stale strides: any value that divides cleanly.
    let row_head = |t: &CubeTensor| {
        let (d, s) = (t.meta.shape(), t.meta.strides());
        [0, 1].map(|i| if d[i] == 1 { 0 } else { s[i] })
    };
    let (ks, vs) = (row_head(&ring_k), row_head(&ring_v));
    let qs = q.as_ref().map_or([0, 0], row_head);
    let q_offset = q.as_ref().map_or(0, offset_elems);
    let vector = pick_vector(
        merged_k.dtype.size().max(4),
        &[
            half,
            offset_elems(&ring_k),
            offset_elems(&ring_v),
            offset_elems(&cos),
            offset_elems(&sin),
            ks[0],
            ks[1],
            vs[0],
            vs[1],
            qs[0],
            qs[1],
            q_offset,
        ],
    );
    let tys = [elem(&merged_k), elem(&rows)];
    let client = merged_k.client.clone();
    let Some(q) = q else {
        merge::launch_merge(
            &client,
            merged_k.clone().binding(),
            merged_v.clone().binding(),
            ring_k.binding(),
            ring_v.binding(),
            rows.binding(),
            cos.binding(),
            sin.binding(),
            [plan_rows, heads, half, dst_start],
            [zeroed.start, zeroed.len()],
            [ks, vs],
            vector,
            tys,
        );
        return (merged_k, merged_v, None);
    };
    let q_heads = q.meta.shape()[1];
    let q_out = empty_like(&q, vec![plan_rows, q_heads, hd], q.dtype);
    merge::launch_merge_query(
        &client,
        [
            merged_k.clone().binding(),
            merged_v.clone().binding(),
            q_out.clone().binding(),
        ],
        [ring_k.binding(), ring_v.binding(), q.binding()],
        rows.binding(),
        cos.binding(),
        sin.binding(),
        [plan_rows, heads, q_heads, half, dst_start],
        [ks, vs, qs],
        vector,
        tys,
    );
    (merged_k, merged_v, Some(q_out))
}

/// The kernels' comptime code of an activation.
fn act_code(act: GluActivation) -> u32 {
    match act {
        GluActivation::GeluTanh => elementwise::ACT_GELU_TANH,
        GluActivation::Silu => elementwise::ACT_SILU,
    }
}

/// LayerNorm on cubecl tensors: `x` rows read in place when their inner stride is 1 (any row
/// stride), `gamma`/`beta` made contiguous, one launch.
fn layer_norm(
    x: CubeTensor,
    gamma: CubeTensor,
    beta: Option<CubeTensor>,
    epsilon: f64,
) -> CubeTensor {
    let x = inner_unit(x);
    let gamma = into_contiguous(gamma);
    let beta = beta.map(into_contiguous);
    let (rows, d, x_stride) = rows_of(&x);
    let mut multiples = vec![d, x_stride, offset_elems(&x), offset_elems(&gamma)];
    multiples.extend(beta.as_ref().map(offset_elems));
    let vector = pick_vector(x.dtype.size().max(gamma.dtype.size()), &multiples);
    let out = empty_like(&x, vec![rows, d], x.dtype);
    let norm = LayerNormRows {
        rows,
        d,
        x_stride,
        epsilon: epsilon as f32,
        vector,
    };
    let tys = [elem(&x), elem(&gamma)];
    norm.launch(
        &x.client,
        x.clone().binding(),
        gamma.binding(),
        beta.map(|b| b.binding()),
        out.clone().binding(),
        tys,
    );
    out
}

/// The projection GEMM on cubecl tensors: operands made to fit ([`row_major_16b`]), then
/// cuBLASLt when `cublas` and it runs, else the tensor-core GEMM (the plan for the device, an
/// f32 workspace when K is split, the launch).
fn linear(x: CubeTensor, w: CubeTensor, bias: Option<CubeTensor>, cublas: bool) -> CubeTensor {
    linear_with(x, w, bias, cublas, None)
}

/// [`linear`], or with `glu` the packed `[gate | up]` GEMM writing `act(gate)·up` (the
/// tensor-core GEMM only; the caller checked that its plan takes the GLU).
fn linear_with(
    x: CubeTensor,
    w: CubeTensor,
    bias: Option<CubeTensor>,
    cublas: bool,
    glu: Option<GluActivation>,
) -> CubeTensor {
    let x = row_major_16b(x);
    let w = row_major_16b(w);
    let bias = bias.map(into_contiguous);
    let (m, k, lda) = rows_of(&x);
    let (_, n, ldb) = rows_of(&w);
    let client = x.client.clone();
    let f16 = x.dtype == DType::F16;
    let sms = precompiled::sms(&client);
    let mut plan = crate::switch::gemm_plan([m, n, k], lda, ldb, bias.is_some(), f16, sms)
        .expect("linear: K and N are multiples of 8 and the layouts were made to fit");
    if let Some(act) = glu {
        plan = plan
            .with_glu(act)
            .expect("linear_glu: the caller checked that the plan takes the GLU");
    }
    let out = empty_like(&x, vec![m, plan.out_cols()], x.dtype);
    let lt = LtProblem::row_major([m, n, k], lda, ldb, bias.is_some(), f16);
    if cublas && glu.is_none() && crate::cublas::try_gemm(&x, &w, bias.as_ref(), &out, &lt) {
        return out;
    }
    let workspace = (plan.workspace_len() > 0).then(|| workspace(&x, plan.workspace_len()));
    gemm_tc::launch_tc_gemm(
        &client,
        &plan,
        x.handle.clone(),
        w.handle.clone(),
        bias.map(|b| b.handle),
        out.handle.clone(),
        workspace.map(|ws| ws.handle),
    );
    out
}

/// The fused MLP ([`FusedOps::mlp_glu`]): `x` as rows the GEMM reads, the weights contiguous
/// (as loaded), the scratch and partials from the pool, this thread's counters.
fn mlp_glu(x: CubeTensor, wgu: CubeTensor, wd: CubeTensor, act: GluActivation) -> CubeTensor {
    let x = row_major_16b(x);
    let (wgu, wd) = (into_contiguous(wgu), into_contiguous(wd));
    let (m, d, ldx) = rows_of(&x);
    let f = wd.meta.shape()[0];
    let client = x.client.clone();
    let plan = crate::switch::mlp_plan(
        [m, d, f],
        ldx,
        x.dtype == DType::F16,
        act,
        precompiled::sms(&client),
    )
    .expect("mlp_glu: the caller checked that the plan takes it");
    let out = empty_like(&x, vec![m, d], x.dtype);
    let g = empty_like(&x, vec![m, f], x.dtype);
    let ws = (plan.workspace_len() > 0).then(|| workspace(&x, plan.workspace_len()));
    mlp_tc::launch_tc_mlp(
        &client,
        &plan,
        mlp_tc::MlpBuffers {
            x: x.handle.clone(),
            wgu: wgu.handle.clone(),
            wd: wd.handle.clone(),
            g: g.handle.clone(),
            ws: ws.map_or_else(|| g.handle.clone(), |w| w.handle),
            counters: mlp_counters(&x),
            out: out.handle.clone(),
        },
    );
    out
}

/// This thread's zeroed fused-MLP counters on `like`'s device. cubecl runs one stream per
/// calling thread, so two launches that share them never run at once; every launch leaves them
/// zero for the next, so they are made once and kept.
fn mlp_counters(like: &CubeTensor) -> cubecl::server::Handle {
    use std::cell::RefCell;
    thread_local! {
        static COUNTERS: RefCell<Vec<(burn_cubecl::CubeDevice, cubecl::server::Handle)>> =
            const { RefCell::new(Vec::new()) };
    }
    COUNTERS.with(|c| {
        let mut all = c.borrow_mut();
        if let Some((_, h)) = all.iter().find(|(d, _)| *d == like.device) {
            return h.clone();
        }
        let zeros = [0u8; crate::mlp_plan::MLP_COUNTER_WORDS * 4];
        let h = like.client.create_from_slice(&zeros);
        all.push((like.device.clone(), h.clone()));
        h
    })
}

/// The L2 prefetch of the first `used` tensors. A tensor that is not one contiguous, 16-byte
/// aligned range of whole 16-byte units is left out (a hint: nothing is copied for it).
fn prefetch_l2(ts: [CubeTensor; crate::PREFETCH_RANGES], used: usize) {
    let client = ts[0].client.clone();
    let fits = |t: &CubeTensor| {
        let bytes = t.meta.shape().num_elements() * t.dtype.size();
        let aligned = t.handle.offset_start.unwrap_or(0).is_multiple_of(16);
        (t.is_contiguous() && aligned && bytes.is_multiple_of(16)).then_some(bytes)
    };
    let mut bytes = [0usize; crate::PREFETCH_RANGES];
    for (i, t) in ts.iter().enumerate().take(used) {
        bytes[i] = fits(t).unwrap_or(0);
    }
    let Some(plan) = crate::PrefetchPlan::new(bytes) else {
        return;
    };
    prefetch_l2::launch_prefetch_l2(&client, &plan, ts.map(|t| t.handle));
}

fn modulation(cond: CubeTensor, weight: CubeTensor, bias: Option<CubeTensor>) -> CubeTensor {
    let cond = into_contiguous(cond);
    let weight = into_contiguous(weight);
    let bias = bias.map(into_contiguous);
    let rows = cond.meta.shape()[0];
    let k = cond.meta.shape()[1];
    let n = weight.meta.shape()[1];
    let mut m = vec![n, offset_elems(&weight)];
    if let Some(b) = &bias {
        m.push(offset_elems(b));
    }
    let vector = pick_vector(weight.dtype.size(), &m);
    let out = empty_like(&weight, vec![rows, n], weight.dtype);
    let ty = elem(&weight);
    gemv::launch_gemv(
        &weight.client,
        cond.binding(),
        weight.clone().binding(),
        bias.map(|b| b.binding()),
        out.clone().binding(),
        [rows, k, n],
        vector,
        ty,
    );
    out
}

/// The fused residual + row norm ([`ResidualRowNorm`]): `x + y` (`x + y·gate` with a gate row
/// per batch element or one for all), then the norm of `mode`: `w` the gain `[D]` (Gemma/Llama)
/// or the scale rows with `shift` (adaptive). Returns (the sum, its norm), both `[rows, D]`.
#[allow(clippy::too_many_arguments)]
fn residual_norm(
    x: CubeTensor,
    y: CubeTensor,
    gate: Option<CubeTensor>,
    w: CubeTensor,
    shift: Option<CubeTensor>,
    mode: u32,
    rows_per_batch: usize,
    epsilon: f64,
) -> (CubeTensor, CubeTensor) {
    let x = inner_unit(x);
    let y = inner_unit(y);
    let gate = gate.map(inner_unit);
    let w = inner_unit(w);
    let shift = shift.map(inner_unit);
    let (rows, d, x_stride) = rows_of(&x);
    let (_, _, y_stride) = rows_of(&y);
    // One row (B = 1) broadcasts: its stride is 0.
    let row_stride = |t: &CubeTensor| {
        let (r, _, s) = rows_of(t);
        if r == 1 { 0 } else { s }
    };
    let gate_stride = gate.as_ref().map_or(0, row_stride);
    let mod_stride = if mode == MODE_ADAPTIVE {
        row_stride(&w)
    } else {
        0
    };
    let mut multiples = vec![
        d,
        x_stride,
        y_stride,
        gate_stride,
        mod_stride,
        offset_elems(&x),
        offset_elems(&y),
        offset_elems(&w),
    ];
    multiples.extend(gate.iter().chain(&shift).map(offset_elems));
    let vector = pick_vector(x.dtype.size().max(w.dtype.size()), &multiples);
    let sum = empty_like(&x, vec![rows, d], x.dtype);
    let out = empty_like(&x, vec![rows, d], x.dtype);
    let norm = ResidualRowNorm {
        rows,
        d,
        x_stride,
        y_stride,
        gate_stride,
        mod_stride,
        rows_per_batch: rows_per_batch.max(1),
        epsilon: epsilon as f32,
        mode,
        vector,
    };
    let tys = [elem(&x), elem(&w)];
    let shift = shift.unwrap_or_else(|| w.clone());
    norm.launch(
        &x.client,
        x.clone().binding(),
        y.binding(),
        gate.map(|g| g.binding()),
        w.binding(),
        shift.binding(),
        sum.clone().binding(),
        out.clone().binding(),
        tys,
    );
    (sum, out)
}

fn residual(
    x: CubeTensor,
    y: CubeTensor,
    gate: Option<CubeTensor>,
    rows_per_batch: usize,
) -> CubeTensor {
    let x = inner_unit(x);
    let y = inner_unit(y);
    let gate = gate.map(inner_unit);
    let (rows, cols, xs) = rows_of(&x);
    let (_, _, ys) = rows_of(&y);
    let (gs, go) = match &gate {
        Some(g) => {
            let (gr, _, gs) = rows_of(g);
            (if gr == 1 { 0 } else { gs }, offset_elems(g))
        }
        None => (0, 0),
    };
    let vector = pick_vector(
        x.dtype.size(),
        &[cols, xs, ys, gs, go, offset_elems(&x), offset_elems(&y)],
    );
    let out = empty_like(&x, vec![rows, cols], x.dtype);
    let ty = elem(&x);
    elementwise::launch_residual(
        &x.client.clone(),
        x.binding(),
        y.binding(),
        gate.map(|g| g.binding()),
        out.clone().binding(),
        [rows, cols, xs, ys, gs, rows_per_batch],
        vector,
        ty,
    );
    out
}

fn attention(
    q: CubeTensor,
    k: CubeTensor,
    v: CubeTensor,
    masked: Option<CubeTensor>,
) -> CubeTensor {
    let tensor_cores = crate::switch::tensor_cores_enabled()
        && precompiled::tensor_core_client(&q.client)
        && crate::tc_plan::attention_tensor_cores(q.dtype, q.meta.shape()[3]);
    // The tensor-core kernel reads 16-byte head rows: copy a view whose layout breaks them.
    let fit = |t: CubeTensor| {
        let t = inner_unit(t);
        if tensor_cores && !rows_16b(&t) {
            into_contiguous(t)
        } else {
            t
        }
    };
    let (q, k, v) = (fit(q), fit(k), fit(v));
    let qd = q.meta.shape().clone();
    let kd = k.meta.shape().clone();
    let (b, tq, h, hd) = (qd[0], qd[1], qd[2], qd[3]);
    let (tk, kvh) = (kd[1], kd[2]);
    let strides3 = |t: &CubeTensor| {
        let d = t.meta.shape();
        let s = t.meta.strides();
        let st = |i: usize| if d[i] == 1 { 0 } else { s[i] };
        [st(0), st(1), st(2)]
    };
    let (qs, ks, vs) = (strides3(&q), strides3(&k), strides3(&v));
    let mask = masked.map(into_contiguous);
    let mask_batch_stride = match &mask {
        Some(a) if a.meta.shape()[0] > 1 => tq * tk,
        _ => 0,
    };
    let sms = precompiled::sms(&q.client);
    let mask_ty = mask.as_ref().map(|a| {
        let ty = if a.dtype.size() == 1 {
            "unsigned char"
        } else {
            "unsigned int"
        };
        (ty, mask_batch_stride)
    });
    if tensor_cores
        && let Some(plan) = TcAttentionPlan::new(
            [b, tq, tk, h, kvh, hd],
            [qs, ks, vs],
            mask_ty,
            q.dtype == DType::F16,
            sms * crate::attention_ctas_per_sm(),
            crate::attention_min_keys(),
        )
        .map(|p| {
            p.with_part16(crate::attention_partials_16bit())
                .with_chains4(crate::attention_s_chains4())
                .with_double_buffer(crate::attention_double_buffer())
                .with_head_split(
                    crate::attention_head_split(),
                    sms * crate::attention_ctas_per_sm(),
                )
                .with_combine_lanes(crate::attention_combine_lanes())
                .with_kv_prefetch(crate::attention_kv_prefetch())
                .with_mask_lookahead(crate::attention_mask_lookahead())
                .with_kv_early(crate::attention_kv_early())
        })
    {
        let out = empty_like(&q, vec![b, tq, h, hd], q.dtype);
        let partials = (plan.splits > 1).then(|| workspace(&q, plan.partial_len()).handle);
        attention_tc::launch_tc_attention(
            &q.client.clone(),
            &plan,
            [q.handle.clone(), k.handle.clone(), v.handle.clone()],
            mask.map(|a| a.handle),
            out.handle.clone(),
            partials,
        );
        return out;
    }
    let plane = q.client.properties().hardware.plane_size_max.max(1) as usize;
    let mut m: Vec<usize> = vec![
        hd / plane,
        offset_elems(&q),
        offset_elems(&k),
        offset_elems(&v),
    ];
    m.extend(qs);
    m.extend(ks);
    m.extend(vs);
    let vector = pick_vector(q.dtype.size(), &m);
    let shape = AttentionShape {
        batch: b,
        tq,
        tk,
        heads: h,
        kv_heads: kvh,
        head_dim: hd,
        q_strides: qs,
        k_strides: ks,
        v_strides: vs,
        mask_batch_stride,
        vector,
    };
    let out = empty_like(&q, vec![b, tq, h, hd], q.dtype);
    let ty = elem(&q);
    shape.launch(
        &q.client.clone(),
        q.binding(),
        k.binding(),
        v.binding(),
        mask.map(|a| {
            let t = elem(&a);
            (a.binding(), t)
        }),
        out.clone().binding(),
        ty,
    );
    out
}
