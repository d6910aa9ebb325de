//! cuBLASLt behind [`crate::linear`] on CUDA (bf16/f16), on cubecl's own stream so it orders
//! with burn's kernels and is recorded into their CUDA graphs.
//!
//! cubecl 0.11 never hands out its stream, so [`stream`] finds it with a CUPTI callback around
//! one probe launch. Whatever is missing (CUPTI, cuBLASLt, a heuristic algorithm) or fails turns
//! cuBLASLt off for the rest of the process with the reason kept ([`cublaslt_status`]), and the
//! crate's tensor-core GEMM runs instead: a missing library never fails a call.

pub(crate) mod dylib;
pub(crate) mod layout;
#[cfg(feature = "cuda")]
mod lt;
#[cfg(feature = "cuda")]
mod stream;

#[cfg(feature = "cuda")]
pub(crate) use self::gemm::try_gemm;

#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
/// A pointer as C's `%p` prints it (`0x…`); `None` for null or anything else.
fn parse_pointer(v: &str) -> Option<usize> {
    let hex = v.trim().strip_prefix("0x")?;
    usize::from_str_radix(hex, 16).ok().filter(|&p| p != 0)
}

/// Why cuBLASLt is not running.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CublasReason {
    /// No loadable `libcupti.so` (the stream probe needs it); `REFLEX_CUPTI` may name it.
    NoCupti,
    /// No loadable `libcublasLt.so`; `REFLEX_CUBLASLT` may name it.
    NoCublasLt,
    /// The library lacks a symbol.
    Symbol(&'static str),
    /// A CUPTI call failed (39: another CUPTI client, e.g. a profiler, holds the subscriber).
    Cupti {
        /// The call.
        call: &'static str,
        /// Its `CUptiResult`.
        code: i32,
    },
    /// The probe launch reached the driver without the callback seeing it.
    ProbeMissed,
    /// cubecl refused a flush or a device pointer.
    Cubecl,
    /// A cuBLASLt call failed.
    Status {
        /// The call.
        call: &'static str,
        /// Its `cublasStatus_t`.
        status: i32,
    },
    /// The heuristic offered no algorithm for a problem.
    NoAlgorithm,
}

impl core::fmt::Display for CublasReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::NoCupti => write!(f, "no libcupti found (set REFLEX_CUPTI to its path)"),
            Self::NoCublasLt => write!(f, "no libcublasLt found (set REFLEX_CUBLASLT to its path)"),
            Self::Symbol(s) => write!(f, "libcublasLt has no {s}"),
            Self::Cupti { call, code } => write!(f, "{call} returned CUPTI error {code}"),
            Self::ProbeMissed => write!(f, "the stream probe's launch was not seen"),
            Self::Cubecl => write!(f, "cubecl refused a flush or a device pointer"),
            Self::Status { call, status } => write!(f, "{call} returned cuBLAS status {status}"),
            Self::NoAlgorithm => write!(f, "cuBLASLt's heuristic has no algorithm for a problem"),
        }
    }
}

/// Where the projection GEMM stands in this process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CublasStatus {
    /// Switched off ([`crate::set_cublaslt`]) or no CUDA build.
    Off,
    /// On, but no GEMM has asked for it yet.
    Untried,
    /// Every projection so far ran on cuBLASLt.
    Active,
    /// It failed once; the tensor-core GEMM runs since.
    Failed(CublasReason),
}

/// Where cuBLASLt stands (see [`CublasStatus`]).
pub fn cublaslt_status() -> CublasStatus {
    #[cfg(feature = "cuda")]
    {
        gemm::status()
    }
    #[cfg(not(feature = "cuda"))]
    {
        CublasStatus::Off
    }
}

#[cfg(feature = "cuda")]
mod gemm {
    use std::any::Any;
    use std::collections::HashMap;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Mutex, OnceLock};

    use burn_cubecl::tensor::CubeTensor;
    use cubecl::__private::Runtime;
    use cubecl::prelude::*;
    use cubecl::server::Handle;

    use super::layout::LtProblem;
    use super::{CublasReason, CublasStatus, lt, stream};

    type Server = <cubecl::cuda::CudaRuntime as Runtime>::Server;

    static USED: AtomicBool = AtomicBool::new(false);
    static FAILED: OnceLock<CublasReason> = OnceLock::new();

    pub(super) fn status() -> CublasStatus {
        if let Some(r) = FAILED.get() {
            CublasStatus::Failed(r.clone())
        } else if !crate::switch::cublaslt_enabled() {
            CublasStatus::Off
        } else if USED.load(Ordering::Relaxed) {
            CublasStatus::Active
        } else {
            CublasStatus::Untried
        }
    }

    /// A device pointer, and what keeps it in place while held.
    fn pointer(client: &Client, h: &Handle) -> Result<(u64, Box<dyn Any + Send>), CublasReason> {
        let r = client
            .get_resource::<Server>(h.clone())
            .map_err(|_| CublasReason::Cubecl)?;
        let ptr = r.resource().ptr;
        Ok((ptr, Box::new(r)))
    }

    /// A stream's workspace: the buffer, its pointer, the pin.
    struct Workspace {
        _handle: Handle,
        ptr: u64,
        _pin: Box<dyn Any + Send>,
    }

    fn workspace(client: &Client, stream: usize) -> Result<u64, CublasReason> {
        static WS: Mutex<Option<HashMap<usize, Workspace>>> = Mutex::new(None);
        let mut all = WS.lock().unwrap_or_else(|e| e.into_inner());
        let all = all.get_or_insert_with(HashMap::new);
        if let Some(ws) = all.get(&stream) {
            return Ok(ws.ptr);
        }
        let handle = client.empty(lt::WORKSPACE_BYTES);
        let (ptr, pin) = pointer(client, &handle)?;
        all.insert(
            stream,
            Workspace {
                _handle: handle,
                ptr,
                _pin: pin,
            },
        );
        Ok(ptr)
    }

    fn run(
        x: &CubeTensor,
        w: &CubeTensor,
        bias: Option<&CubeTensor>,
        out: &CubeTensor,
        p: &LtProblem,
    ) -> Result<(), CublasReason> {
        let client = &x.client;
        let lt = lt::lt()?;
        let stream = stream::current(client)?;
        let workspace = workspace(client, stream as usize)?;
        // Each pointer is a blocking round trip to cubecl's device thread, so once the last
        // returns, every launch this thread submitted before is on the stream ahead of ours.
        let (xp, _x) = pointer(client, &x.handle)?;
        let (wp, _w) = pointer(client, &w.handle)?;
        let b = bias.map(|b| pointer(client, &b.handle)).transpose()?;
        let (op, _o) = pointer(client, &out.handle)?;
        let ops = lt::Operands {
            x: xp,
            w: wp,
            bias: b.as_ref().map(|(p, _)| *p),
            out: op,
            workspace,
        };
        lt.run(p, &ops, stream)
    }

    /// `out = x·w (+ bias)` on cuBLASLt for operands laid out as [`LtProblem::row_major`] says,
    /// `out` contiguous `[M, N]`. `false` (nothing enqueued) when cuBLASLt is off or has failed
    /// in this process: the caller runs its own GEMM.
    pub(crate) fn try_gemm(
        x: &CubeTensor,
        w: &CubeTensor,
        bias: Option<&CubeTensor>,
        out: &CubeTensor,
        p: &LtProblem,
    ) -> bool {
        if !crate::switch::cublaslt_enabled() || FAILED.get().is_some() {
            return false;
        }
        match run(x, w, bias, out, p) {
            Ok(()) => {
                USED.store(true, Ordering::Relaxed);
                true
            }
            Err(e) => {
                if FAILED.set(e.clone()).is_ok() {
                    eprintln!(
                        "reflex-kernels: cuBLASLt off for this process ({e}); the tensor-core GEMM runs instead"
                    );
                }
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::parse_pointer;

    #[test]
    fn pointers_parse_as_printf_prints_them() {
        assert_eq!(parse_pointer("0x7f3a5c001230"), Some(0x7f3a_5c00_1230));
        assert_eq!(parse_pointer(" 0x10\n"), Some(16));
        for bad in ["(nil)", "0x0", "7f3a", "", "0xzz"] {
            assert_eq!(parse_pointer(bad), None, "{bad:?}");
        }
    }
}
