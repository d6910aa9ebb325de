//! `Tensor`-level wrappers over [`FusedOps`]: flatten to the shapes the extension takes, call it
//! through burn's dispatch, restore the caller's shape. Reached only for cubecl tensors (see
//! [`crate::switch`]).

use burn::backend::{Dispatch, DispatchDevice};
use burn::prelude::*;

use crate::ops::FusedOps;
use crate::{GatherPlan, GluActivation};

fn rows_cols<const R: usize>(dims: &[usize; R]) -> (usize, usize) {
    let cols = dims[R - 1];
    let rows = dims[..R - 1].iter().product::<usize>();
    (rows, cols)
}

/// Whether a cubecl device runs the hand-written tensor-core kernels
/// ([`crate::kernels::precompiled::tensor_core_client`]).
pub(crate) fn tensor_core_device(device: &Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::Cube(d) => crate::kernels::precompiled::tensor_core_client(&d.client()),
        #[allow(unreachable_patterns)]
        _ => false,
    }
}

/// The plane (warp) width of a cubecl tensor's device.
fn plane_of(device: &Device) -> usize {
    match device.as_dispatch() {
        DispatchDevice::Cube(d) => d.client().properties().hardware.plane_size_max.max(1) as usize,
        #[allow(unreachable_patterns)]
        _ => 32,
    }
}

pub(crate) fn rms_norm<const R: usize>(
    x: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> Tensor<R> {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let x: Tensor<2> = x.reshape([rows, d]);
    let y = <Dispatch as FusedOps>::rms_norm(
        x.into_dispatch(),
        weight.into_dispatch(),
        epsilon,
        unit_offset,
    );
    Tensor::<2>::from_dispatch(y).reshape(dims)
}

pub(crate) fn adaptive_norm<const R: usize>(
    x: Tensor<R>,
    scale: Tensor<2>,
    shift: Tensor<2>,
    epsilon: f64,
) -> Tensor<R> {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let rows_per_batch = rows / dims[0].max(1);
    let x: Tensor<2> = x.reshape([rows, d]);
    let y = <Dispatch as FusedOps>::adaptive_norm(
        x.into_dispatch(),
        scale.into_dispatch(),
        shift.into_dispatch(),
        rows_per_batch.max(1),
        epsilon,
    );
    Tensor::<2>::from_dispatch(y).reshape(dims)
}

pub(crate) fn layer_norm<const R: usize>(
    x: Tensor<R>,
    gamma: Tensor<1>,
    beta: Option<Tensor<1>>,
    epsilon: f64,
) -> Tensor<R> {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let x: Tensor<2> = x.reshape([rows, d]);
    let (x, g) = (x.into_dispatch(), gamma.into_dispatch());
    let y = match beta {
        Some(b) => <Dispatch as FusedOps>::layer_norm_bias(x, g, b.into_dispatch(), epsilon),
        None => <Dispatch as FusedOps>::layer_norm(x, g, epsilon),
    };
    Tensor::<2>::from_dispatch(y).reshape(dims)
}

pub(crate) fn modulation(cond: Tensor<2>, weight: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
    let (c, w) = (cond.into_dispatch(), weight.into_dispatch());
    Tensor::from_dispatch(match bias {
        Some(b) => <Dispatch as FusedOps>::modulation_bias(c, w, b.into_dispatch()),
        None => <Dispatch as FusedOps>::modulation(c, w),
    })
}

pub(crate) fn glu<const R: usize>(gate: Tensor<R>, up: Tensor<R>, act: GluActivation) -> Tensor<R> {
    let dims = gate.dims();
    let (rows, m) = rows_cols(&dims);
    let g: Tensor<2> = gate.reshape([rows, m]);
    let u: Tensor<2> = up.reshape([rows, m]);
    let y = <Dispatch as FusedOps>::glu(g.into_dispatch(), u.into_dispatch(), act);
    Tensor::<2>::from_dispatch(y).reshape(dims)
}

pub(crate) fn activation<const R: usize>(x: Tensor<R>, act: GluActivation) -> Tensor<R> {
    let dims = x.dims();
    let (rows, m) = rows_cols(&dims);
    let x: Tensor<2> = x.reshape([rows, m]);
    let y = <Dispatch as FusedOps>::activation(x.into_dispatch(), act);
    Tensor::<2>::from_dispatch(y).reshape(dims)
}

/// Whether `gate` is `[1 or B, 1, …, 1, D]` for an `x` of dims `xd` (what the kernel indexes).
pub(crate) fn row_gate<const R: usize>(gate: &Tensor<R>, xd: &[usize; R]) -> bool {
    let gd = gate.dims();
    R == 1 || ((gd[0] == 1 || gd[0] == xd[0]) && gd[1..R - 1].iter().all(|&g| g == 1))
}

pub(crate) fn residual_rms_norm<const R: usize>(
    x: Tensor<R>,
    y: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> (Tensor<R>, Tensor<R>) {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let (x, y): (Tensor<2>, Tensor<2>) = (x.reshape([rows, d]), y.reshape([rows, d]));
    let (sum, out) = <Dispatch as FusedOps>::residual_rms_norm(
        x.into_dispatch(),
        y.into_dispatch(),
        weight.into_dispatch(),
        epsilon,
        unit_offset,
    );
    let (sum, out): (Tensor<2>, Tensor<2>) =
        (Tensor::from_dispatch(sum), Tensor::from_dispatch(out));
    (sum.reshape(dims), out.reshape(dims))
}

pub(crate) fn residual_adaptive_norm<const R: usize>(
    x: Tensor<R>,
    y: Tensor<R>,
    gate: Tensor<2>,
    scale: Tensor<2>,
    shift: Tensor<2>,
    epsilon: f64,
) -> (Tensor<R>, Tensor<R>) {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let rows_per_batch = rows / dims[0].max(1);
    let (x, y): (Tensor<2>, Tensor<2>) = (x.reshape([rows, d]), y.reshape([rows, d]));
    let (sum, out) = <Dispatch as FusedOps>::residual_adaptive_norm(
        x.into_dispatch(),
        y.into_dispatch(),
        gate.into_dispatch(),
        scale.into_dispatch(),
        shift.into_dispatch(),
        rows_per_batch.max(1),
        epsilon,
    );
    let (sum, out): (Tensor<2>, Tensor<2>) =
        (Tensor::from_dispatch(sum), Tensor::from_dispatch(out));
    (sum.reshape(dims), out.reshape(dims))
}

pub(crate) fn gated_residual<const R: usize>(
    x: Tensor<R>,
    y: Tensor<R>,
    gate: Option<Tensor<R>>,
) -> Tensor<R> {
    let dims = x.dims();
    let (rows, d) = rows_cols(&dims);
    let x2: Tensor<2> = x.reshape([rows, d]);
    let y2: Tensor<2> = y.reshape([rows, d]);
    let out = match gate {
        Some(g) => {
            let g0 = if R == 1 { 1 } else { g.dims()[0] };
            let g2: Tensor<2> = g.reshape([g0, d]);
            <Dispatch as FusedOps>::gated_residual(
                x2.into_dispatch(),
                y2.into_dispatch(),
                g2.into_dispatch(),
                (rows / g0.max(1)).max(1),
            )
        }
        None => <Dispatch as FusedOps>::residual(x2.into_dispatch(), y2.into_dispatch()),
    };
    Tensor::<2>::from_dispatch(out).reshape(dims)
}

pub(crate) fn rope<const R: usize>(x: Tensor<R>, cos: &Tensor<2>, sin: &Tensor<2>) -> Tensor<R> {
    let dims = x.dims();
    let lead = dims[..R - 3].iter().product::<usize>();
    let x4: Tensor<4> = x.reshape([lead, dims[R - 3], dims[R - 2], dims[R - 1]]);
    let y = <Dispatch as FusedOps>::rope(
        x4.into_dispatch(),
        cos.clone().into_dispatch(),
        sin.clone().into_dispatch(),
    );
    Tensor::<4>::from_dispatch(y).reshape(dims)
}

pub(crate) fn merge_gather(
    merged_k: Tensor<3>,
    merged_v: Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    plan: &GatherPlan,
) -> (Tensor<3>, Tensor<3>) {
    let (k, v) = <Dispatch as FusedOps>::merge_gather(
        merged_k.into_dispatch(),
        merged_v.into_dispatch(),
        ring_k.clone().into_dispatch(),
        ring_v.clone().into_dispatch(),
        plan.row_tensor().clone().into_dispatch(),
        plan.cos().clone().into_dispatch(),
        plan.sin().clone().into_dispatch(),
        plan.dst_start(),
        plan.zeroed().clone(),
    );
    (Tensor::from_dispatch(k), Tensor::from_dispatch(v))
}

pub(crate) fn merge_gather_query(
    merged_k: Tensor<3>,
    merged_v: Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    q: Tensor<3>,
    plan: &GatherPlan,
) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
    let (k, v, q) = <Dispatch as FusedOps>::merge_gather_query(
        merged_k.into_dispatch(),
        merged_v.into_dispatch(),
        ring_k.clone().into_dispatch(),
        ring_v.clone().into_dispatch(),
        q.into_dispatch(),
        plan.row_tensor().clone().into_dispatch(),
        plan.cos().clone().into_dispatch(),
        plan.sin().clone().into_dispatch(),
        plan.dst_start(),
    );
    (
        Tensor::from_dispatch(k),
        Tensor::from_dispatch(v),
        Tensor::from_dispatch(q),
    )
}

pub(crate) fn matmul(x: Tensor<2>, w: Tensor<2>, tuned: bool) -> Tensor<2> {
    let y = <Dispatch as FusedOps>::matmul(x.into_dispatch(), w.into_dispatch(), tuned);
    Tensor::from_dispatch(y)
}

pub(crate) fn contiguous<const R: usize>(x: Tensor<R>) -> Tensor<R> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::contiguous(x.into_dispatch()))
}

pub(crate) fn contiguous_mask<const R: usize>(m: Tensor<R, Bool>) -> Tensor<R, Bool> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::contiguous_mask(m.into_dispatch()))
}

/// [`crate::prefetch_l2`]'s launch: up to four tensors of one cubecl device.
pub(crate) fn prefetch_l2(ts: &[Tensor<2>]) {
    let n = ts.len().min(crate::PREFETCH_RANGES);
    let pick = |i: usize| ts[i.min(n - 1)].clone().into_dispatch();
    let _ = <Dispatch as FusedOps>::prefetch_l2(pick(0), pick(1), pick(2), pick(3), n);
}

pub(crate) fn linear(
    x: Tensor<2>,
    w: Tensor<2>,
    bias: Option<Tensor<1>>,
    cublas: bool,
) -> Tensor<2> {
    let (x, w) = (x.into_dispatch(), w.into_dispatch());
    Tensor::from_dispatch(match bias {
        Some(b) => <Dispatch as FusedOps>::linear_bias(x, w, b.into_dispatch(), cublas),
        None => <Dispatch as FusedOps>::linear(x, w, cublas),
    })
}

/// The tensor-core GEMM's plan for `[m, n, k]` (row-major operands, no bias) on `device` as
/// [`crate::linear`] makes it ([`crate::switch::gemm_plan`]); `None` off cubecl or where the
/// kernel cannot take it. The splits do not depend on the layout, bias or 16-bit type.
pub(crate) fn gemm_plan(
    device: &Device,
    [m, n, k]: [usize; 3],
) -> Option<crate::tc_plan::TcGemmPlan> {
    let sms = match device.as_dispatch() {
        DispatchDevice::Cube(d) => crate::kernels::precompiled::sms(&d.client()),
        #[allow(unreachable_patterns)]
        _ => return None,
    };
    crate::switch::gemm_plan([m, n, k], k, n, false, false, sms)
}

/// [`crate::gemm::linear_glu`]'s kernel: `x` `[M, K]`, `w` `[K, 2·H]` → `[M, H]`.
pub(crate) fn linear_glu(x: Tensor<2>, w: Tensor<2>, act: GluActivation) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::linear_glu(
        x.into_dispatch(),
        w.into_dispatch(),
        act,
    ))
}

/// The fused MLP's plan for `m` rows of width `d`, hidden `f` (contiguous operands) on `device`
/// ([`crate::switch::mlp_plan`]); `None` off cubecl or where the kernel cannot take it.
pub(crate) fn mlp_plan(
    device: &Device,
    [m, d, f]: [usize; 3],
    act: GluActivation,
) -> Option<crate::mlp_plan::TcMlpPlan> {
    let sms = match device.as_dispatch() {
        DispatchDevice::Cube(dev) => crate::kernels::precompiled::sms(&dev.client()),
        #[allow(unreachable_patterns)]
        _ => return None,
    };
    crate::switch::mlp_plan([m, d, f], d, false, act, sms)
}

/// [`crate::gemm::mlp_glu`]'s kernel: `x` `[M, D]`, `wgu` `[D, 2·F]`, `wd` `[F, D]` → `[M, D]`.
pub(crate) fn mlp_glu(
    x: Tensor<2>,
    wgu: Tensor<2>,
    wd: Tensor<2>,
    act: GluActivation,
) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::mlp_glu(
        x.into_dispatch(),
        wgu.into_dispatch(),
        wd.into_dispatch(),
        act,
    ))
}

/// Whether the attention kernel handles `q`'s head dim on its device.
pub(crate) fn attention_supported(q: &Tensor<4>) -> bool {
    crate::kernels::attention::supported(q.dims()[3], plane_of(&q.device()))
}

pub(crate) fn attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    masked: Option<&Tensor<4, Bool>>,
) -> Tensor<4> {
    let (q, k, v) = (q.into_dispatch(), k.into_dispatch(), v.into_dispatch());
    Tensor::from_dispatch(match masked {
        Some(m) => <Dispatch as FusedOps>::attention_masked(q, k, v, m.clone().into_dispatch()),
        None => <Dispatch as FusedOps>::attention(q, k, v),
    })
}
