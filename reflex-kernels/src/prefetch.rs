//! L2 prefetch of weights ahead of the GEMMs that read them (`kernels/prefetch_l2.cu`).
//!
//! The denoising loop multiplies 50-51 rows by each expert weight once per step: the GEMMs are
//! bound by how fast they pull the weights from HBM, and with a few rows each they keep too few
//! bytes in flight to reach the bandwidth. One launch of prefetches ahead of them (after the
//! layer's QKV projection, while attention runs) starts the HBM reads early; the GEMMs then find
//! the weights in L2. A hint only: no value read or written by any kernel changes. Off by default:
//! on an H100 (2026-12-22, bench/gpu/RESULTS.md §0000000000) it made every loop slower, Pi0 N=1
//! 9.45 → 10.26 ms, N=10 13.20 → 14.18 ms, Pi0.5 1.08×, SmolVLA 1.07×. Kept as an A/B knob.

use core::sync::atomic::{AtomicU8, Ordering};

use burn::prelude::*;

/// What the denoising loop warms in L2 after each layer's QKV projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum L2Prefetch {
    /// Nothing: every GEMM reads its weights from HBM when it runs.
    #[default]
    Off,
    /// The layer's output projection and gate/up weights (read after the attention).
    Attention,
    /// The rest of the layer (output projection, gate/up, down) and the next layer's QKV.
    Layer,
    /// [`L2Prefetch::Layer`], and the next layer's merged keys and values once this layer's
    /// attention has its own (the streaming cache's loop; the long window's attention reads
    /// them from L2).
    LayerKv,
}

impl L2Prefetch {
    /// How many of the layer's weights after the QKV projection this mode warms, in the order
    /// they are read: output projection, gate/up, down, the next layer's QKV.
    pub fn weights(self) -> usize {
        match self {
            Self::Off => 0,
            Self::Attention => 2,
            Self::Layer | Self::LayerKv => 4,
        }
    }

    /// Whether the next layer's keys and values are warmed too.
    pub fn kv(self) -> bool {
        self == Self::LayerKv
    }
}

static MODE: AtomicU8 = AtomicU8::new(0);

/// Sets what the models' denoising loops prefetch (default [`L2Prefetch::Off`]): the A/B knob
/// (`reflex bench --l2-prefetch`). Results do not depend on it.
pub fn set_l2_prefetch(mode: L2Prefetch) {
    MODE.store(mode as u8, Ordering::Relaxed);
}

/// The prefetch mode (see [`set_l2_prefetch`]).
pub fn l2_prefetch() -> L2Prefetch {
    let stored = MODE.load(Ordering::Relaxed);
    [
        L2Prefetch::Off,
        L2Prefetch::Attention,
        L2Prefetch::Layer,
        L2Prefetch::LayerKv,
    ]
    .into_iter()
    .find(|&m| m as u8 == stored)
    .unwrap_or_default()
}

/// Warms L2 with `weights` (one launch per four), on CUDA with fused kernels on; elsewhere
/// nothing runs (the CPU backends have no L2 to warm). Tensors that are not contiguous and
/// 16-byte aligned are skipped, never copied. Changes no value.
pub fn prefetch_l2(weights: &[Tensor<2>]) {
    #[cfg(feature = "cuda")]
    {
        let Some(first) = weights.first() else {
            return;
        };
        let device = first.device();
        if !crate::switch::use_kernel(first) || weights.iter().any(|w| w.device() != device) {
            return;
        }
        for group in weights.chunks(PREFETCH_RANGES) {
            crate::cube::prefetch_l2(group);
        }
    }
    let _ = weights;
}

/// Ranges one launch warms.
pub const PREFETCH_RANGES: usize = 4;
/// Bytes one prefetch instruction covers: a 16.8 MB gate/up weight is 4,096 of them, spread over
/// 128 CTAs, so the copy engines of most multiprocessors issue.
pub const PREFETCH_CHUNK: usize = 4096;
/// Most CTAs of one launch (each thread loops over the rest of its chunks).
const MAX_CTAS: usize = 1024;

/// How [`prefetch_l2`]'s kernel (`kernels/prefetch_l2.cu`) covers its ranges: the bytes of each
/// and the grid. Pure bookkeeping (`cuda-texts` writes the text with its defines).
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{bits, devices, tensor};

    /// On CPU the hint launches nothing (the extension would panic on a CPU tensor) and the
    /// tensors keep their values.
    #[test]
    fn prefetch_on_cpu_runs_nothing_and_changes_nothing() {
        let v: Vec<f32> = (0..48).map(|i| i as f32 * 0.5).collect();
        for device in devices() {
            let a = tensor(&v, [6, 8], &device);
            let want = bits(a.clone());
            prefetch_l2(&[a.clone(), a.clone().narrow(1, 1, 4)]);
            prefetch_l2(&[]);
            assert_eq!(bits(a), want);
        }
    }

    #[test]
    fn modes_round_trip_and_name_their_weights() {
        for (mode, n) in [
            (L2Prefetch::Off, 0),
            (L2Prefetch::Attention, 2),
            (L2Prefetch::Layer, 4),
            (L2Prefetch::LayerKv, 4),
        ] {
            set_l2_prefetch(mode);
            assert_eq!(l2_prefetch(), mode);
            assert_eq!(mode.weights(), n);
            assert_eq!(mode.kv(), mode == L2Prefetch::LayerKv);
        }
        set_l2_prefetch(L2Prefetch::default());
        assert_eq!(l2_prefetch(), L2Prefetch::Off);
    }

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
