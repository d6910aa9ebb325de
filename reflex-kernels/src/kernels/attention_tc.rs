//! Launches the tensor-core attention: `attention_tc.cu` with a [`TcAttentionPlan`]'s
//! `#define`s.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::precompiled::Precompiled;
use crate::tc_plan::TcAttentionPlan;

const BODY: &str = concat!(
    include_str!("tc_common.cuh"),
    include_str!("attention_tc.cu")
);

/// Attention per `plan` into `out` (contiguous `[B, Tq, H, hd]`). `q`, `k`, `v` are 16-bit
/// buffers with the plan's strides; `mask` the plan's mask buffer, if it has one; `partials` an
/// f32 buffer of [`TcAttentionPlan::partial_len`] elements, given exactly when the plan splits
/// the keys.
pub fn launch_tc_attention(
    client: &Client,
    plan: &TcAttentionPlan,
    [q, k, v]: [Handle; 3],
    mask: Option<Handle>,
    out: Handle,
    partials: Option<Handle>,
) {
    let defines = plan.defines();
    let kernel = |entry, threads| Precompiled::new(BODY, &defines, entry, threads);
    assert_eq!(
        partials.is_some(),
        plan.splits > 1,
        "partials exactly when the plan splits the keys"
    );
    let mask = mask.unwrap_or_else(|| q.clone());
    // Without a split the partials are never touched: any buffer stands in.
    let part = partials;
    let part_or_out = part.clone().unwrap_or_else(|| out.clone());
    kernel(plan.entry(), 128).launch(
        client,
        plan.grid(),
        vec![q, k, v, mask, part_or_out, out.clone()],
    );
    if let Some(part) = part {
        kernel("reflex_attn_combine", 256).launch(
            client,
            [plan.combine_grid(), 1, 1],
            vec![part, out],
        );
    }
}
