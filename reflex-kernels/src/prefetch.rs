//! L2 prefetch of weights ahead of the GEMMs that read them (`kernels/prefetch_l2.cu`).
//!
//! The denoising loop multiplies 50-51 rows by each expert weight once per step: the GEMMs are
//! bound by how fast they pull the weights from HBM, and with a few rows each they keep too few
//! bytes in flight to reach the bandwidth. One launch of prefetches ahead of them (after the
//! layer's QKV projection, while attention runs) starts the HBM reads early; the GEMMs then find
//! the weights in L2. A hint only: no value read or written by any kernel changes.

use core::sync::atomic::{AtomicU8, Ordering};

use burn::prelude::*;

/// What the denoising loop warms in L2 after each layer's QKV projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum L2Prefetch {
    /// Nothing: every GEMM reads its weights from HBM when it runs.
    Off,
    /// The layer's output projection and gate/up weights (read after the attention).
    Attention,
    /// The rest of the layer (output projection, gate/up, down) and the next layer's QKV.
    #[default]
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

static MODE: AtomicU8 = AtomicU8::new(2);

/// Sets what the models' denoising loops prefetch (default [`L2Prefetch::Layer`]): the A/B knob
/// (`reflex bench --l2-prefetch`). Results do not depend on it.
pub fn set_l2_prefetch(mode: L2Prefetch) {
    let v = match mode {
        L2Prefetch::Off => 0,
        L2Prefetch::Attention => 1,
        L2Prefetch::Layer => 2,
        L2Prefetch::LayerKv => 3,
    };
    MODE.store(v, Ordering::Relaxed);
}

/// The prefetch mode (see [`set_l2_prefetch`]).
pub fn l2_prefetch() -> L2Prefetch {
    match MODE.load(Ordering::Relaxed) {
        0 => L2Prefetch::Off,
        1 => L2Prefetch::Attention,
        3 => L2Prefetch::LayerKv,
        _ => L2Prefetch::Layer,
    }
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
        for group in weights.chunks(crate::kernels::prefetch_l2::PREFETCH_RANGES) {
            crate::cube::prefetch_l2(group);
        }
    }
    let _ = weights;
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
        assert_eq!(l2_prefetch(), L2Prefetch::Layer);
    }
}
