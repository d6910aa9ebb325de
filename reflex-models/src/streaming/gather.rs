//! The merge's window gather through reflex-kernels: one fused kernel per layer on CUDA (keys
//! rotated inside the copy), plugged into [`KvCache::merge_with`](reflex_cache::KvCache::merge_with)
//! (reflex-cache cannot depend on reflex-kernels).

use burn::prelude::*;
use reflex_cache::{DynamicRowsPlan, GatherError, KvCache, MergedContext, WindowGather};
use reflex_kernels::{GatherPlan, is_kernel_device, merge_gather};

/// [`WindowGather`] by [`merge_gather`].
pub(super) struct KernelGather;

impl WindowGather for KernelGather {
    type Plan = GatherPlan;

    fn plan(
        &self,
        src_rows: Vec<usize>,
        dst_start: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
    ) -> Result<GatherPlan, GatherError> {
        GatherPlan::new(src_rows, dst_start, cos, sin).map_err(GatherError::new)
    }

    fn gather(
        &self,
        plan: &GatherPlan,
        merged_k: Tensor<3>,
        merged_v: Tensor<3>,
        ring_k: &Tensor<3>,
        ring_v: &Tensor<3>,
    ) -> Result<(Tensor<3>, Tensor<3>), GatherError> {
        merge_gather(merged_k, merged_v, ring_k, ring_v, plan).map_err(GatherError::new)
    }
}

/// The merge: the fused gather where reflex-kernels has kernels for the cache's device (and
/// they are enabled), else the cache's own ops (the CPU path, bitwise as before).
pub(super) fn merge(cache: &mut KvCache) -> Result<MergedContext, reflex_cache::CacheError> {
    if reflex_kernels::fused_enabled() && is_kernel_device(cache.device()) {
        cache.merge_with(&KernelGather)
    } else {
        cache.merge()
    }
}

/// The plan of the denoising loop's fused `D` writes (rows `start..start + rows`, keys rotated
/// at `cos`/`sin` as they are copied) where the merge runs on kernels; `None` elsewhere, or where
/// the rows do not fit `D` (the loop then rotates and writes the keys op by op, as before).
pub(super) fn dynamic_plan(
    cache: &KvCache,
    start: usize,
    cos: &Tensor<2>,
    sin: &Tensor<2>,
) -> Option<DynamicRowsPlan<GatherPlan>> {
    if !(reflex_kernels::fused_enabled() && is_kernel_device(cache.device())) {
        return None;
    }
    let rows = cos.dims()[0];
    cache
        .dynamic_rows_plan(&KernelGather, start, rows, cos.clone(), sin.clone())
        .ok()
}

/// One layer's fused `D` write by [`dynamic_plan`]'s plan: `k` (not rotated) and `v`
/// `[rows, kv_heads, head_dim]`, views allowed.
pub(super) fn write_dynamic(
    cache: &mut KvCache,
    plan: &DynamicRowsPlan<GatherPlan>,
    layer: usize,
    k: Tensor<3>,
    v: Tensor<3>,
) -> Result<(), reflex_cache::CacheError> {
    cache.write_dynamic_rows_with(&KernelGather, plan, layer, k, v)
}

#[cfg(test)]
mod tests {
    use burn::tensor::DType;
    use reflex_cache::{CacheLayout, KvShape, Regions};

    use super::*;

    /// On the CPU the kernel gather runs reflex-kernels' reference: bitwise the cache's merge.
    #[test]
    fn kernel_gather_is_bitwise_the_cache_merge() {
        let device = Device::flex();
        let (l, f, n, s, layers, kvh, hd) = (2, 5, 3, 4, 2, 1, 8);
        let layout = CacheLayout::new(
            Regions {
                prefix_len: l,
                frame_len: f,
                max_frames: n,
                dynamic_len: s,
            },
            KvShape {
                layers,
                kv_heads: kvh,
                head_dim: hd,
            },
        )
        .unwrap();
        let mut a = KvCache::new(layout, 10000.0, DType::F32, &device).unwrap();
        let mut b = KvCache::new(layout, 10000.0, DType::F32, &device).unwrap();
        let rows = |r: usize, seed: u64| {
            let v = crate::noise::gaussian(seed, r * kvh * hd);
            Tensor::<3>::from_data(burn::tensor::TensorData::new(v, [r, kvh, hd]), &device)
        };
        let per_layer = |r: usize, seed: u64| -> Vec<Tensor<3>> {
            (0..layers).map(|i| rows(r, seed * 10 + i as u64)).collect()
        };
        for c in [&mut a, &mut b] {
            c.set_prefix(&per_layer(l, 1), &per_layer(l, 2), &[true, true])
                .unwrap();
        }
        for chunk in 0..2 * n as u64 + 1 {
            let (k, v) = (per_layer(f, 100 + chunk), per_layer(f, 200 + chunk));
            let valid = [true, true, chunk % 2 == 0, true, false];
            for c in [&mut a, &mut b] {
                c.push_frame(&k, &v, &valid).unwrap();
            }
            assert_eq!(a.merge().unwrap(), b.merge_with(&KernelGather).unwrap());
            for layer in 0..layers {
                let (ka, va) = a.merged_context_kv(layer).unwrap();
                let (kb, vb) = b.merged_context_kv(layer).unwrap();
                let bits = |t: Tensor<3>| -> Vec<u32> {
                    t.into_data()
                        .try_into_vec::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect()
                };
                assert_eq!(bits(ka), bits(kb), "chunk {chunk} layer {layer} keys");
                assert_eq!(bits(va), bits(vb), "chunk {chunk} layer {layer} values");
            }
            a.split();
            b.split();
        }
    }
}
