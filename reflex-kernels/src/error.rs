//! The crate's error type.

use burn::tensor::DType;

/// Everything the public functions reject before running anything.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KernelError {
    /// A tensor's shape does not fit the operation.
    #[error("{what}: expected shape {expected:?}, got {got:?}")]
    Shape {
        /// Which tensor (e.g. `"x"`, `"weight"`).
        what: &'static str,
        /// The expected dims (`0` stands for "any size").
        expected: Vec<usize>,
        /// The dims received.
        got: Vec<usize>,
    },
    /// A tensor is not a floating-point tensor.
    #[error("{what}: dtype {got:?} is not a float dtype")]
    NotFloat {
        /// Which tensor.
        what: &'static str,
        /// Its dtype.
        got: DType,
    },
    /// Two tensors that must share a dtype do not.
    #[error("{what}: expected dtype {expected:?}, got {got:?}")]
    DType {
        /// Which tensor.
        what: &'static str,
        /// The dtype it must have.
        expected: DType,
        /// Its dtype.
        got: DType,
    },
    /// Tensors of one call live on different devices.
    #[error("{what} is on another device than the first input")]
    Device {
        /// Which tensor.
        what: &'static str,
    },
    /// A scalar argument is outside its domain (non-positive epsilon, out-of-range row index…).
    #[error("invalid argument: {0}")]
    Argument(&'static str),
    /// A profiler range was asked for where there is no CUDA device to profile.
    #[error("a profiler range needs a CUDA device (a build with the `cuda` feature)")]
    NoProfiler,
    /// The CUDA driver refused a call (the profiler range).
    #[cfg(feature = "cuda")]
    #[error("CUDA driver: {0:?}")]
    Driver(cudarc::driver::DriverError),
}

/// `Ok` if `t` holds floats (plain or quantized).
pub(crate) fn check_float<const R: usize, K: burn::tensor::kind::Basic>(
    what: &'static str,
    t: &burn::Tensor<R, K>,
) -> Result<(), KernelError> {
    let got = t.dtype();
    if got.is_float() || matches!(got, DType::QFloat(_)) {
        Ok(())
    } else {
        Err(KernelError::NotFloat { what, got })
    }
}

/// `Ok` if `t` has exactly the dims `expected` (`0` = any).
pub(crate) fn check_dims<const R: usize, K: burn::tensor::kind::Basic>(
    what: &'static str,
    t: &burn::Tensor<R, K>,
    expected: &[usize],
) -> Result<(), KernelError> {
    let got = t.dims();
    let ok =
        got.len() == expected.len() && got.iter().zip(expected).all(|(g, e)| *e == 0 || g == e);
    if ok {
        Ok(())
    } else {
        Err(KernelError::Shape {
            what,
            expected: expected.to_vec(),
            got: got.to_vec(),
        })
    }
}

/// `Ok` if `t` lives on `device`.
pub(crate) fn check_device<const R: usize, K: burn::tensor::kind::Basic>(
    what: &'static str,
    t: &burn::Tensor<R, K>,
    device: &burn::tensor::Device,
) -> Result<(), KernelError> {
    if &t.device() == device {
        Ok(())
    } else {
        Err(KernelError::Device { what })
    }
}

/// `Ok` if `epsilon` is positive and finite.
pub(crate) fn check_epsilon(epsilon: f64) -> Result<(), KernelError> {
    if epsilon.is_finite() && epsilon > 0.0 {
        Ok(())
    } else {
        Err(KernelError::Argument("epsilon must be positive and finite"))
    }
}

/// `Ok` if the last axis of `t` is `d`.
pub(crate) fn check_last<const R: usize>(
    what: &'static str,
    t: &burn::Tensor<R>,
    d: usize,
) -> Result<(), KernelError> {
    let dims = t.dims();
    if R == 0 || dims[R - 1] != d {
        let mut expected = vec![0; R.max(1)];
        expected[R.max(1) - 1] = d;
        return Err(KernelError::Shape {
            what,
            expected,
            got: dims.to_vec(),
        });
    }
    Ok(())
}
