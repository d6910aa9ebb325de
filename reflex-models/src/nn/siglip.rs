//! The SigLIP vision transformer (also the body of SmolVLM's vision encoder): conv patch
//! embedding, learned position embeddings, pre-LN encoder layers with biased attention and a
//! tanh-GELU MLP, and the post-LayerNorm. HF key layout under `…vision_model`:
//! `embeddings.{patch_embedding,position_embedding}`, `encoder.layers.{i}.{layer_norm1,
//! self_attn.{q,k,v,out}_proj, layer_norm2, mlp.{fc1,fc2}}`, `post_layernorm`.

use burn::nn::conv::Conv2d;
use burn::nn::{Embedding, LayerNorm, Linear};
use burn::prelude::*;
use reflex_kernels::{KernelError, activation, dynamic_attention, layer_norm_module, linear};

use super::activation::Activation;
use super::decoder::AttentionProj;
use crate::loader::VarBuilder;

/// Shape of a SigLIP vision tower.
#[derive(Config, Debug, PartialEq)]
pub struct SiglipVisionConfig {
    /// Width.
    pub hidden_size: usize,
    /// MLP inner width.
    pub intermediate_size: usize,
    /// Encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Patch side (= conv stride).
    pub patch_size: usize,
    /// Input image side.
    pub image_size: usize,
    /// LayerNorm epsilon.
    #[config(default = 1e-6)]
    pub layer_norm_eps: f64,
    /// Input channels.
    #[config(default = 3)]
    pub num_channels: usize,
    /// MLP activation.
    #[config(default = "Activation::GeluTanh")]
    pub activation: Activation,
}

impl SiglipVisionConfig {
    /// Patches per side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Tokens per image (`grid²`).
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Head dimension.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// Patch and position embeddings.
#[derive(Module, Debug)]
pub struct SiglipEmbeddings {
    /// `Conv2d(C, W, kernel = stride = patch)` with bias.
    pub patch_embedding: Conv2d,
    /// `[num_patches, W]`.
    pub position_embedding: Embedding,
}

impl SiglipEmbeddings {
    /// Patchifies and adds position embeddings `0..N` (row-major patch order).
    ///
    /// # Shapes
    /// - `images`: `[B, C, S, S]` in the activation dtype
    /// - output: `[B, N, W]`
    pub fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        let x = self.patch_embedding.forward(images); // [B, W, n, n]
        let [b, w, gh, gw] = x.dims();
        // Row-major before the residual stream starts: the in-place adds that follow would
        // otherwise keep the transposed layout through every layer.
        let x = reflex_kernels::row_major(x.reshape([b, w, gh * gw]).swap_dims(1, 2));
        let pos = self.position_embedding.weight.val().narrow(0, 0, gh * gw);
        x + pos.unsqueeze_dim::<3>(0)
    }
}

/// Multi-head self-attention with biases (`out_proj` naming): the decoder's [`AttentionProj`]
/// with as many K/V heads as query heads, so Q/K/V pack at load the same way (one matmul on a
/// kernel device, the three projections on CPU).
#[derive(Module, Debug)]
pub struct SiglipAttention {
    /// `q_proj`, `k_proj`, `v_proj`, `out_proj` (as `o_proj`).
    pub proj: AttentionProj,
}

impl SiglipAttention {
    /// Loads `q_proj`, `k_proj`, `v_proj`, `out_proj` (biased) at `vb`.
    pub fn load(vb: &VarBuilder, width: usize, num_heads: usize) -> Self {
        let hd = width / num_heads;
        Self {
            proj: AttentionProj::load(vb, width, width, num_heads, num_heads, hd, true, "out_proj"),
        }
    }

    /// Bidirectional self-attention over all tokens.
    ///
    /// # Shapes
    /// - `x`: `[B, N, W]` → `[B, N, W]`
    ///
    /// # Errors
    /// What [`dynamic_attention`] rejects (not reachable: q, k, v share one shape).
    pub fn forward(&self, x: Tensor<3>) -> Result<Tensor<3>, KernelError> {
        let (q, k, v) = self.proj.qkv::<3, 4>(x);
        Ok(self.proj.out::<4, 3>(dynamic_attention(q, k, v, None)?))
    }
}

/// `fc2(act(fc1(x)))`.
#[derive(Module, Debug)]
pub struct SiglipMlp {
    /// `W → intermediate`.
    pub fc1: Linear,
    /// `intermediate → W`.
    pub fc2: Linear,
    /// Activation.
    #[module(skip)]
    pub activation: Activation,
}

/// One pre-LN encoder layer.
#[derive(Module, Debug)]
pub struct SiglipEncoderLayer {
    /// LayerNorm before attention.
    pub layer_norm1: LayerNorm,
    /// Attention.
    pub self_attn: SiglipAttention,
    /// LayerNorm before the MLP.
    pub layer_norm2: LayerNorm,
    /// MLP.
    pub mlp: SiglipMlp,
}

impl SiglipEncoderLayer {
    /// Loads `encoder.layers.{i}` at `vb`.
    pub fn load(vb: &VarBuilder, c: &SiglipVisionConfig) -> Self {
        let w = c.hidden_size;
        let at = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Self {
            layer_norm1: vb.layer_norm("layer_norm1", w, c.layer_norm_eps),
            self_attn: SiglipAttention::load(&at, w, c.num_attention_heads),
            layer_norm2: vb.layer_norm("layer_norm2", w, c.layer_norm_eps),
            mlp: SiglipMlp {
                fc1: mlp.linear("fc1", w, c.intermediate_size, true),
                fc2: mlp.linear("fc2", c.intermediate_size, w, true),
                activation: c.activation,
            },
        }
    }

    /// # Shapes
    /// - `x`: `[B, N, W]` → `[B, N, W]`
    ///
    /// # Errors
    /// See [`SiglipAttention::forward`]; `x` of another width than the layer's norms.
    pub fn forward(&self, x: Tensor<3>) -> Result<Tensor<3>, KernelError> {
        let x = x.clone()
            + self
                .self_attn
                .forward(layer_norm_module(&self.layer_norm1, x)?)?;
        let h = layer_norm_module(&self.layer_norm2, x.clone())?;
        let h = activation(linear(&self.mlp.fc1, h), self.mlp.activation.glu())?;
        Ok(x + linear(&self.mlp.fc2, h))
    }
}

/// The vision transformer (`…vision_model`).
#[derive(Module, Debug)]
pub struct SiglipVisionTransformer {
    /// Patch + position embeddings.
    pub embeddings: SiglipEmbeddings,
    /// `encoder.layers`.
    pub layers: Vec<SiglipEncoderLayer>,
    /// Final LayerNorm.
    pub post_layernorm: LayerNorm,
}

impl SiglipVisionTransformer {
    /// Loads the tower at `vb` (the `…vision_model` node).
    pub fn load(vb: &VarBuilder, c: &SiglipVisionConfig) -> Self {
        let emb = vb.pp("embeddings");
        Self {
            embeddings: SiglipEmbeddings {
                patch_embedding: emb.patch_conv(
                    "patch_embedding",
                    c.num_channels,
                    c.hidden_size,
                    c.patch_size,
                ),
                position_embedding: emb.embedding(
                    "position_embedding",
                    c.num_patches(),
                    c.hidden_size,
                ),
            },
            layers: (0..c.num_hidden_layers)
                .map(|i| SiglipEncoderLayer::load(&vb.pp("encoder").pp("layers").pp(i), c))
                .collect(),
            post_layernorm: vb.layer_norm("post_layernorm", c.hidden_size, c.layer_norm_eps),
        }
    }

    /// # Shapes
    /// - `images`: `[B, C, S, S]` in the activation dtype
    /// - output: `[B, N, W]` after the post-LayerNorm
    ///
    /// # Errors
    /// See [`SiglipAttention::forward`].
    pub fn forward(&self, images: Tensor<4>) -> Result<Tensor<3>, KernelError> {
        let mut x = self.embeddings.forward(images);
        for layer in &self.layers {
            x = layer.forward(x)?;
        }
        layer_norm_module(&self.post_layernorm, x)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, TensorData};

    use super::*;
    use crate::testing::{rel_err, seeded, values};

    fn tensor<const R: usize>(v: Vec<f32>, shape: [usize; R]) -> Tensor<R> {
        Tensor::from_data(TensorData::new(v, shape), (&Device::flex(), DType::F32))
    }

    fn linear(seed: u64, d: usize) -> Linear {
        Linear {
            weight: burn::module::Param::from_tensor(tensor(seeded(seed, d * d), [d, d])),
            bias: Some(burn::module::Param::from_tensor(tensor(
                seeded(seed + 1, d),
                [d],
            ))),
        }
    }

    fn attention(d: usize, heads: usize) -> SiglipAttention {
        SiglipAttention {
            proj: AttentionProj {
                q_proj: linear(10, d),
                k_proj: linear(12, d),
                v_proj: linear(14, d),
                o_proj: linear(16, d),
                packed_qkv: None,
                num_heads: heads,
                num_kv_heads: heads,
                head_dim: d / heads,
            },
        }
    }

    /// Packed, one biased matmul gives the attention of the three projections (to f32 rounding),
    /// and the column views left in `q_proj`/`k_proj`/`v_proj` are the checkpoint's weights and
    /// biases bit for bit.
    #[test]
    fn packed_qkv_attention_matches_the_separate_projections() {
        let (b, n, d, heads) = (2, 5, 24, 3);
        let plain = attention(d, heads);
        let packed = SiglipAttention {
            proj: attention(d, heads).proj.into_packed(),
        };
        assert!(
            packed
                .proj
                .packed_qkv
                .as_ref()
                .is_some_and(|p| p.is_packed())
        );
        let x = tensor(seeded(20, b * n * d), [b, n, d]);
        let y0 = plain.forward(x.clone()).unwrap();
        let y1 = packed.forward(x).unwrap();
        assert_eq!(y0.dims(), y1.dims());
        let e = rel_err(
            &values(y1.flatten::<1>(0, 2)),
            &values(y0.flatten::<1>(0, 2)),
        );
        assert!(e < 1e-6, "rel {e}");
        let bits = |t: Tensor<1>| values(t).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for (a, p) in [
            (&plain.proj.q_proj, &packed.proj.q_proj),
            (&plain.proj.k_proj, &packed.proj.k_proj),
            (&plain.proj.v_proj, &packed.proj.v_proj),
        ] {
            assert_eq!(
                bits(a.weight.val().flatten(0, 1)),
                bits(p.weight.val().flatten(0, 1))
            );
            let bias = |l: &Linear| l.bias.as_ref().unwrap().val();
            assert_eq!(bits(bias(a)), bits(bias(p)));
        }
    }

    /// On the CPU backends the tower loads unpacked, so CPU results stay the checkpoint's
    /// three projections.
    #[test]
    fn cpu_load_keeps_the_projections_separate() {
        let session = crate::loader::LoadSession::random(
            crate::loader::RandomWeights::new(1),
            &Device::flex(),
            DType::F32,
        );
        let a = SiglipAttention::load(&session.root(), 24, 3);
        assert!(a.proj.packed_qkv.is_none());
        session.finish().unwrap();
    }
}
