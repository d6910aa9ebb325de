//! The merge gather: ring rows into the merged buffer in logical order, keys rotated (RoPE fused
//! into the copy), values copied, in place. The source rows may be strided (the expert's K/V
//! columns of the packed QKV output, which the denoising loop writes into `D` this way), and the
//! loop's queries may be rotated in the same launch.

use cubecl::prelude::*;

use super::flat_pos;

/// Rotate-half of one head's element pair `i`, `i + half` (`x[src..]` → `out[dst..]`) in f32,
/// with `c`, `s` of its row: the RoPE kernel's expression. NVRTC may contract it into FMAs
/// differently in each kernel, so on a GPU the two can be one rounding apart (kernel-selftest's
/// `merge_query.q` measured it on an H100).
#[cube]
fn rotate_pair<E: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    src: usize,
    out: &mut Tensor<Vector<E, N>>,
    dst: usize,
    c: Vector<f32, N>,
    s: Vector<f32, N>,
    half_v: usize,
) {
    let x1 = Vector::<f32, N>::cast_from(x[src]);
    let x2 = Vector::<f32, N>::cast_from(x[src + half_v]);
    out[dst] = Vector::cast_from(x1 * c - x2 * s);
    out[dst + half_v] = Vector::cast_from(x2 * c + x1 * s);
}

/// Unit `pos` of the K/V part: plan row `r`, kv head `h`, pair `i`.
#[cube]
#[allow(clippy::too_many_arguments)]
fn gather_kv<E: Float, I: Int, N: Size>(
    merged_k: &mut Tensor<Vector<E, N>>,
    merged_v: &mut Tensor<Vector<E, N>>,
    ring_k: &Tensor<Vector<E, N>>,
    ring_v: &Tensor<Vector<E, N>>,
    rows: &Tensor<I>,
    cos: &Tensor<Vector<f32, N>>,
    sin: &Tensor<Vector<f32, N>>,
    pos: usize,
    heads: usize,
    half_v: usize,
    dst_start: usize,
    k_strides: &Sequence<u32>,
    v_strides: &Sequence<u32>,
) {
    let i = pos % half_v;
    let rest = pos / half_v;
    let h = rest % heads;
    let r = rest / heads;
    let src_row = usize::cast_from(rows[r]);
    let ks = src_row * k_strides[0] as usize + h * k_strides[1] as usize + i;
    let vs = src_row * v_strides[0] as usize + h * v_strides[1] as usize + i;
    let dst = ((dst_start + r) * heads + h) * 2 * half_v + i;
    let c = cos[r * half_v + i];
    let s = sin[r * half_v + i];
    rotate_pair(ring_k, ks, merged_k, dst, c, s, half_v);
    merged_v[dst] = ring_v[vs];
    merged_v[dst + half_v] = ring_v[vs + half_v];
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn merge_kernel<E: Float, I: Int, N: Size>(
    merged_k: &mut Tensor<Vector<E, N>>,
    merged_v: &mut Tensor<Vector<E, N>>,
    ring_k: &Tensor<Vector<E, N>>,
    ring_v: &Tensor<Vector<E, N>>,
    rows: &Tensor<I>,
    cos: &Tensor<Vector<f32, N>>,
    sin: &Tensor<Vector<f32, N>>,
    kv_total: u32,
    total: u32,
    heads: u32,
    half_v: u32,
    dst_start: u32,
    zero_start: u32,
    k_strides: Sequence<u32>,
    v_strides: Sequence<u32>,
    #[define(E, I)] _dtypes: [ElemType; 2],
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    if pos < kv_total as usize {
        gather_kv(
            merged_k,
            merged_v,
            ring_k,
            ring_v,
            rows,
            cos,
            sin,
            pos,
            heads as usize,
            half_v as usize,
            dst_start as usize,
            &k_strides,
            &v_strides,
        );
    } else {
        // The zeroed rows (the merge's `D`): merged row `zero_start + r`, head `h`, pair `i`.
        let p = pos - kv_total as usize;
        let half_v = half_v as usize;
        let i = p % half_v;
        let rest = p / half_v;
        let h = rest % heads as usize;
        let r = rest / heads as usize;
        let dst = ((zero_start as usize + r) * heads as usize + h) * 2 * half_v + i;
        let zero = Vector::<E, N>::cast_from(Vector::<f32, N>::new(0.0));
        merged_k[dst] = zero;
        merged_k[dst + half_v] = zero;
        merged_v[dst] = zero;
        merged_v[dst + half_v] = zero;
    }
}

/// [`merge_kernel`] plus the queries of the same rows: units past the K/V part's `kv_total`
/// rotate `q` (plan row `r`, query head `h`, at the plan row's cos/sin) into `q_out`
/// `[rows, q_heads, hd]` contiguous. The denoising loop's one launch for RoPE of Q and K and the
/// `D` write.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn merge_query_kernel<E: Float, I: Int, N: Size>(
    merged_k: &mut Tensor<Vector<E, N>>,
    merged_v: &mut Tensor<Vector<E, N>>,
    q_out: &mut Tensor<Vector<E, N>>,
    ring_k: &Tensor<Vector<E, N>>,
    ring_v: &Tensor<Vector<E, N>>,
    q: &Tensor<Vector<E, N>>,
    rows: &Tensor<I>,
    cos: &Tensor<Vector<f32, N>>,
    sin: &Tensor<Vector<f32, N>>,
    kv_total: u32,
    total: u32,
    heads: u32,
    q_heads: u32,
    half_v: u32,
    dst_start: u32,
    k_strides: Sequence<u32>,
    v_strides: Sequence<u32>,
    q_strides: Sequence<u32>,
    #[define(E, I)] _dtypes: [ElemType; 2],
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    if pos < kv_total as usize {
        gather_kv(
            merged_k,
            merged_v,
            ring_k,
            ring_v,
            rows,
            cos,
            sin,
            pos,
            heads as usize,
            half_v as usize,
            dst_start as usize,
            &k_strides,
            &v_strides,
        );
    } else {
        let p = pos - kv_total as usize;
        let half_v = half_v as usize;
        let i = p % half_v;
        let rest = p / half_v;
        let h = rest % q_heads as usize;
        let r = rest / q_heads as usize;
        let src = r * q_strides[0] as usize + h * q_strides[1] as usize + i;
        let dst = (r * q_heads as usize + h) * 2 * half_v + i;
        let c = cos[r * half_v + i];
        let s = sin[r * half_v + i];
        rotate_pair(q, src, q_out, dst, c, s, half_v);
    }
}

/// Gathers `plan_rows` rows (`rows[r]` of the ring) into merged rows `dst_start + r` and sets
/// merged rows `zero_start..zero_start + zero_rows` to zero; the merged buffers contiguous
/// `[*, heads, 2·half]`, the ring's K and V rows `2·half` wide with inner stride 1 at element
/// strides `(row, head)` `k_strides`, `v_strides` (multiples of `vector`), `cos`/`sin`
/// `[plan_rows, half]` f32.
#[allow(clippy::too_many_arguments)]
pub fn launch_merge(
    client: &Client,
    merged_k: TensorBinding,
    merged_v: TensorBinding,
    ring_k: TensorBinding,
    ring_v: TensorBinding,
    rows: TensorBinding,
    cos: TensorBinding,
    sin: TensorBinding,
    [plan_rows, heads, half, dst_start]: [usize; 4],
    [zero_start, zero_rows]: [usize; 2],
    [k_strides, v_strides]: [[usize; 2]; 2],
    vector: usize,
    [e, i]: [ElemType; 2],
) {
    let half_v = half / vector;
    let seq = |s: [usize; 2]| {
        s.map(|x| (x / vector) as u32)
            .into_iter()
            .collect::<SequenceArg<u32>>()
    };
    let kv_total = plan_rows * heads * half_v;
    let total = kv_total + zero_rows * heads * half_v;
    let units = 256.min(client.properties().hardware.max_units_per_cube.max(1) as usize);
    merge_kernel::launch(
        client,
        super::grid_1d(total.div_ceil(units)),
        CubeDim::new_1d(units as u32),
        vector,
        merged_k.into_tensor_arg(),
        merged_v.into_tensor_arg(),
        ring_k.into_tensor_arg(),
        ring_v.into_tensor_arg(),
        rows.into_tensor_arg(),
        cos.into_tensor_arg(),
        sin.into_tensor_arg(),
        kv_total as u32,
        total as u32,
        heads as u32,
        half_v as u32,
        dst_start as u32,
        zero_start as u32,
        seq(k_strides),
        seq(v_strides),
        [e, i],
    );
}

/// [`launch_merge`] plus RoPE of the same rows' queries: `q` `[plan_rows, q_heads, 2·half]` with
/// inner stride 1 at element strides `(row, head)` `q_strides` (multiples of `vector`) → `q_out`
/// contiguous, rotated at the plan rows' cos/sin. One launch.
#[allow(clippy::too_many_arguments)]
pub fn launch_merge_query(
    client: &Client,
    [merged_k, merged_v, q_out]: [TensorBinding; 3],
    [ring_k, ring_v, q]: [TensorBinding; 3],
    rows: TensorBinding,
    cos: TensorBinding,
    sin: TensorBinding,
    [plan_rows, heads, q_heads, half, dst_start]: [usize; 5],
    [k_strides, v_strides, q_strides]: [[usize; 2]; 3],
    vector: usize,
    [e, i]: [ElemType; 2],
) {
    let half_v = half / vector;
    let seq = |s: [usize; 2]| {
        s.map(|x| (x / vector) as u32)
            .into_iter()
            .collect::<SequenceArg<u32>>()
    };
    let kv_total = plan_rows * heads * half_v;
    let total = kv_total + plan_rows * q_heads * half_v;
    let units = 256.min(client.properties().hardware.max_units_per_cube.max(1) as usize);
    merge_query_kernel::launch(
        client,
        super::grid_1d(total.div_ceil(units)),
        CubeDim::new_1d(units as u32),
        vector,
        merged_k.into_tensor_arg(),
        merged_v.into_tensor_arg(),
        q_out.into_tensor_arg(),
        ring_k.into_tensor_arg(),
        ring_v.into_tensor_arg(),
        q.into_tensor_arg(),
        rows.into_tensor_arg(),
        cos.into_tensor_arg(),
        sin.into_tensor_arg(),
        kv_total as u32,
        total as u32,
        heads as u32,
        q_heads as u32,
        half_v as u32,
        dst_start as u32,
        seq(k_strides),
        seq(v_strides),
        seq(q_strides),
        [e, i],
    );
}

/// The CUDA C++ of both merge kernels for bf16 rows of `vector` elements per access (the loop's
/// and the merge's: 4), as cubecl compiles them on an sm_90 device ([`super::offline`]).
pub fn cuda_sources(vector: usize) -> Vec<(String, String)> {
    use super::offline::{cuda_source, device, sequence_arg, settings, target, tensor_arg};
    let t = tensor_arg;
    let dtypes = [
        ElemType::Float(cubecl::ir::FloatKind::BF16),
        ElemType::Int(cubecl::ir::IntKind::I32),
    ];
    let merge = merge_kernel::MergeKernel::new(
        settings(256),
        device(),
        target(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        (),
        (),
        (),
        (),
        (),
        (),
        sequence_arg(2),
        sequence_arg(2),
        vector,
        dtypes,
    );
    let query = merge_query_kernel::MergeQueryKernel::new(
        settings(256),
        device(),
        target(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        t(),
        (),
        (),
        (),
        (),
        (),
        (),
        sequence_arg(2),
        sequence_arg(2),
        sequence_arg(2),
        vector,
        dtypes,
    );
    vec![
        ("merge_bf16".to_string(), cuda_source(&merge)),
        ("merge_query_bf16".to_string(), cuda_source(&query)),
    ]
}
