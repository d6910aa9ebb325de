//! Launches the tensor-core GEMM: `gemm_tc.cu` with a [`TcGemmPlan`]'s `#define`s.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::precompiled::Precompiled;
use crate::tc_plan::TcGemmPlan;

const BODY: &str = concat!(include_str!("tc_common.cuh"), include_str!("gemm_tc.cu"));

/// `out = x·w (+ bias)` per `plan` (`act(gate)·up` with its GLU). `x`, `w`, `bias` and `out` are
/// 16-bit buffers laid out as the plan says (rows of `lda`/`ldb` elements, 16-byte aligned);
/// `out` is `[M, plan.out_cols()]` contiguous. `workspace` (f32 `[splits, M, N]`) is given
/// exactly when the plan has one ([`TcGemmPlan::workspace_len`]: K split, summed by the reduce
/// kernel rather than in a cluster).
pub fn launch_tc_gemm(
    client: &Client,
    plan: &TcGemmPlan,
    x: Handle,
    w: Handle,
    bias: Option<Handle>,
    out: Handle,
    workspace: Option<Handle>,
) {
    let defines = plan.defines();
    let bias = bias.unwrap_or_else(|| w.clone());
    let kernel = |entry, threads| Precompiled::new(BODY, &defines, entry, threads);
    assert_eq!(
        workspace.is_some(),
        plan.workspace_len() > 0,
        "a workspace exactly when the plan's splits need one"
    );
    match workspace {
        None => kernel("reflex_gemm_tc", plan.tile.threads() as u32).launch(
            client,
            plan.grid(),
            vec![x, w, bias, out],
        ),
        Some(ws) => {
            kernel("reflex_gemm_tc", plan.tile.threads() as u32).launch(
                client,
                plan.grid(),
                vec![x, w, bias.clone(), ws.clone()],
            );
            kernel("reflex_gemm_reduce", 256).launch(
                client,
                [plan.reduce_grid(), 1, 1],
                vec![ws, bias, out],
            );
        }
    }
}
