//! Elementwise kernels over strided row views: the activation, the gated activation, the gated
//! residual, RoPE.
//!
//! Each reads its inputs once and writes a contiguous output once; the intermediate roundings to
//! the activation dtype that the references perform (the activation before `·up`, `y·gate` before
//! `x +`) are kept, so bf16 results differ from the references only by f32-vs-CPU transcendentals.

use cubecl::prelude::*;

use super::{flat_pos, grid_1d};

/// tanh GELU on the gate branch.
pub const ACT_GELU_TANH: u32 = 0;
/// SiLU on the gate branch.
pub const ACT_SILU: u32 = 1;

/// Units per cube of the elementwise kernels (capped by the device).
const UNITS: usize = 256;

fn units(client: &Client) -> usize {
    UNITS.min(client.properties().hardware.max_units_per_cube.max(1) as usize)
}

/// `act(g)` in f32: tanh GELU or SiLU.
#[cube]
fn activate<N: Size>(g: Vector<f32, N>, #[comptime] act: u32) -> Vector<f32, N> {
    if comptime!(act == ACT_GELU_TANH) {
        let cube = g * g * g;
        let inner = (g + cube * Vector::new(0.044715)) * Vector::new(0.797_884_6);
        g * Vector::new(0.5) * (inner.tanh() + Vector::new(1.0))
    } else {
        g / (Vector::new(1.0) + (Vector::new(0.0) - g).exp())
    }
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn glu_kernel<E: Float, N: Size>(
    gate: &Tensor<Vector<E, N>>,
    up: &Tensor<Vector<E, N>>,
    out: &mut Tensor<Vector<E, N>>,
    total: u32,
    cols: u32,
    gate_stride: u32,
    up_stride: u32,
    #[comptime] act: u32,
    #[define(E)] _dtype: ElemType,
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    let row = pos / cols as usize;
    let col = pos % cols as usize;
    let g = Vector::<f32, N>::cast_from(gate[row * gate_stride as usize + col]);
    let a = activate(g, act);
    // The reference casts the activation back to the activation dtype before the product.
    let a = Vector::<f32, N>::cast_from(Vector::<E, N>::cast_from(a));
    let u = Vector::<f32, N>::cast_from(up[row * up_stride as usize + col]);
    out[pos] = Vector::cast_from(a * u);
}

/// `act(gate)·up` over `[rows, cols]` (cols in elements), strides in elements, `out` contiguous.
#[allow(clippy::too_many_arguments)]
pub fn launch_glu(
    client: &Client,
    gate: TensorBinding,
    up: TensorBinding,
    out: TensorBinding,
    [rows, cols, gate_stride, up_stride]: [usize; 4],
    vector: usize,
    act: u32,
    dtype: ElemType,
) {
    let cols_v = cols / vector;
    let total = rows * cols_v;
    let u = units(client);
    glu_kernel::launch(
        client,
        grid_1d(total.div_ceil(u)),
        CubeDim::new_1d(u as u32),
        vector,
        gate.into_tensor_arg(),
        up.into_tensor_arg(),
        out.into_tensor_arg(),
        total as u32,
        cols_v as u32,
        (gate_stride / vector) as u32,
        (up_stride / vector) as u32,
        act,
        dtype,
    );
}

#[cube(launch)]
fn activation_kernel<E: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    out: &mut Tensor<Vector<E, N>>,
    total: u32,
    cols: u32,
    x_stride: u32,
    #[comptime] act: u32,
    #[define(E)] _dtype: ElemType,
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    let row = pos / cols as usize;
    let col = pos % cols as usize;
    let v = Vector::<f32, N>::cast_from(x[row * x_stride as usize + col]);
    out[pos] = Vector::cast_from(activate(v, act));
}

/// `act(x)` over `[rows, cols]` (cols in elements), `x` rows `x_stride` elements apart, `out`
/// contiguous; one rounding to the activation dtype, as the reference's f32 evaluation.
pub fn launch_activation(
    client: &Client,
    x: TensorBinding,
    out: TensorBinding,
    [rows, cols, x_stride]: [usize; 3],
    vector: usize,
    act: u32,
    dtype: ElemType,
) {
    let cols_v = cols / vector;
    let total = rows * cols_v;
    let u = units(client);
    activation_kernel::launch(
        client,
        grid_1d(total.div_ceil(u)),
        CubeDim::new_1d(u as u32),
        vector,
        x.into_tensor_arg(),
        out.into_tensor_arg(),
        total as u32,
        cols_v as u32,
        (x_stride / vector) as u32,
        act,
        dtype,
    );
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn residual_kernel<E: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    y: &Tensor<Vector<E, N>>,
    gate: &Tensor<Vector<E, N>>,
    out: &mut Tensor<Vector<E, N>>,
    total: u32,
    cols: u32,
    x_stride: u32,
    y_stride: u32,
    gate_stride: u32,
    rows_per_batch: u32,
    #[comptime] has_gate: bool,
    #[define(E)] _dtype: ElemType,
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    let row = pos / cols as usize;
    let col = pos % cols as usize;
    let xv = Vector::<f32, N>::cast_from(x[row * x_stride as usize + col]);
    let yv = y[row * y_stride as usize + col];
    if comptime!(has_gate) {
        let g = gate[(row / rows_per_batch as usize) * gate_stride as usize + col];
        // `y·gate` is one op of the reference: rounded to the activation dtype before the add.
        let t = Vector::<E, N>::cast_from(
            Vector::<f32, N>::cast_from(yv) * Vector::<f32, N>::cast_from(g),
        );
        out[pos] = Vector::cast_from(xv + Vector::<f32, N>::cast_from(t));
    } else {
        out[pos] = Vector::cast_from(xv + Vector::<f32, N>::cast_from(yv));
    }
}

/// `x + y·gate` (or `x + y`) over `[rows, cols]`; gate row `r / rows_per_batch` at stride
/// `gate_stride` (0 = one row for all).
#[allow(clippy::too_many_arguments)]
pub fn launch_residual(
    client: &Client,
    x: TensorBinding,
    y: TensorBinding,
    gate: Option<TensorBinding>,
    out: TensorBinding,
    [rows, cols, x_stride, y_stride, gate_stride, rows_per_batch]: [usize; 6],
    vector: usize,
    dtype: ElemType,
) {
    let cols_v = cols / vector;
    let total = rows * cols_v;
    let u = units(client);
    let has_gate = gate.is_some();
    let gate = gate.unwrap_or_else(|| y.clone());
    residual_kernel::launch(
        client,
        grid_1d(total.div_ceil(u)),
        CubeDim::new_1d(u as u32),
        vector,
        x.into_tensor_arg(),
        y.into_tensor_arg(),
        gate.into_tensor_arg(),
        out.into_tensor_arg(),
        total as u32,
        cols_v as u32,
        (x_stride / vector) as u32,
        (y_stride / vector) as u32,
        (gate_stride / vector) as u32,
        rows_per_batch.max(1) as u32,
        has_gate,
        dtype,
    );
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn rope_kernel<E: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    cos: &Tensor<Vector<f32, N>>,
    sin: &Tensor<Vector<f32, N>>,
    out: &mut Tensor<Vector<E, N>>,
    total: u32,
    seq: u32,
    heads: u32,
    half_v: u32,
    stride_l: u32,
    stride_s: u32,
    stride_h: u32,
    #[define(E)] _dtype: ElemType,
) {
    let pos = flat_pos();
    if pos >= total as usize {
        terminate!();
    }
    let i = pos % half_v as usize;
    let rest = pos / half_v as usize;
    let h = rest % heads as usize;
    let rest = rest / heads as usize;
    let s = rest % seq as usize;
    let l = rest / seq as usize;
    let src = l * stride_l as usize + s * stride_s as usize + h * stride_h as usize + i;
    let x1 = Vector::<f32, N>::cast_from(x[src]);
    let x2 = Vector::<f32, N>::cast_from(x[src + half_v as usize]);
    let c = cos[s * half_v as usize + i];
    let sn = sin[s * half_v as usize + i];
    let dst = ((l * seq as usize + s) * heads as usize + h) * 2 * half_v as usize + i;
    out[dst] = Vector::cast_from(x1 * c - x2 * sn);
    out[dst + half_v as usize] = Vector::cast_from(x2 * c + x1 * sn);
}

/// Rotate-half RoPE of `x` `[lead, seq, heads, 2·half]` (element strides `stride_l`,
/// `stride_s`, `stride_h`, inner stride 1) with `cos`/`sin` `[seq, half]` f32 contiguous, into
/// `out` contiguous.
#[allow(clippy::too_many_arguments)]
pub fn launch_rope(
    client: &Client,
    x: TensorBinding,
    cos: TensorBinding,
    sin: TensorBinding,
    out: TensorBinding,
    [lead, seq, heads, half, stride_l, stride_s, stride_h]: [usize; 7],
    vector: usize,
    dtype: ElemType,
) {
    let half_v = half / vector;
    let total = lead * seq * heads * half_v;
    let u = units(client);
    rope_kernel::launch(
        client,
        grid_1d(total.div_ceil(u)),
        CubeDim::new_1d(u as u32),
        vector,
        x.into_tensor_arg(),
        cos.into_tensor_arg(),
        sin.into_tensor_arg(),
        out.into_tensor_arg(),
        total as u32,
        seq as u32,
        heads as u32,
        half_v as u32,
        (stride_l / vector) as u32,
        (stride_s / vector) as u32,
        (stride_h / vector) as u32,
        dtype,
    );
}
