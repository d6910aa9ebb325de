//! `--device` and `--dtype`: what the user names, and the burn device and dtype it becomes.

use burn::prelude::*;
use burn::tensor::DType;
use clap::ValueEnum;

use crate::error::Result;

/// Where a model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum DeviceArg {
    /// The CPU (burn's flex backend).
    #[default]
    Cpu,
    /// The CPU through burn's ndarray backend (the second CPU oracle).
    Ndarray,
    /// The first CUDA GPU (needs a build with `--features cuda`).
    Cuda,
}

impl DeviceArg {
    /// The burn device.
    ///
    /// # Errors
    /// [`crate::CliError::NoCuda`] for `cuda` in a build without the `cuda` feature, and a bad-input
    /// error for a CPU backend left out of the build.
    pub fn device(self) -> Result<Device> {
        match self {
            DeviceArg::Cpu => cpu(),
            DeviceArg::Ndarray => ndarray(),
            DeviceArg::Cuda => cuda(),
        }
    }

    /// Whether this is one of the CPU backends (where Reflex is bitwise equal to Standard).
    pub fn is_cpu(self) -> bool {
        !matches!(self, DeviceArg::Cuda)
    }

    /// The name as typed.
    pub fn name(self) -> &'static str {
        match self {
            DeviceArg::Cpu => "cpu",
            DeviceArg::Ndarray => "ndarray",
            DeviceArg::Cuda => "cuda",
        }
    }
}

#[cfg(feature = "flex")]
fn cpu() -> Result<Device> {
    Ok(Device::flex())
}

#[cfg(not(feature = "flex"))]
fn cpu() -> Result<Device> {
    Err(crate::CliError::bad(
        "--device cpu",
        "built without the flex backend",
    ))
}

#[cfg(feature = "ndarray")]
#[allow(deprecated)]
fn ndarray() -> Result<Device> {
    Ok(Device::ndarray())
}

#[cfg(not(feature = "ndarray"))]
fn ndarray() -> Result<Device> {
    Err(crate::CliError::bad(
        "--device ndarray",
        "built without the ndarray backend",
    ))
}

#[cfg(feature = "cuda")]
fn cuda() -> Result<Device> {
    Ok(Device::cuda(0))
}

#[cfg(not(feature = "cuda"))]
fn cuda() -> Result<Device> {
    Err(crate::CliError::NoCuda)
}

/// A storage / compute dtype.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    /// 32-bit float.
    F32,
    /// bfloat16.
    Bf16,
}

impl DtypeArg {
    /// The burn dtype.
    pub fn burn(self) -> DType {
        match self {
            DtypeArg::F32 => DType::F32,
            DtypeArg::Bf16 => DType::BF16,
        }
    }

    /// The safetensors dtype.
    pub fn safetensors(self) -> safetensors::Dtype {
        match self {
            DtypeArg::F32 => safetensors::Dtype::F32,
            DtypeArg::Bf16 => safetensors::Dtype::BF16,
        }
    }

    /// The name as typed (`f32`, `bf16`).
    pub fn name(self) -> &'static str {
        match self {
            DtypeArg::F32 => "f32",
            DtypeArg::Bf16 => "bf16",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DtypeArg::F32 => 4,
            DtypeArg::Bf16 => 2,
        }
    }
}

/// The name of a burn dtype as the CLI prints it.
pub fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        DType::F64 => "f64",
        _ => "other",
    }
}
