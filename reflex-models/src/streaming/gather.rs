//! The merge's window gather through reflex-kernels: one fused kernel per layer on CUDA (keys
//! rotated inside the copy; in the denoising loop's `D` writes, the queries too), plugged into [`KvCache::merge_with`](reflex_cache::KvCache::merge_with)
//! (reflex-cache cannot depend on reflex-kernels).

use core::ops::Range;
use std::cell::Cell;

use burn::prelude::*;
use reflex_cache::{DynamicRowsPlan, GatherError, KvCache, MergedContext, WindowGather};
use reflex_kernels::{GatherPlan, KernelError, is_kernel_device, merge_gather, merge_gather_query};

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
        zero_rows: Range<usize>,
    ) -> Result<GatherPlan, GatherError> {
        GatherPlan::new(src_rows, dst_start, cos, sin)
            .map(|p| p.with_zeroed(zero_rows))
            .map_err(GatherError::new)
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

/// The merge (`D` zeroed with it): the fused gather where reflex-kernels has kernels for the
/// cache's device (and they are enabled; `D` zeroed in the gather's launch), else the cache's
/// own ops (the CPU path, bitwise as before).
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

/// [`KernelGather`] for one layer's `D` write that also rotates the step's queries in the same
/// launch ([`merge_gather_query`]). The cache's gather interface carries K and V only, so the
/// queries go in and come out beside it.
struct QueryGather {
    q: Cell<Option<Tensor<3>>>,
}

impl WindowGather for QueryGather {
    type Plan = GatherPlan;

    fn plan(
        &self,
        src_rows: Vec<usize>,
        dst_start: usize,
        cos: Tensor<2>,
        sin: Tensor<2>,
        zero_rows: Range<usize>,
    ) -> Result<GatherPlan, GatherError> {
        KernelGather.plan(src_rows, dst_start, cos, sin, zero_rows)
    }

    fn gather(
        &self,
        plan: &GatherPlan,
        merged_k: Tensor<3>,
        merged_v: Tensor<3>,
        ring_k: &Tensor<3>,
        ring_v: &Tensor<3>,
    ) -> Result<(Tensor<3>, Tensor<3>), GatherError> {
        let q = self.q.take().ok_or_else(taken)?;
        let (k, v, q) = merge_gather_query(merged_k, merged_v, ring_k, ring_v, q, plan)
            .map_err(GatherError::new)?;
        self.q.set(Some(q));
        Ok((k, v))
    }
}

/// The error of a second gather through one [`QueryGather`] (the cache gathers once per write).
fn taken() -> GatherError {
    GatherError::new(KernelError::Argument(
        "the queries were taken by an earlier gather",
    ))
}

/// One layer's fused `D` write by [`dynamic_plan`]'s plan, with the step's queries rotated in
/// the same launch: `q` `[rows, heads, head_dim]`, `k` `[rows, kv_heads, head_dim]` (neither
/// rotated) and `v`, views allowed → the rotated queries, contiguous.
pub(super) fn write_dynamic_query(
    cache: &mut KvCache,
    plan: &DynamicRowsPlan<GatherPlan>,
    layer: usize,
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
) -> Result<Tensor<3>, reflex_cache::CacheError> {
    let gather = QueryGather {
        q: Cell::new(Some(q)),
    };
    cache.write_dynamic_rows_with(&gather, plan, layer, k, v)?;
    gather
        .q
        .take()
        .ok_or_else(|| reflex_cache::CacheError::Gather(taken()))
}

#[cfg(test)]
mod tests {
    use burn::tensor::DType;
    use reflex_cache::{CacheLayout, KvShape, Regions};

    use super::*;

    /// A cache layout of `[prefix, frame, max frames, D]` rows and `[layers, kv heads, head dim]`.
    fn layout([l, f, n, s]: [usize; 4], [layers, kvh, hd]: [usize; 3]) -> CacheLayout {
        CacheLayout::new(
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
        .unwrap()
    }

    /// On the CPU the kernel gather runs reflex-kernels' reference: bitwise the cache's merge.
    #[test]
    fn kernel_gather_is_bitwise_the_cache_merge() {
        let device = Device::flex();
        let (l, f, n, s, layers, kvh, hd) = (2, 5, 3, 4, 2, 1, 8);
        let layout = layout([l, f, n, s], [layers, kvh, hd]);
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

    /// The loop's `D` write with the queries: on the CPU, bitwise the cache's rotate-and-write
    /// of the keys and RoPE of the queries op by op; a stale plan is refused.
    #[test]
    fn dynamic_write_with_queries_is_bitwise_rope_then_write() {
        let device = Device::flex();
        let (l, f, n, s, layers, kvh, hd, heads) = (2, 3, 2, 4, 2, 1, 8, 3);
        let layout = layout([l, f, n, s], [layers, kvh, hd]);
        let t = |shape: [usize; 3], seed: u64| {
            let v = crate::noise::gaussian(seed, shape.iter().product());
            Tensor::<3>::from_data(burn::tensor::TensorData::new(v, shape), &device)
        };
        let per_layer = |r: usize, seed: u64| -> Vec<Tensor<3>> {
            (0..layers)
                .map(|i| t([r, kvh, hd], seed * 10 + i as u64))
                .collect()
        };
        let mut a = KvCache::new(layout, 10000.0, DType::F32, &device).unwrap();
        let mut b = KvCache::new(layout, 10000.0, DType::F32, &device).unwrap();
        for c in [&mut a, &mut b] {
            c.set_prefix(&per_layer(l, 1), &per_layer(l, 2), &[true, true])
                .unwrap();
            c.push_frame(&per_layer(f, 3), &per_layer(f, 4), &[true; 3])
                .unwrap();
        }
        let merged = a.merge().unwrap();
        assert_eq!(merged, b.merge().unwrap());
        // Rows 1.. of D (SmolVLA's action rows; Pi0 writes from row 0).
        let (start, rows) = (1, s - 1);
        let positions = &merged.dynamic_positions()[start..start + rows];
        let (cos, sin) = a.rope().cos_sin(positions, &device);
        let plan = dynamic_plan_for(&b, start, &cos, &sin);
        for layer in 0..layers {
            // Q, K, V as views of one packed projection, as the loop has them.
            let packed = t([rows, heads + 2 * kvh, hd], 50 + layer as u64);
            let q = packed.clone().narrow(1, 0, heads);
            let k = packed.clone().narrow(1, heads, kvh);
            let v = packed.narrow(1, heads + kvh, kvh);
            let want_q = reflex_kernels::rope(q.clone(), &cos, &sin).unwrap();
            let k_rot = reflex_kernels::rope(k.clone(), &cos, &sin).unwrap();
            a.write_dynamic_rows(layer, start, k_rot, v.clone())
                .unwrap();
            let got_q = write_dynamic_query(&mut b, &plan, layer, q, k, v).unwrap();
            assert_eq!(bits(got_q.clone()), bits(want_q));
            assert_eq!(got_q.dims(), [rows, heads, hd]);
            let (ka, va) = a.merged_kv(layer).unwrap();
            let (kb, vb) = b.merged_kv(layer).unwrap();
            assert_eq!(bits(ka), bits(kb), "layer {layer} keys");
            assert_eq!(bits(va), bits(vb), "layer {layer} values");
        }
        // A plan of an earlier merge: typed, and nothing written.
        b.split();
        b.push_frame(&per_layer(f, 5), &per_layer(f, 6), &[true; 3])
            .unwrap();
        b.merge().unwrap();
        let packed = t([rows, heads + 2 * kvh, hd], 90);
        let err = write_dynamic_query(
            &mut b,
            &plan,
            0,
            packed.clone().narrow(1, 0, heads),
            packed.clone().narrow(1, heads, kvh),
            packed.narrow(1, heads + kvh, kvh),
        );
        assert!(matches!(
            err,
            Err(reflex_cache::CacheError::StaleDynamicPlan { .. })
        ));
    }

    /// [`dynamic_plan`] without its device check (the CPU runs the reference gathers).
    fn dynamic_plan_for(
        cache: &KvCache,
        start: usize,
        cos: &Tensor<2>,
        sin: &Tensor<2>,
    ) -> DynamicRowsPlan<GatherPlan> {
        cache
            .dynamic_rows_plan(
                &KernelGather,
                start,
                cos.dims()[0],
                cos.clone(),
                sin.clone(),
            )
            .unwrap()
    }

    fn bits<const R: usize>(t: Tensor<R>) -> Vec<u32> {
        t.into_data()
            .try_into_vec::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect()
    }
}
