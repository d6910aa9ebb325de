#![allow(unsafe_code)] // FFI to cuBLASLt, loaded at run time.

//! cuBLASLt, loaded at run time: one handle, one plan (descriptor, layouts, heuristic algorithm)
//! per problem, one workspace per stream so calls stay graph-capturable (cuBLASLt allocates
//! nothing when handed a workspace).

use std::collections::HashMap;
use std::ffi::c_void;
use std::sync::{Mutex, OnceLock};

use super::CublasReason;
use super::layout::{ColMajor, LtProblem};

type Status = i32;
type Handle = *mut c_void;

// cublasLt.h / library_types.h constants.
const COMPUTE_32F: i32 = 68;
const R_32F: i32 = 0;
const R_16F: i32 = 2;
const R_16BF: i32 = 14;
const DESC_TRANSA: u32 = 3;
const DESC_TRANSB: u32 = 4;
const DESC_EPILOGUE: u32 = 7;
const DESC_BIAS_POINTER: u32 = 8;
const EPILOGUE_BIAS: u32 = 4;
const OP_N: i32 = 0;
const PREF_MAX_WORKSPACE: u32 = 1;
const PREF_MIN_ALIGN: [u32; 4] = [5, 6, 7, 8];

/// Bytes of each stream's workspace (what cuBLAS itself reserves per stream on Hopper).
pub(crate) const WORKSPACE_BYTES: usize = 32 << 20;
/// The alignment promised to the heuristic: the GEMM's rows are only 16-byte aligned.
const MIN_ALIGN: u32 = 16;

/// `cublasLtMatmulAlgo_t`.
#[repr(C)]
#[derive(Clone, Copy)]
struct Algo {
    data: [u64; 8],
}

/// `cublasLtMatmulHeuristicResult_t`.
#[repr(C)]
#[derive(Clone, Copy)]
struct Heuristic {
    algo: Algo,
    workspace_size: usize,
    state: Status,
    waves: f32,
    reserved: [i32; 4],
}

struct Fns {
    create: unsafe extern "C" fn(*mut Handle) -> Status,
    desc_create: unsafe extern "C" fn(*mut Handle, i32, i32) -> Status,
    desc_set: unsafe extern "C" fn(Handle, u32, *const c_void, usize) -> Status,
    layout_create: unsafe extern "C" fn(*mut Handle, i32, u64, u64, i64) -> Status,
    pref_create: unsafe extern "C" fn(*mut Handle) -> Status,
    pref_set: unsafe extern "C" fn(Handle, u32, *const c_void, usize) -> Status,
    #[allow(clippy::type_complexity)]
    heuristic: unsafe extern "C" fn(
        Handle,
        Handle,
        Handle,
        Handle,
        Handle,
        Handle,
        Handle,
        i32,
        *mut Heuristic,
        *mut i32,
    ) -> Status,
    #[allow(clippy::type_complexity)]
    matmul: unsafe extern "C" fn(
        Handle,
        Handle,
        *const c_void,
        *const c_void,
        Handle,
        *const c_void,
        Handle,
        *const c_void,
        *const c_void,
        Handle,
        *mut c_void,
        Handle,
        *const Algo,
        *mut c_void,
        usize,
        *mut c_void,
    ) -> Status,
}

/// One problem's descriptors and algorithm, made once.
struct Plan {
    desc: Handle,
    a: Handle,
    b: Handle,
    d: Handle,
    algo: Algo,
    workspace: usize,
}

/// The library, its handle and the plans made so far.
pub(crate) struct Lt {
    fns: Fns,
    handle: Handle,
    /// The heuristic's preference, the same for every problem (workspace size, alignment).
    pref: Handle,
    plans: Mutex<HashMap<LtProblem, Plan>>,
    _lib: libloading::Library,
}

// SAFETY: the handle and descriptors are used under `plans`' lock (descriptors are mutated per
// call: the bias pointer); cuBLASLt handles may be shared across threads.
unsafe impl Send for Lt {}
unsafe impl Sync for Lt {}

fn check(call: &'static str, status: Status) -> Result<(), CublasReason> {
    if status == 0 {
        Ok(())
    } else {
        Err(CublasReason::Status { call, status })
    }
}

/// The process's cuBLASLt, loaded on first use.
pub(crate) fn lt() -> Result<&'static Lt, CublasReason> {
    static LT: OnceLock<Result<Lt, CublasReason>> = OnceLock::new();
    LT.get_or_init(load).as_ref().map_err(Clone::clone)
}

fn load() -> Result<Lt, CublasReason> {
    let (lib, _) = super::dylib::open("REFLEX_CUBLASLT", &["libcublasLt.so.13", "libcublasLt.so"])
        .ok_or(CublasReason::NoCublasLt)?;
    macro_rules! sym {
        ($name:literal) => {
            // SAFETY: the field's type is the symbol's C signature (cublasLt.h).
            *unsafe { lib.get(concat!($name, "\0").as_bytes()) }
                .map_err(|_| CublasReason::Symbol($name))?
        };
    }
    let fns = Fns {
        create: sym!("cublasLtCreate"),
        desc_create: sym!("cublasLtMatmulDescCreate"),
        desc_set: sym!("cublasLtMatmulDescSetAttribute"),
        layout_create: sym!("cublasLtMatrixLayoutCreate"),
        pref_create: sym!("cublasLtMatmulPreferenceCreate"),
        pref_set: sym!("cublasLtMatmulPreferenceSetAttribute"),
        heuristic: sym!("cublasLtMatmulAlgoGetHeuristic"),
        matmul: sym!("cublasLtMatmul"),
    };
    let mut handle: Handle = std::ptr::null_mut();
    // SAFETY: writes the handle on success.
    check("cublasLtCreate", unsafe { (fns.create)(&mut handle) })?;
    let mut lt = Lt {
        fns,
        handle,
        pref: std::ptr::null_mut(),
        plans: Mutex::new(HashMap::new()),
        _lib: lib,
    };
    let mut pref: Handle = std::ptr::null_mut();
    // SAFETY: writes the preference on success.
    check("cublasLtMatmulPreferenceCreate", unsafe {
        (lt.fns.pref_create)(&mut pref)
    })?;
    lt.pref_attr(pref, PREF_MAX_WORKSPACE, &(WORKSPACE_BYTES as u64))?;
    for attr in PREF_MIN_ALIGN {
        lt.pref_attr(pref, attr, &MIN_ALIGN)?;
    }
    lt.pref = pref;
    Ok(lt)
}

/// Device pointers of one call.
pub(crate) struct Operands {
    pub x: u64,
    pub w: u64,
    pub bias: Option<u64>,
    pub out: u64,
    pub workspace: u64,
}

impl Lt {
    fn desc_attr<T>(&self, desc: Handle, attr: u32, v: &T) -> Result<(), CublasReason> {
        // SAFETY: `v` is the attribute's value type, read for its size only.
        check("cublasLtMatmulDescSetAttribute", unsafe {
            (self.fns.desc_set)(desc, attr, v as *const T as *const c_void, size_of::<T>())
        })
    }

    fn pref_attr<T>(&self, pref: Handle, attr: u32, v: &T) -> Result<(), CublasReason> {
        // SAFETY: as in `desc_attr`.
        check("cublasLtMatmulPreferenceSetAttribute", unsafe {
            (self.fns.pref_set)(pref, attr, v as *const T as *const c_void, size_of::<T>())
        })
    }

    fn layout(&self, ty: i32, l: ColMajor) -> Result<Handle, CublasReason> {
        let mut h: Handle = std::ptr::null_mut();
        // SAFETY: writes the layout on success.
        check("cublasLtMatrixLayoutCreate", unsafe {
            (self.fns.layout_create)(&mut h, ty, l.rows, l.cols, l.ld)
        })?;
        Ok(h)
    }

    fn plan(&self, p: &LtProblem) -> Result<Plan, CublasReason> {
        let ty = if p.f16 { R_16F } else { R_16BF };
        let mut desc: Handle = std::ptr::null_mut();
        // SAFETY: writes the descriptor on success.
        check("cublasLtMatmulDescCreate", unsafe {
            (self.fns.desc_create)(&mut desc, COMPUTE_32F, R_32F)
        })?;
        self.desc_attr(desc, DESC_TRANSA, &OP_N)?;
        self.desc_attr(desc, DESC_TRANSB, &OP_N)?;
        if p.bias {
            self.desc_attr(desc, DESC_EPILOGUE, &EPILOGUE_BIAS)?;
        }
        let (a, b, d) = (
            self.layout(ty, p.a)?,
            self.layout(ty, p.b)?,
            self.layout(ty, p.d)?,
        );
        let mut found = [Heuristic {
            algo: Algo { data: [0; 8] },
            workspace_size: 0,
            state: 0,
            waves: 0.0,
            reserved: [0; 4],
        }];
        let mut count = 0i32;
        // SAFETY: every handle is live; `found` holds the one requested result.
        check("cublasLtMatmulAlgoGetHeuristic", unsafe {
            (self.fns.heuristic)(
                self.handle,
                desc,
                a,
                b,
                d,
                d,
                self.pref,
                1,
                found.as_mut_ptr(),
                &mut count,
            )
        })?;
        if count < 1 || found[0].state != 0 {
            return Err(CublasReason::NoAlgorithm);
        }
        Ok(Plan {
            desc,
            a,
            b,
            d,
            algo: found[0].algo,
            workspace: found[0].workspace_size.min(WORKSPACE_BYTES),
        })
    }

    /// Enqueues `p` on `stream`, making its plan first if it is new (host work only).
    pub(crate) fn run(
        &self,
        p: &LtProblem,
        ops: &Operands,
        stream: *mut c_void,
    ) -> Result<(), CublasReason> {
        let mut plans = self.plans.lock().unwrap_or_else(|e| e.into_inner());
        if !plans.contains_key(p) {
            let plan = self.plan(p)?;
            plans.insert(*p, plan);
        }
        let plan = &plans[p];
        if let Some(bias) = ops.bias {
            self.desc_attr(plan.desc, DESC_BIAS_POINTER, &(bias as *const c_void))?;
        }
        let (alpha, beta) = (1.0f32, 0.0f32);
        // SAFETY: the pointers are live device allocations of the layouts' sizes (the caller
        // holds them pinned), the workspace is `WORKSPACE_BYTES` and used by this stream only.
        check("cublasLtMatmul", unsafe {
            (self.fns.matmul)(
                self.handle,
                plan.desc,
                &alpha as *const f32 as *const c_void,
                ops.w as *const c_void,
                plan.a,
                ops.x as *const c_void,
                plan.b,
                &beta as *const f32 as *const c_void,
                ops.out as *const c_void,
                plan.d,
                ops.out as *mut c_void,
                plan.d,
                &plan.algo,
                ops.workspace as *mut c_void,
                plan.workspace,
                stream,
            )
        })
    }
}
