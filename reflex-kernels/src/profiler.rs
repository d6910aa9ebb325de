//! A profiler range: `cuProfilerStart` on creation, `cuProfilerStop` on drop. A profiler started
//! with `--profile-from-start off` (Nsight Compute, Nsight Systems) then records only the GPU
//! work launched inside it, e.g. one chunk after the warm-up (`reflex bench --profile-chunk`).

use crate::KernelError;

/// Profile collection on CUDA device `ordinal`'s primary context while alive.
#[must_use = "the range closes when this is dropped"]
pub struct ProfilerRange {
    // Dropped in order: the profiler stops while the context is still held.
    #[cfg(feature = "cuda")]
    _range: (
        cudarc::driver::Profiler,
        std::sync::Arc<cudarc::driver::CudaContext>,
    ),
}

/// Starts a profiler range on CUDA device `ordinal` (binds its primary context, the one cubecl
/// uses, to this thread). Without a profiler attached it costs nothing and records nothing.
///
/// # Errors
/// [`KernelError::NoProfiler`] in a build without the `cuda` feature; the driver's error
/// where the device or the call is refused.
#[cfg(feature = "cuda")]
pub fn profiler_range(ordinal: usize) -> Result<ProfilerRange, KernelError> {
    let ctx = cudarc::driver::CudaContext::new(ordinal).map_err(KernelError::Driver)?;
    let profiler = cudarc::driver::Profiler::new().map_err(KernelError::Driver)?;
    Ok(ProfilerRange {
        _range: (profiler, ctx),
    })
}

/// Without the `cuda` feature there is nothing to profile.
///
/// # Errors
/// Always [`KernelError::NoProfiler`].
#[cfg(not(feature = "cuda"))]
pub fn profiler_range(ordinal: usize) -> Result<ProfilerRange, KernelError> {
    let _ = ordinal;
    Err(KernelError::NoProfiler)
}

#[cfg(all(test, not(feature = "cuda")))]
mod tests {
    #[test]
    fn a_build_without_cuda_refuses_the_range() {
        assert!(matches!(
            super::profiler_range(0),
            Err(crate::KernelError::NoProfiler)
        ));
    }
}
