//! FlashNorm: one-pass RMSNorm rows with f32 statistics, and the adaptive variant.
//!
//! One cube per row. Each unit squares and sums its vectors in f32, a plane sum and a
//! shared-memory sum over planes give the row's mean square, and the same units write the
//! normalised row (their second read of the row hits L1). Modes mirror the references:
//! Gemma `(x·r)·(1 + w)` then one cast; Llama `cast(x·r)·cast(w)` in the activation dtype;
//! adaptive `(x·r)·(1 + scale) + shift` then one cast.
//!
//! [`ResidualRowNorm`] fuses the residual add before a Gemma/Llama norm: it writes the rounded
//! sum `x + y` (the next residual stream) and the normalised sum, in one launch instead of two.
//!
//! LayerNorm has its own kernel ([`LayerNormRows`]): it needs two reductions, the mean and then
//! the variance of `x − mean` (a second pass, not `E[x²] − E[x]²`, which cancels in f32 for rows
//! whose mean is large against their spread), before the third pass writes the row.

use cubecl::prelude::*;

use super::{Topology, grid_1d, plane_total};

/// Gemma's `(1 + w)` gain.
pub const MODE_GEMMA: u32 = 0;
/// Llama's plain `w` gain, applied after the cast.
pub const MODE_LLAMA: u32 = 1;
/// Pi0.5's `(1 + scale)·… + shift`.
pub const MODE_ADAPTIVE: u32 = 2;

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn row_norm_kernel<E: Float, W: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    w: &Tensor<Vector<W, N>>,
    shift: &Tensor<Vector<W, N>>,
    out: &mut Tensor<Vector<E, N>>,
    rows: u32,
    d_vec: u32,
    x_stride: u32,
    mod_stride: u32,
    rows_per_batch: u32,
    d: f32,
    eps: f32,
    #[comptime] mode: u32,
    #[comptime] plane: usize,
    #[comptime] planes: usize,
    #[define(E, W)] _dtypes: [ElemType; 2],
) {
    let row = (CUBE_POS_Y * CUBE_COUNT_X + CUBE_POS_X) as usize;
    if row >= rows as usize {
        terminate!();
    }
    let base = row * x_stride as usize;
    let mut acc = Vector::<f32, N>::new(0.0);
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let v = Vector::<f32, N>::cast_from(x[base + j]);
        acc += v * v;
        j += CUBE_DIM as usize;
    }
    let partial = plane_total(acc.vector_sum(), plane);
    let mut smem = Shared::<[f32]>::new_slice(planes);
    // The first unit of each plane holds its plane's sum.
    let unit = UNIT_POS as usize;
    let slot = unit / plane;
    if slot * plane == unit {
        smem[slot] = partial;
    }
    sync_cube();
    let mut total = 0.0f32;
    for p in 0..planes {
        total += smem[p];
    }
    let r = 1.0f32 / (total / d + eps).sqrt();
    let mbase = (row / rows_per_batch as usize) * mod_stride as usize;
    let obase = row * d_vec as usize;
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let n = Vector::<f32, N>::cast_from(x[base + j]) * Vector::new(r);
        out[obase + j] = gained::<E, W, N>(n, w, shift, j, mbase, mode);
        j += CUBE_DIM as usize;
    }
}

/// The normalised vector `n` (f32) at element vector `j` with the mode's gain, rounded to the
/// activation dtype: Gemma `n·(1 + w)` then one cast; Llama `cast(n)·cast(w)`; adaptive
/// `n·(1 + scale) + shift` from the modulation row at `mbase`, then one cast.
#[cube]
fn gained<E: Float, W: Float, N: Size>(
    n: Vector<f32, N>,
    w: &Tensor<Vector<W, N>>,
    shift: &Tensor<Vector<W, N>>,
    j: usize,
    mbase: usize,
    #[comptime] mode: u32,
) -> Vector<E, N> {
    if comptime!(mode == MODE_GEMMA) {
        let g = Vector::<f32, N>::cast_from(w[j]) + Vector::new(1.0);
        Vector::cast_from(n * g)
    } else if comptime!(mode == MODE_LLAMA) {
        let nc = Vector::<E, N>::cast_from(n);
        let wc = Vector::<E, N>::cast_from(w[j]);
        let prod = Vector::<f32, N>::cast_from(nc) * Vector::<f32, N>::cast_from(wc);
        Vector::cast_from(prod)
    } else {
        let s = Vector::<f32, N>::cast_from(w[mbase + j]) + Vector::new(1.0);
        let t = Vector::<f32, N>::cast_from(shift[mbase + j]);
        Vector::cast_from(n * s + t)
    }
}

/// A row-norm launch: `x` rows `[rows, d]` at element stride `x_stride`; `w` the gain `[d]`
/// (Gemma/Llama) or the scale rows; `shift` the shift rows (adaptive; any tensor otherwise);
/// modulation rows at element stride `mod_stride` (0: one row for all), row `r` using modulation
/// row `r / rows_per_batch`; `out` contiguous `[rows, d]`.
#[derive(Debug, Clone)]
pub struct RowNorm {
    /// Rows.
    pub rows: usize,
    /// Width.
    pub d: usize,
    /// Element stride between rows of `x`.
    pub x_stride: usize,
    /// Element stride between modulation rows (0 = broadcast).
    pub mod_stride: usize,
    /// Rows sharing one modulation row.
    pub rows_per_batch: usize,
    /// Added to the mean square.
    pub epsilon: f32,
    /// [`MODE_GEMMA`], [`MODE_LLAMA`] or [`MODE_ADAPTIVE`].
    pub mode: u32,
    /// Vector width (divides `d` and both strides; see [`super::pick_vector`]).
    pub vector: usize,
}

impl RowNorm {
    /// Launches the kernel.
    #[allow(clippy::too_many_arguments)]
    pub fn launch(
        &self,
        client: &Client,
        x: TensorBinding,
        w: TensorBinding,
        shift: TensorBinding,
        out: TensorBinding,
        [e, wt]: [ElemType; 2],
    ) {
        let topo = Topology::of(client);
        let d_vec = self.d / self.vector;
        let units = topo.units_for(d_vec);
        let planes = units.div_ceil(topo.plane);
        row_norm_kernel::launch(
            client,
            grid_1d(self.rows),
            CubeDim::new_1d(units as u32),
            self.vector,
            x.into_tensor_arg(),
            w.into_tensor_arg(),
            shift.into_tensor_arg(),
            out.into_tensor_arg(),
            self.rows as u32,
            d_vec as u32,
            (self.x_stride / self.vector) as u32,
            (self.mod_stride / self.vector) as u32,
            self.rows_per_batch.max(1) as u32,
            self.d as f32,
            self.epsilon,
            self.mode,
            topo.plane,
            planes,
            [e, wt],
        );
    }
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn residual_row_norm_kernel<E: Float, W: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    y: &Tensor<Vector<E, N>>,
    gate: &Tensor<Vector<E, N>>,
    w: &Tensor<Vector<W, N>>,
    shift: &Tensor<Vector<W, N>>,
    sum: &mut Tensor<Vector<E, N>>,
    out: &mut Tensor<Vector<E, N>>,
    rows: u32,
    d_vec: u32,
    strides: Sequence<u32>,
    rows_per_batch: u32,
    d: f32,
    eps: f32,
    #[comptime] mode: u32,
    #[comptime] has_gate: bool,
    #[comptime] plane: usize,
    #[comptime] planes: usize,
    #[define(E, W)] _dtypes: [ElemType; 2],
) {
    let row = (CUBE_POS_Y * CUBE_COUNT_X + CUBE_POS_X) as usize;
    if row >= rows as usize {
        terminate!();
    }
    // strides (vectors): x rows, y rows, gate rows, modulation rows (0 = one row for all)
    let xb = row * strides[0] as usize;
    let yb = row * strides[1] as usize;
    let batch = row / rows_per_batch as usize;
    let gb = batch * strides[2] as usize;
    let mbase = batch * strides[3] as usize;
    let obase = row * d_vec as usize;
    // The sum is rounded to the activation dtype (the residual op's output; `y·gate` rounded
    // first, as one op of the reference) before its statistics, so both outputs equal the two
    // ops run one after the other.
    let mut acc = Vector::<f32, N>::new(0.0);
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let mut yv = Vector::<f32, N>::cast_from(y[yb + j]);
        if comptime!(has_gate) {
            let g = Vector::<f32, N>::cast_from(gate[gb + j]);
            yv = Vector::<f32, N>::cast_from(Vector::<E, N>::cast_from(yv * g));
        }
        let t = Vector::<f32, N>::cast_from(x[xb + j]) + yv;
        let r = Vector::<E, N>::cast_from(t);
        sum[obase + j] = r;
        let v = Vector::<f32, N>::cast_from(r);
        acc += v * v;
        j += CUBE_DIM as usize;
    }
    let total = cube_total(acc.vector_sum(), plane, planes);
    let r = 1.0f32 / (total / d + eps).sqrt();
    // Each unit reads back only the sums it wrote itself.
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let n = Vector::<f32, N>::cast_from(sum[obase + j]) * Vector::new(r);
        out[obase + j] = gained::<E, W, N>(n, w, shift, j, mbase, mode);
        j += CUBE_DIM as usize;
    }
}

/// A fused residual + row-norm launch: `x`, `y` rows `[rows, d]` at element strides `x_stride`,
/// `y_stride`; with a gate (`gate_stride`: its rows, 0 = one row for all) the residual is
/// `x + y·gate`; `w` the gain `[d]` ([`MODE_GEMMA`], [`MODE_LLAMA`]) or the scale rows and
/// `shift` the shift rows ([`MODE_ADAPTIVE`], at `mod_stride`, 0 = one row for all); row `r`
/// uses gate and modulation row `r / rows_per_batch`; `sum` (the rounded residual) and `out`
/// (its norm) contiguous `[rows, d]`.
#[derive(Debug, Clone)]
pub struct ResidualRowNorm {
    /// Rows.
    pub rows: usize,
    /// Width.
    pub d: usize,
    /// Element stride between rows of `x`.
    pub x_stride: usize,
    /// Element stride between rows of `y`.
    pub y_stride: usize,
    /// Element stride between gate rows (0 = broadcast); ignored without a gate.
    pub gate_stride: usize,
    /// Element stride between modulation rows (0 = broadcast); adaptive only.
    pub mod_stride: usize,
    /// Rows sharing one gate and modulation row.
    pub rows_per_batch: usize,
    /// Added to the mean square.
    pub epsilon: f32,
    /// [`MODE_GEMMA`], [`MODE_LLAMA`] or [`MODE_ADAPTIVE`].
    pub mode: u32,
    /// Vector width (divides `d` and every stride; see [`super::pick_vector`]).
    pub vector: usize,
}

impl ResidualRowNorm {
    /// Launches the kernel; `gate` `None`: a plain residual; `shift` only read in
    /// [`MODE_ADAPTIVE`].
    #[allow(clippy::too_many_arguments)]
    pub fn launch(
        &self,
        client: &Client,
        x: TensorBinding,
        y: TensorBinding,
        gate: Option<TensorBinding>,
        w: TensorBinding,
        shift: TensorBinding,
        sum: TensorBinding,
        out: TensorBinding,
        [e, wt]: [ElemType; 2],
    ) {
        let topo = Topology::of(client);
        let d_vec = self.d / self.vector;
        let units = topo.units_for(d_vec);
        let planes = units.div_ceil(topo.plane);
        let has_gate = gate.is_some();
        let gate = gate.unwrap_or_else(|| y.clone());
        let strides = [
            self.x_stride,
            self.y_stride,
            self.gate_stride,
            self.mod_stride,
        ]
        .map(|s| (s / self.vector) as u32)
        .into_iter()
        .collect::<SequenceArg<u32>>();
        residual_row_norm_kernel::launch(
            client,
            grid_1d(self.rows),
            CubeDim::new_1d(units as u32),
            self.vector,
            x.into_tensor_arg(),
            y.into_tensor_arg(),
            gate.into_tensor_arg(),
            w.into_tensor_arg(),
            shift.into_tensor_arg(),
            sum.into_tensor_arg(),
            out.into_tensor_arg(),
            self.rows as u32,
            d_vec as u32,
            strides,
            self.rows_per_batch.max(1) as u32,
            self.d as f32,
            self.epsilon,
            self.mode,
            has_gate,
            topo.plane,
            planes,
            [e, wt],
        );
    }
}

/// The sum of every unit's `partial` over the cube (plane sums, then one shared slot per plane).
/// Ends with a barrier: the optimiser may place a later call's shared memory over this one's,
/// so no unit may write it before every unit has read this total.
#[cube]
fn cube_total(partial: f32, #[comptime] plane: usize, #[comptime] planes: usize) -> f32 {
    let p = plane_total(partial, plane);
    let mut smem = Shared::<[f32]>::new_slice(planes);
    let unit = UNIT_POS as usize;
    let slot = unit / plane;
    if slot * plane == unit {
        smem[slot] = p;
    }
    sync_cube();
    let mut total = 0.0f32;
    for i in 0..planes {
        total += smem[i];
    }
    sync_cube();
    total
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn layer_norm_kernel<E: Float, W: Float, N: Size>(
    x: &Tensor<Vector<E, N>>,
    gamma: &Tensor<Vector<W, N>>,
    beta: &Tensor<Vector<W, N>>,
    out: &mut Tensor<Vector<E, N>>,
    rows: u32,
    d_vec: u32,
    x_stride: u32,
    d: f32,
    eps: f32,
    #[comptime] has_beta: bool,
    #[comptime] plane: usize,
    #[comptime] planes: usize,
    #[define(E, W)] _dtypes: [ElemType; 2],
) {
    let row = (CUBE_POS_Y * CUBE_COUNT_X + CUBE_POS_X) as usize;
    if row >= rows as usize {
        terminate!();
    }
    let base = row * x_stride as usize;
    let mut acc = Vector::<f32, N>::new(0.0);
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        acc += Vector::<f32, N>::cast_from(x[base + j]);
        j += CUBE_DIM as usize;
    }
    let mean = cube_total(acc.vector_sum(), plane, planes) / d;
    // Second pass (from L1): the biased variance of the centred row.
    let mut acc = Vector::<f32, N>::new(0.0);
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let c = Vector::<f32, N>::cast_from(x[base + j]) - Vector::new(mean);
        acc += c * c;
        j += CUBE_DIM as usize;
    }
    let var = cube_total(acc.vector_sum(), plane, planes) / d;
    let r = 1.0f32 / (var + eps).sqrt();
    let obase = row * d_vec as usize;
    let mut j = UNIT_POS as usize;
    while j < d_vec as usize {
        let c = Vector::<f32, N>::cast_from(x[base + j]) - Vector::new(mean);
        let y = c * Vector::new(r) * Vector::<f32, N>::cast_from(gamma[j]);
        if comptime!(has_beta) {
            out[obase + j] = Vector::cast_from(y + Vector::<f32, N>::cast_from(beta[j]));
        } else {
            out[obase + j] = Vector::cast_from(y);
        }
        j += CUBE_DIM as usize;
    }
}

/// A LayerNorm launch: `x` rows `[rows, d]` at element stride `x_stride` (inner stride 1),
/// `gamma` and `beta` contiguous `[d]`, `out` contiguous `[rows, d]`; one cube per row.
#[derive(Debug, Clone)]
pub struct LayerNormRows {
    /// Rows.
    pub rows: usize,
    /// Width.
    pub d: usize,
    /// Element stride between rows of `x`.
    pub x_stride: usize,
    /// Added to the variance.
    pub epsilon: f32,
    /// Vector width (divides `d`, `x_stride` and the byte offsets; see [`super::pick_vector`]).
    pub vector: usize,
}

impl LayerNormRows {
    /// Launches the kernel; without `beta` nothing is added after the gain.
    pub fn launch(
        &self,
        client: &Client,
        x: TensorBinding,
        gamma: TensorBinding,
        beta: Option<TensorBinding>,
        out: TensorBinding,
        [e, wt]: [ElemType; 2],
    ) {
        let topo = Topology::of(client);
        let d_vec = self.d / self.vector;
        let units = topo.units_for(d_vec);
        let planes = units.div_ceil(topo.plane);
        let has_beta = beta.is_some();
        let beta = beta.unwrap_or_else(|| gamma.clone());
        layer_norm_kernel::launch(
            client,
            grid_1d(self.rows),
            CubeDim::new_1d(units as u32),
            self.vector,
            x.into_tensor_arg(),
            gamma.into_tensor_arg(),
            beta.into_tensor_arg(),
            out.into_tensor_arg(),
            self.rows as u32,
            d_vec as u32,
            (self.x_stride / self.vector) as u32,
            self.d as f32,
            self.epsilon,
            has_beta,
            topo.plane,
            planes,
            [e, wt],
        );
    }
}
