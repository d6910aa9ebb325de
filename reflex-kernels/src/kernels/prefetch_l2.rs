//! Launches the L2 prefetch (`prefetch_l2.cu`): up to four byte ranges warmed ahead of the
//! kernels that read them.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::precompiled::Precompiled;
use crate::prefetch::{PREFETCH_RANGES, PrefetchPlan};

const BODY: &str = include_str!("prefetch_l2.cu");

/// Warms L2 with `ranges` (16-byte aligned buffers, with the plan's bytes; unused slots take any
/// valid buffer).
pub fn launch_prefetch_l2(client: &Client, plan: &PrefetchPlan, ranges: [Handle; PREFETCH_RANGES]) {
    Precompiled::new(BODY, &plan.defines(), "reflex_prefetch_l2", 32).launch(
        client,
        [plan.ctas() as u32, 1, 1],
        ranges.into(),
    );
}
