//! Launches the L2 prefetch (`prefetch_l2.cu`): up to four byte ranges warmed ahead of the
//! kernels that read them.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::precompiled::Precompiled;

const BODY: &str = include_str!("prefetch_l2.cu");

/// Ranges one launch warms.
pub const PREFETCH_RANGES: usize = 4;
/// Bytes one prefetch instruction covers: a 16.8 MB gate/up weight is 4,096 of them, spread over
/// 128 CTAs, so the copy engines of most multiprocessors issue.
pub const PREFETCH_CHUNK: usize = 4096;
/// Most CTAs of one launch (each thread loops over the rest of its chunks).
const MAX_CTAS: usize = 1024;

/// The bytes of each range and how the grid covers them. Pure bookkeeping.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PrefetchPlan {
    /// Bytes of each range (multiples of 16; 0 = unused).
    pub bytes: [usize; PREFETCH_RANGES],
}

impl PrefetchPlan {
    /// The plan for `bytes`, or `None` when a range is not a multiple of 16 bytes or all are 0.
    pub fn new(bytes: [usize; PREFETCH_RANGES]) -> Option<Self> {
        let ok = bytes.iter().all(|b| b.is_multiple_of(16)) && bytes.iter().any(|&b| b > 0);
        ok.then_some(Self { bytes })
    }

    /// Threads: one per chunk of the longest range.
    pub fn threads(&self) -> usize {
        let longest = self.bytes.iter().copied().max().unwrap_or(0);
        longest.div_ceil(PREFETCH_CHUNK).max(1)
    }

    /// CTAs of 32 threads.
    pub fn ctas(&self) -> usize {
        self.threads().div_ceil(32).clamp(1, MAX_CTAS)
    }

    /// The text's `#define`s.
    pub fn defines(&self) -> String {
        let [b0, b1, b2, b3] = self.bytes;
        format!(
            "#define B0 {b0}ull\n#define B1 {b1}ull\n#define B2 {b2}ull\n#define B3 {b3}ull\n\
             #define CHUNK {PREFETCH_CHUNK}u\n"
        )
    }

    /// The whole text with its defines (`cuda-texts`).
    pub fn source(&self) -> String {
        self.defines() + BODY
    }
}

/// Warms L2 with `ranges` (16-byte aligned buffers, with the plan's bytes; unused slots take any
/// valid buffer).
pub fn launch_prefetch_l2(client: &Client, plan: &PrefetchPlan, ranges: [Handle; PREFETCH_RANGES]) {
    Precompiled::new(BODY, &plan.defines(), "reflex_prefetch_l2", 32).launch(
        client,
        [plan.ctas() as u32, 1, 1],
        ranges.into(),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_covers_the_longest_range_one_chunk_per_thread() {
        // The expert's gate/up (16.8 MB), down, o_proj and the next QKV, bf16.
        let plan = PrefetchPlan::new([16_777_216, 8_388_608, 4_194_304, 5_242_880]).unwrap();
        assert_eq!(plan.threads(), 4096);
        assert_eq!(plan.ctas(), 128);
        // A range of one partial chunk still gets a thread.
        let small = PrefetchPlan::new([48, 0, 0, 0]).unwrap();
        assert_eq!((small.threads(), small.ctas()), (1, 1));
        // Past MAX_CTAS the threads loop.
        let huge = PrefetchPlan::new([1 << 30, 0, 0, 0]).unwrap();
        assert_eq!(huge.ctas(), MAX_CTAS);
    }

    #[test]
    fn ranges_must_be_whole_16_byte_units_and_not_all_empty() {
        assert!(PrefetchPlan::new([24, 0, 0, 0]).is_none());
        assert!(PrefetchPlan::new([0; 4]).is_none());
        let d = PrefetchPlan::new([32, 16, 0, 0]).unwrap().defines();
        assert!(
            d.contains("#define B0 32ull") && d.contains("#define B3 0ull"),
            "{d}"
        );
    }
}
