//! Attention on the GPU kernels: the dynamic queries over the merged buffer, the prefix encodes and
//! SigLIP's encoder.

use burn::prelude::*;

use crate::error::{check_device, check_float};
use crate::{KernelError, reference};

/// `masked` laid out the way [`dynamic_attention`]'s kernels read it, for a mask that serves many
/// calls (the expert's loop mask: 18 layers × 10 steps). On a kernel device with fused kernels
/// on, a contiguous copy when it is not contiguous, made once here instead of in every call (an
/// H100 trace showed the uploaded loop mask copied 180 times per loop; likely padded rows).
/// Elsewhere `masked` as it is.
///
/// # Shapes
/// - `masked`: `[B or 1, H or 1, Tq, Tk]` → the same
pub fn attention_mask(masked: Tensor<4, Bool>) -> Tensor<4, Bool> {
    #[cfg(feature = "cuda")]
    if crate::switch::fused_enabled() && crate::switch::is_kernel_device(&masked.device()) {
        return crate::cube::contiguous_mask(masked);
    }
    masked
}

/// Scaled dot-product attention with grouped K/V heads and a per-query key mask, as
/// reflex-models' `attention` (scale `hd^-0.5`, masked scores [`reference::MASK_VALUE`],
/// softmax in f32). `masked` is burn's convention, **`true` = masked out**, as
/// `reflex_cache::mask_tensor` produces it.
///
/// CUDA, a mask shared by the heads:
/// - bf16/f16 with `hd` a multiple of 8 up to 256 (tensor cores on, sm_80+): the tensor-core
///   kernel (`kernels/attention_tc.cu`): a KV head's (token, head) rows as one mma problem,
///   f32 scores and online softmax, head dims zero-padded to a multiple of 64;
/// - otherwise with `hd` a multiple of 32, at most 512: the FFMA flash-decoding kernel — one
///   cube per (query token, KV head, key split), one plane per query head of the group, all in
///   f32 — and a combine kernel when the keys were split.
///
/// Elsewhere, or for other head dims: [`reference::attention`].
///
/// # Shapes
/// - `q`: `[B, Tq, H, hd]`; `k`, `v`: `[B, Tk, KV, hd]` (`H` a multiple of `KV`)
/// - `masked`: `[B or 1, H or 1, Tq, Tk]`; `None` = every key
/// - output: `[B, Tq, H, hd]` in `q`'s dtype
///
/// # Errors
/// Inconsistent shapes, dtypes or devices, `Tk = 0`.
pub fn dynamic_attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    masked: Option<&Tensor<4, Bool>>,
) -> Result<Tensor<4>, KernelError> {
    check_float("q", &q)?;
    let device = q.device();
    let [b, tq, h, hd] = q.dims();
    let [bk, tk, kvh, hdk] = k.dims();
    for (what, t) in [("k", &k), ("v", &v)] {
        check_float(what, t)?;
        check_device(what, t, &device)?;
        if t.dtype() != q.dtype() {
            return Err(KernelError::DType {
                what,
                expected: q.dtype(),
                got: t.dtype(),
            });
        }
    }
    if bk != b || hdk != hd || kvh == 0 || !h.is_multiple_of(kvh) || tk == 0 || v.dims() != k.dims()
    {
        return Err(KernelError::Shape {
            what: "k/v (need [B, Tk > 0, KV | H, hd] like q)",
            expected: vec![b, 0, kvh.max(1), hd],
            got: k.dims().to_vec(),
        });
    }
    if let Some(m) = masked {
        check_device("masked", m, &device)?;
        let [mb, mh, mq, mk] = m.dims();
        if (mb != 1 && mb != b) || (mh != 1 && mh != h) || mq != tq || mk != tk {
            return Err(KernelError::Shape {
                what: "masked",
                expected: vec![b, 1, tq, tk],
                got: m.dims().to_vec(),
            });
        }
    }
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&q)
        && (crate::cube::attention_supported(&q)
            || (crate::switch::tensor_cores_enabled()
                && crate::cube::tensor_core_device(&device)
                && crate::tc_plan::attention_tensor_cores(q.dtype(), hd)))
        && masked.is_none_or(|m| m.dims()[1] == 1)
    {
        return Ok(crate::cube::attention(q, k, v, masked));
    }
    Ok(reference::attention(q, k, v, masked))
}

#[cfg(test)]
mod tests {
    use burn::tensor::TensorData;

    use super::*;
    use crate::oracle::{self, Rng, widen};
    use crate::test_util::{devices, host, tensor};

    #[test]
    fn gqa_masked_attention_matches_f64_with_an_empty_row() {
        let (b, tq, tk, h, kvh, hd) = (2, 3, 9, 4, 2, 8);
        let mut rng = Rng::new(8);
        let q = rng.normals(b * tq * h * hd, 1.0);
        let k = rng.normals(b * tk * kvh * hd, 1.0);
        let v = rng.normals(b * tk * kvh * hd, 1.0);
        let mut allow = rng.bools(b * tq * tk, 0.6);
        allow[tk..2 * tk].iter_mut().for_each(|a| *a = false);
        for device in devices() {
            for (mask_b, masked) in [(b, true), (1, true), (1, false)] {
                let a = &allow[..mask_b * tq * tk];
                let out_mask: Vec<bool> = a.iter().map(|x| !x).collect();
                let at = Tensor::<4, Bool>::from_data(
                    TensorData::new(out_mask, [mask_b, 1, tq, tk]),
                    &device,
                );
                let want = oracle::attention(
                    &widen(&q),
                    &widen(&k),
                    &widen(&v),
                    masked.then_some(a),
                    [b, tq, tk, h, kvh, hd],
                );
                // The mask as given and as `attention_mask` lays it out for many calls.
                for m in [at.clone(), attention_mask(at.clone())] {
                    let out = dynamic_attention(
                        tensor(&q, [b, tq, h, hd], &device),
                        tensor(&k, [b, tk, kvh, hd], &device),
                        tensor(&v, [b, tk, kvh, hd], &device),
                        masked.then_some(&m),
                    )
                    .unwrap();
                    let (rel, _) = oracle::errors(&host(out), &want);
                    assert!(rel < 2e-6, "mask_b={mask_b} masked={masked}: rel {rel}");
                }
            }
        }
    }

    #[test]
    fn inconsistent_shapes_are_typed_errors() {
        let device = Device::flex();
        let q = Tensor::<4>::ones([1, 2, 3, 8], &device);
        let kv = Tensor::<4>::ones([1, 5, 2, 8], &device);
        assert!(dynamic_attention(q.clone(), kv.clone(), kv.clone(), None).is_err());
        let kv = Tensor::<4>::ones([1, 5, 1, 8], &device);
        let bad =
            Tensor::<4, Bool>::from_data(TensorData::new(vec![true; 8], [1, 1, 2, 4]), &device);
        assert!(matches!(
            dynamic_attention(q.clone(), kv.clone(), kv.clone(), Some(&bad)),
            Err(KernelError::Shape { what: "masked", .. })
        ));
        let empty = Tensor::<4>::ones([1, 0, 1, 8], &device);
        assert!(dynamic_attention(q, empty.clone(), empty, None).is_err());
    }
}
