//! The merge gather (reflex-cache's `KvCache::merge`, window part): ring rows in logical order,
//! keys rotated at their merged positions, written into the merged buffer in place.

use burn::prelude::*;

use super::rope::rotate_half;
use crate::GatherPlan;

/// Writes `merged_k[dst + r] = rotate(ring_k[src[r]], cos[r], sin[r])` and
/// `merged_v[dst + r] = ring_v[src[r]]` for every row `r` of `plan`, one run of consecutive ring
/// rows at a time (slice, rotate, `slice_assign`), then the plan's zeroed rows (`slice_fill`), as
/// the cache does; in place when the merged buffers are uniquely owned.
///
/// # Shapes
/// - `merged_k`, `merged_v`: `[M, KV, hd]`; `ring_k`, `ring_v`: `[R, KV, hd]`
pub fn merge_gather(
    mut merged_k: Tensor<3>,
    mut merged_v: Tensor<3>,
    ring_k: &Tensor<3>,
    ring_v: &Tensor<3>,
    plan: &GatherPlan,
) -> (Tensor<3>, Tensor<3>) {
    for run in plan.runs() {
        let len = run.src.len();
        let dst = plan.dst_start() + run.offset..plan.dst_start() + run.offset + len;
        let cos = plan.cos().clone().narrow(0, run.offset, len);
        let sin = plan.sin().clone().narrow(0, run.offset, len);
        let k = ring_k.clone().slice([run.src.clone()]);
        let k = rotate_half(k, &cos, &sin);
        merged_k.inplace(|b| b.slice_assign([dst.clone()], k));
        let v = ring_v.clone().slice([run.src.clone()]);
        merged_v.inplace(|b| b.slice_assign([dst], v));
    }
    let zeroed = plan.zeroed().clone();
    if !zeroed.is_empty() {
        merged_k.inplace(|b| b.slice_fill([zeroed.clone()], 0.0));
        merged_v.inplace(|b| b.slice_fill([zeroed], 0.0));
    }
    (merged_k, merged_v)
}
