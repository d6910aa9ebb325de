//! What the GPU binaries share: Pi0's reference shapes, seeded inputs on a device, host
//! read-back.

#![allow(dead_code)]

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_kernels::oracle::Rng;

/// Pi0 (DESIGN.md §7): action expert width, VLM width, their MLP widths, heads, head dim.
pub const EXPERT: usize = 1024;
/// PaliGemma (Gemma 2B) width.
pub const VLM: usize = 2048;
/// Expert MLP width.
pub const EXPERT_MLP: usize = 4096;
/// VLM MLP width.
pub const VLM_MLP: usize = 16384;
/// Query heads.
pub const HEADS: usize = 8;
/// K/V heads.
pub const KV_HEADS: usize = 1;
/// Head dim.
pub const HEAD_DIM: usize = 256;
/// The dynamic region: state token + H = 50 actions.
pub const DYN: usize = 51;
/// One frame: 2 cameras × 256 image tokens + 48 text tokens.
pub const FRAME: usize = 2 * 256 + 48;

/// SigLIP so400m width and MLP width; image tokens of one frame (2 cameras × 256).
pub const SIGLIP: usize = 1152;
/// SigLIP MLP width.
pub const SIGLIP_MLP: usize = 4304;
/// Image tokens of one frame.
pub const IMAGE_TOKENS: usize = 2 * 256;

/// SmolVLA's SigLIP: width, MLP width, and the patches of one 512×512 image (patch 16).
pub const SMOLVLA_SIGLIP: usize = 768;
/// SmolVLA's SigLIP MLP width.
pub const SMOLVLA_SIGLIP_MLP: usize = 3072;
/// Patches of one SmolVLA image.
pub const SMOLVLA_PATCHES: usize = 1024;

/// Every projection GEMM of one Pi0 chunk, `(what, M, K, N)`: `[M, K] · [K, N]`. Prefill (one
/// frame): SigLIP per layer ×27, the projector, Gemma 2B per layer ×18 (gate/up packed); the
/// loop: the expert per layer ×18 per flow step.
pub const GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("siglip qkvo", IMAGE_TOKENS, SIGLIP, SIGLIP),
    ("siglip fc1", IMAGE_TOKENS, SIGLIP, SIGLIP_MLP),
    ("siglip fc2", IMAGE_TOKENS, SIGLIP_MLP, SIGLIP),
    ("projector", IMAGE_TOKENS, SIGLIP, VLM),
    ("vlm q/o", FRAME, VLM, HEADS * HEAD_DIM),
    ("vlm k/v", FRAME, VLM, HEAD_DIM),
    ("vlm qkv", FRAME, VLM, (HEADS + 2 * KV_HEADS) * HEAD_DIM),
    ("vlm gate_up", FRAME, VLM, 2 * VLM_MLP),
    ("vlm down", FRAME, VLM_MLP, VLM),
    ("expert q", DYN, EXPERT, HEADS * HEAD_DIM),
    ("expert qkv", DYN, EXPERT, (HEADS + 2 * KV_HEADS) * HEAD_DIM),
    ("expert k/v", DYN, EXPERT, HEAD_DIM),
    ("expert o", DYN, HEADS * HEAD_DIM, EXPERT),
    ("expert gate_up", DYN, EXPERT, 2 * EXPERT_MLP),
    ("expert down", DYN, EXPERT_MLP, EXPERT),
];

/// The dtype's name in tables.
pub fn dtype_name(dtype: DType) -> &'static str {
    match dtype {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        _ => "other",
    }
}

/// Rounds host values the way `dtype` stores them (so an f64 oracle sees the kernel's inputs).
pub fn round_to(v: &[f32], dtype: DType) -> Vec<f32> {
    match dtype {
        DType::BF16 => v
            .iter()
            .map(|x| half::bf16::from_f32(*x).to_f32())
            .collect(),
        DType::F16 => v.iter().map(|x| half::f16::from_f32(*x).to_f32()).collect(),
        _ => v.to_vec(),
    }
}

/// Fresh normals of `shape` on `device` in `dtype`, and their host values after that rounding.
pub fn normal<const R: usize>(
    rng: &mut Rng,
    shape: [usize; R],
    scale: f32,
    device: &Device,
    dtype: DType,
) -> (Tensor<R>, Vec<f32>) {
    let v = round_to(&rng.normals(shape.iter().product(), scale), dtype);
    let t = Tensor::<R>::from_data(TensorData::new(v.clone(), shape), device).cast(dtype);
    (t, v)
}

/// [`normal`] shifted by `mean` (before the rounding to `dtype`).
pub fn normal_around<const R: usize>(
    rng: &mut Rng,
    shape: [usize; R],
    mean: f32,
    scale: f32,
    device: &Device,
    dtype: DType,
) -> (Tensor<R>, Vec<f32>) {
    let v: Vec<f32> = rng.normals(shape.iter().product(), scale);
    let v = round_to(&v.iter().map(|x| x + mean).collect::<Vec<_>>(), dtype);
    let t = Tensor::<R>::from_data(TensorData::new(v.clone(), shape), device).cast(dtype);
    (t, v)
}

/// A tensor's values as f64 (any float dtype).
pub fn host<const R: usize>(t: Tensor<R>) -> Vec<f64> {
    t.cast(DType::F32)
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 data")
        .into_iter()
        .map(f64::from)
        .collect()
}

/// Host f32 values as a device f32 tensor.
pub fn f32_tensor<const R: usize>(v: &[f32], shape: [usize; R], device: &Device) -> Tensor<R> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
}

/// A key-validity pattern like a merged window's: every frame's last `pad` text tokens invalid,
/// the dynamic region valid; Pi0's suffix rule (the state token sees itself only among `D`).
/// Returns `allow` `[DYN, ctx + DYN]` (true = may attend).
pub fn pi0_allow(frames: usize, pad: usize) -> Vec<bool> {
    let ctx = frames * FRAME;
    let tk = ctx + DYN;
    let mut allow = vec![false; DYN * tk];
    for i in 0..DYN {
        for j in 0..tk {
            allow[i * tk + j] = if j < ctx {
                j % FRAME < FRAME - pad
            } else if i == 0 {
                j == ctx
            } else {
                true
            };
        }
    }
    allow
}

/// `allow` (true = may attend) as burn's mask `[1, 1, rows, cols]` (true = masked out).
pub fn mask_tensor(allow: &[bool], rows: usize, cols: usize, device: &Device) -> Tensor<4, Bool> {
    let masked: Vec<bool> = allow.iter().map(|a| !a).collect();
    Tensor::from_data(TensorData::new(masked, [1, 1, rows, cols]), device)
}
