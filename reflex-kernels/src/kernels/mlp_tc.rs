//! Launches the fused gated MLP: `mlp_tc.cu` with a [`TcMlpPlan`]'s `#define`s.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::precompiled::Precompiled;
use crate::mlp_plan::TcMlpPlan;

const BODY: &str = concat!(include_str!("tc_common.cuh"), include_str!("mlp_tc.cu"));

/// The buffers of one fused MLP, in the kernel's argument order.
pub struct MlpBuffers {
    /// `x` `[M, ldx]`.
    pub x: Handle,
    /// The packed `[gate | up]` `[D, 2·F]`.
    pub wgu: Handle,
    /// `down` `[F, D]`.
    pub wd: Handle,
    /// Scratch `act(gate)·up` `[M, F]`.
    pub g: Handle,
    /// The down splits' f32 partials `[splits, M, D]` (any buffer with one split: unused).
    pub ws: Handle,
    /// u32 counters, zero at launch ([`TcMlpPlan::counters`] of them), then one slot per CTA
    /// ([`crate::mlp_plan::MLP_COUNTER_WORDS`] in all); the kernel leaves the counters zero.
    /// Never shared by two launches that can run at once.
    pub counters: Handle,
    /// `out` `[M, D]`.
    pub out: Handle,
}

/// `out = down(act(x·gate)·(x·up))` per `plan`, one launch of `plan.grid` CTAs.
pub fn launch_tc_mlp(client: &Client, plan: &TcMlpPlan, b: MlpBuffers) {
    Precompiled::new(BODY, &plan.defines(), "reflex_mlp_tc", 128).launch(
        client,
        [plan.grid as u32, 1, 1],
        vec![b.x, b.wgu, b.wd, b.g, b.ws, b.counters, b.out],
    );
}
