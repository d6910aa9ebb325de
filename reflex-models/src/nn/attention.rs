//! The attention ops: reflex-kernels' reference (scaled dot-product with grouped K/V heads, f32
//! softmax, masked scores set to [`MASK_VALUE`]), the single copy of these ops. Masks come in
//! burn's convention (`true` = masked out), as `reflex_cache::mask_tensor` — the one place the
//! convention flips — produces them. The prefix encodes, SigLIP's encoder and the denoising
//! loop call `reflex_kernels::dynamic_attention`: these same ops on CPU, the fused kernels on
//! CUDA (tensor cores in bf16).

pub use reflex_kernels::reference::{MASK_VALUE, attention};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{devices, max_abs_diff, seeded};
    use burn::prelude::*;
    use burn::tensor::TensorData;

    /// f64 reference: per query head, softmax over allowed keys.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        tq: usize,
        tk: usize,
        h: usize,
        kvh: usize,
        hd: usize,
        allow: &[bool],
    ) -> Vec<f64> {
        let mut out = vec![0.0; tq * h * hd];
        for i in 0..tq {
            for head in 0..h {
                let kv = head / (h / kvh);
                let scores: Vec<f64> = (0..tk)
                    .map(|j| {
                        let s: f64 = (0..hd)
                            .map(|d| {
                                q[(i * h + head) * hd + d] as f64
                                    * k[(j * kvh + kv) * hd + d] as f64
                            })
                            .sum();
                        s / (hd as f64).sqrt()
                    })
                    .collect();
                let m = (0..tk)
                    .filter(|&j| allow[i * tk + j])
                    .map(|j| scores[j])
                    .fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = (0..tk)
                    .map(|j| {
                        if allow[i * tk + j] {
                            (scores[j] - m).exp()
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let z: f64 = w.iter().sum();
                for d in 0..hd {
                    out[(i * h + head) * hd + d] = (0..tk)
                        .map(|j| w[j] / z * v[(j * kvh + kv) * hd + d] as f64)
                        .sum();
                }
            }
        }
        out
    }

    #[test]
    fn gqa_masked_attention_matches_f64_reference() {
        let (tq, tk, h, kvh, hd) = (3, 5, 4, 2, 8);
        let q = seeded(1, tq * h * hd);
        let k = seeded(2, tk * kvh * hd);
        let v = seeded(3, tk * kvh * hd);
        let allow: Vec<bool> = (0..tq * tk).map(|i| (i * 7) % 3 != 0).collect();
        let expected = reference(&q, &k, &v, tq, tk, h, kvh, hd, &allow);
        for device in devices() {
            let t = |d: &[f32], s: [usize; 4]| {
                Tensor::<4>::from_data(TensorData::new(d.to_vec(), s), &device)
            };
            let mask = Tensor::<4, Bool>::from_data(
                TensorData::new(allow.iter().map(|a| !a).collect::<Vec<_>>(), [1, 1, tq, tk]),
                &device,
            );
            let out = attention(
                t(&q, [1, tq, h, hd]),
                t(&k, [1, tk, kvh, hd]),
                t(&v, [1, tk, kvh, hd]),
                Some(&mask),
            );
            let got: Vec<f32> = out.into_data().try_into_vec::<f32>().unwrap();
            let err = max_abs_diff(&got, &expected);
            assert!(err < 1e-5, "max abs error {err}");
        }
    }

    #[test]
    fn fully_masked_row_is_uniform_not_nan() {
        for device in devices() {
            let k =
                Tensor::<4>::from_data(TensorData::new(seeded(4, 3 * 4), [1, 3, 1, 4]), &device);
            let v =
                Tensor::<4>::from_data(TensorData::new(seeded(5, 3 * 4), [1, 3, 1, 4]), &device);
            let q = Tensor::<4>::from_data(TensorData::new(seeded(6, 4), [1, 1, 1, 4]), &device);
            let none =
                Tensor::<4, Bool>::from_data(TensorData::new(vec![true; 3], [1, 1, 1, 3]), &device);
            let out: Vec<f32> = attention(q, k, v.clone(), Some(&none))
                .into_data()
                .try_into_vec::<f32>()
                .unwrap();
            let mean: Vec<f32> = v.mean_dim(1).into_data().try_into_vec::<f32>().unwrap();
            assert!(max_abs_diff(&out, &mean.iter().map(|x| *x as f64).collect::<Vec<_>>()) < 1e-6);
        }
    }
}
