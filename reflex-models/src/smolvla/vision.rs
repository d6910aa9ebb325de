//! SmolVLM's connector: the pixel shuffle that folds `s × s` neighbouring patches into one
//! token, and the bias-free projection to the text width. The vision encoder itself is the
//! shared SigLIP tower ([`crate::nn::siglip`]): SmolVLM's has the same layout and, for a
//! full-size image, the position ids `0..N` in row-major patch order.

use burn::nn::Linear;
use burn::prelude::*;
use reflex_kernels::linear;

/// Pixel shuffle (space-to-depth) with factor `scale` on a square patch grid.
///
/// Output token `(I, J)` runs row-major over the `(n/s) × (n/s)` grid; its features are the
/// concatenation, over the `s × s` sub-patches `(di, dj)` taken row-major, of the `C` features
/// of patch `(I·s + di, J·s + dj)` (transformers' `SmolVLMConnector.pixel_shuffle`).
///
/// # Shapes
/// - `x`: `[B, n·n, C]`, `n` a multiple of `scale`
/// - output: `[B, (n/s)², s²·C]`
///
/// # Panics
/// If the token count is not a square of a multiple of `scale` (the model validates its
/// configuration first).
pub fn pixel_shuffle(x: Tensor<3>, scale: usize) -> Tensor<3> {
    let [b, t, c] = x.dims();
    let n = (t as f64).sqrt().round() as usize;
    assert!(
        n * n == t && scale > 0 && n.is_multiple_of(scale),
        "pixel_shuffle: {t} tokens are not an n×n grid with n a multiple of {scale}"
    );
    let m = n / scale;
    // Row-major patch index (I·s + di)·n + J·s + dj is the layout [B·I, di, J, (dj, C)].
    x.reshape([b * m, scale, m, scale * c])
        .swap_dims(1, 2)
        .reshape([b, m * m, scale * scale * c])
}

/// `connector`: pixel shuffle, then `modality_projection.proj` (no bias).
#[derive(Module, Debug)]
pub struct SmolVlmConnector {
    /// `vision_width · s² → text_width`.
    pub proj: Linear,
    /// Pixel-shuffle factor `s`.
    pub scale_factor: usize,
}

impl SmolVlmConnector {
    /// # Shapes
    /// - `x`: `[B, n·n, vision_width]` → `[B, (n/s)², text_width]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        linear(&self.proj, pixel_shuffle(x, self.scale_factor))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// The shuffle against the index rule written out on the host.
    #[test]
    fn pixel_shuffle_follows_the_row_major_sub_patch_rule() {
        for device in crate::testing::devices() {
            for (b, n, s, c) in [(1, 4, 2, 3), (2, 6, 3, 2), (1, 8, 4, 1)] {
                let t = n * n;
                let data: Vec<f32> = (0..b * t * c).map(|i| i as f32).collect();
                let x = Tensor::<3>::from_data(TensorData::new(data.clone(), [b, t, c]), &device);
                let got: Vec<f32> = pixel_shuffle(x, s).into_data().try_into_vec().unwrap();
                let m = n / s;
                let mut want = Vec::new();
                for bi in 0..b {
                    for i in 0..m {
                        for j in 0..m {
                            for di in 0..s {
                                for dj in 0..s {
                                    let patch = (i * s + di) * n + j * s + dj;
                                    for ch in 0..c {
                                        want.push(data[(bi * t + patch) * c + ch]);
                                    }
                                }
                            }
                        }
                    }
                }
                assert_eq!(got, want, "b {b} n {n} s {s} c {c}");
            }
        }
    }
}
