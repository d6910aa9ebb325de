//! The merge gather: ring rows into the merged buffer in logical order, keys rotated (RoPE fused
//! into the copy), values copied, in place. The source rows may be strided (the expert's K/V
//! columns of the packed QKV output, which the denoising loop writes into `D` this way).

use cubecl::prelude::*;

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
    total: u32,
    heads: u32,
    half_v: u32,
    dst_start: u32,
    k_strides: Sequence<u32>,
    v_strides: Sequence<u32>,
    #[define(E, I)] _dtypes: [ElemType; 2],
) {
    let pos =
        (CUBE_POS_Y * CUBE_COUNT_X + CUBE_POS_X) as usize * CUBE_DIM as usize + UNIT_POS as usize;
    if pos >= total as usize {
        terminate!();
    }
    let i = pos % half_v as usize;
    let rest = pos / half_v as usize;
    let h = rest % heads as usize;
    let r = rest / heads as usize;
    let head_v = 2 * half_v as usize;
    let src_row = usize::cast_from(rows[r]);
    let ks = src_row * k_strides[0] as usize + h * k_strides[1] as usize + i;
    let vs = src_row * v_strides[0] as usize + h * v_strides[1] as usize + i;
    let dst = ((dst_start as usize + r) * heads as usize + h) * head_v + i;
    let x1 = Vector::<f32, N>::cast_from(ring_k[ks]);
    let x2 = Vector::<f32, N>::cast_from(ring_k[ks + half_v as usize]);
    let c = cos[r * half_v as usize + i];
    let s = sin[r * half_v as usize + i];
    merged_k[dst] = Vector::cast_from(x1 * c - x2 * s);
    merged_k[dst + half_v as usize] = Vector::cast_from(x2 * c + x1 * s);
    merged_v[dst] = ring_v[vs];
    merged_v[dst + half_v as usize] = ring_v[vs + half_v as usize];
}

/// Gathers `plan_rows` rows (`rows[r]` of the ring) into merged rows `dst_start + r`; the merged
/// buffers contiguous `[*, heads, 2·half]`, the ring's K and V rows `2·half` wide with inner
/// stride 1 at element strides `(row, head)` `k_strides`, `v_strides` (multiples of `vector`),
/// `cos`/`sin` `[plan_rows, half]` f32.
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
    let total = plan_rows * heads * half_v;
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
        total as u32,
        heads as u32,
        half_v as u32,
        dst_start as u32,
        seq(k_strides),
        seq(v_strides),
        [e, i],
    );
}
