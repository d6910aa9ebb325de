//! Dtype mapping between safetensors and burn, and host-side conversion for small tensors
//! (parity cases, rewriting checkpoints). Loading converts through burn itself.

use burn::prelude::Device;
use burn::tensor::DType;
use half::{bf16, f16};
use safetensors::tensor::Dtype;

use crate::error::{ModelError, Result};

/// True when the compute dtype is one the loader can produce.
pub fn is_float_target(dtype: DType) -> bool {
    matches!(dtype, DType::F32 | DType::F16 | DType::BF16)
}

/// Maps a stored float dtype onto burn's.
pub fn burn_dtype(dtype: Dtype) -> Option<DType> {
    match dtype {
        Dtype::F32 => Some(DType::F32),
        Dtype::F16 => Some(DType::F16),
        Dtype::BF16 => Some(DType::BF16),
        Dtype::F64 => Some(DType::F64),
        _ => None,
    }
}

fn decode(bytes: &[u8], from: Dtype) -> Vec<f32> {
    match from {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F64 => bytes
            .chunks_exact(8)
            .map(|c| {
                let mut a = [0u8; 8];
                a.copy_from_slice(c);
                f64::from_le_bytes(a) as f32
            })
            .collect(),
        other => unreachable!("decode called with non-float dtype {other:?}"),
    }
}

fn encode(values: &[f32], to: DType) -> Vec<u8> {
    match to {
        DType::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        // Round to nearest even, as torch's `.to(bfloat16)` / `.to(float16)` do.
        DType::BF16 => values
            .iter()
            .flat_map(|v| bf16::from_f32(*v).to_le_bytes())
            .collect(),
        DType::F16 => values
            .iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect(),
        other => unreachable!("encode called with unsupported target {other:?}"),
    }
}

/// Converts stored little-endian float bytes (f32, f16, bf16, f64) into `to`'s little-endian
/// bytes (f32, bf16, f16; a pass-through when the dtypes agree), rounding to nearest even.
pub fn convert(bytes: Vec<u8>, from: Dtype, to: DType) -> Vec<u8> {
    if burn_dtype(from) == Some(to) {
        return bytes;
    }
    encode(&decode(&bytes, from), to)
}

/// `Ok` when a model can compute in `dtype` on `device` (f32, bf16 or f16, supported there).
///
/// # Errors
/// [`ModelError::Config`] naming the dtype.
pub fn check_dtype(device: &Device, dtype: DType) -> Result<()> {
    if is_float_target(dtype) && device.supports_dtype(dtype) {
        Ok(())
    } else {
        Err(ModelError::Config(format!(
            "compute dtype {dtype:?} is not available on this device"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_roundtrip_and_rounding() {
        let vals = [1.0f32, -2.5, 3.140625, 1.0e-3];
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let b = convert(bytes.clone(), Dtype::F32, DType::BF16);
        assert_eq!(b.len(), 8);
        let back = convert(b, Dtype::BF16, DType::F32);
        let back = decode(&back, Dtype::F32);
        for (v, w) in vals.iter().zip(&back) {
            assert!((v - w).abs() <= v.abs() * 2f32.powi(-8), "{v} vs {w}");
        }
        assert_eq!(convert(bytes.clone(), Dtype::F32, DType::F32), bytes);
    }
}
