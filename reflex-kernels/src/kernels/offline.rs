//! The CUDA C++ that cubecl would hand NVRTC for a kernel, made without a GPU: the kernel's
//! definition built from hand-made compilation arguments for an H100-like device, then cubecl's
//! CUDA C++ compiler. For `cubecl-texts` (and `bench/gpu/check_cuda.py --cubecl`), so a cubecl
//! kernel's source is compiled by NVRTC before a device call.

use std::sync::Arc;

use cubecl::Compiler;
use cubecl::cuda::compiler::CudaBackend;
use cubecl::cuda::{CudaCompilationOptions, CudaCompiler};
use cubecl::features::Features;
use cubecl::ir::{DeviceIdentity, HardwareProperties, MemoryDeviceProperties};
use cubecl::prelude::*;

/// One tensor argument's compilation argument (no in-place aliasing).
pub(crate) fn tensor_arg() -> TensorCompilationArg {
    TensorCompilationArg {
        meta: TensorMetaCompilationArg { len: (), rank: () },
        buffer: BufferCompilationArg { inplace: None },
    }
}

/// A `Sequence<u32>` argument of `len` runtime values.
pub(crate) fn sequence_arg(len: usize) -> SequenceCompilationArg<u32> {
    (0..len).map(|_| ()).collect()
}

/// The launch settings of a 1-D cube of `units`, as the launchers use.
pub(crate) fn settings(units: u32) -> KernelSettings {
    KernelSettings::new(
        CubeDim::new_1d(units).into(),
        ExecutionMode::Checked,
        AddressType::U32,
    )
}

/// An H100's properties as far as kernel expansion reads them (plane width, limits).
pub(crate) fn device() -> Arc<DeviceProperties> {
    let hardware = HardwareProperties {
        load_width: 128,
        vector_register_count: None,
        plane_size_min: 32,
        plane_size_max: 32,
        max_bindings: 32,
        max_shared_memory_size: 232_448,
        max_cube_count: (i32::MAX as u32, 65_535, 65_535),
        max_units_per_cube: 1024,
        max_cube_dim: (1024, 1024, 64),
        num_streaming_multiprocessors: Some(132),
        num_tensor_cores: None,
        min_tensor_cores_dim: None,
        num_cpu_cores: None,
        last_level_cache_size: None,
        max_vector_size: VectorSize::MAX,
        cube_mma_reserved_shared_memory: 0,
    };
    let props = DeviceProperties::new(
        Features::default(),
        MemoryDeviceProperties::new(u64::MAX, 256),
        hardware,
        cubecl::profile::TimingMethod::Device,
        DeviceIdentity {
            name: "offline sm_90".into(),
            fingerprint: "offline_sm_90".into(),
            physical: None,
        },
    );
    Arc::new(props)
}

/// Target properties (their MMA layouts only matter to matrix kernels, which these are not).
pub(crate) fn target() -> Arc<TargetProperties> {
    Arc::new(TargetProperties::default())
}

/// The CUDA C++ of `kernel` as the runtime compiles it on an sm_90 device (its features: grid
/// constants, clusters, fast math and tanh).
pub(crate) fn cuda_source(kernel: &impl CubeKernel) -> String {
    let definition = define_kernel(kernel).expect("the kernel expands");
    let mut options = CudaCompilationOptions::default();
    let f = &mut options.cpp.supports_features;
    (
        f.fast_math,
        f.dp4a,
        f.grid_constants,
        f.clusters,
        f.elect_sync,
        f.fast_tanh,
    ) = (true, true, true, true, true, true);
    CudaCompiler::new(CudaBackend::Cpp)
        .compile(definition, &options)
        .expect("cubecl's CUDA C++ compiler takes the definition")
        .to_string()
}
