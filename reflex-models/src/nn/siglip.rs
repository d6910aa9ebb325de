//! The SigLIP vision transformer (also the body of SmolVLM's vision encoder): conv patch
//! embedding, learned position embeddings, pre-LN encoder layers with biased attention and a
//! tanh-GELU MLP, and the post-LayerNorm. HF key layout under `…vision_model`:
//! `embeddings.{patch_embedding,position_embedding}`, `encoder.layers.{i}.{layer_norm1,
//! self_attn.{q,k,v,out}_proj, layer_norm2, mlp.{fc1,fc2}}`, `post_layernorm`.

use burn::nn::conv::Conv2d;
use burn::nn::{Embedding, LayerNorm, Linear};
use burn::prelude::*;
use reflex_kernels::{KernelError, dynamic_attention, linear};

use super::activation::Activation;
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
        let x = x.reshape([b, w, gh * gw]).swap_dims(1, 2);
        let pos = self.position_embedding.weight.val().narrow(0, 0, gh * gw);
        x + pos.unsqueeze_dim::<3>(0)
    }
}

/// Multi-head self-attention with biases (`out_proj` naming).
#[derive(Module, Debug)]
pub struct SiglipAttention {
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    /// Heads.
    pub num_heads: usize,
}

impl SiglipAttention {
    /// Bidirectional self-attention over all tokens.
    ///
    /// # Shapes
    /// - `x`: `[B, N, W]` → `[B, N, W]`
    ///
    /// # Errors
    /// What [`dynamic_attention`] rejects (not reachable: q, k, v share one shape).
    pub fn forward(&self, x: Tensor<3>) -> Result<Tensor<3>, KernelError> {
        let [b, n, w] = x.dims();
        let hd = w / self.num_heads;
        let split = |t: Tensor<3>| t.reshape([b, n, self.num_heads, hd]);
        let q = split(linear(&self.q_proj, x.clone()));
        let k = split(linear(&self.k_proj, x.clone()));
        let v = split(linear(&self.v_proj, x));
        let a = dynamic_attention(q, k, v, None)?.reshape([b, n, w]);
        Ok(linear(&self.out_proj, a))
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
            self_attn: SiglipAttention {
                q_proj: at.linear("q_proj", w, w, true),
                k_proj: at.linear("k_proj", w, w, true),
                v_proj: at.linear("v_proj", w, w, true),
                out_proj: at.linear("out_proj", w, w, true),
                num_heads: c.num_attention_heads,
            },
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
    /// See [`SiglipAttention::forward`].
    pub fn forward(&self, x: Tensor<3>) -> Result<Tensor<3>, KernelError> {
        let x = x.clone() + self.self_attn.forward(self.layer_norm1.forward(x))?;
        let h = self.layer_norm2.forward(x.clone());
        let h = linear(
            &self.mlp.fc2,
            self.mlp.activation.forward(linear(&self.mlp.fc1, h)),
        );
        Ok(x + h)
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
        Ok(self.post_layernorm.forward(x))
    }
}
