#![allow(unsafe_code)] // FFI to CUPTI, loaded at run time.

//! cubecl's CUDA stream, found once per thread. cubecl 0.11 launches on a stream it creates and
//! never hands out, and a library call (cuBLASLt) must go on that same stream to order with
//! burn's kernels and to be recorded into their CUDA graphs. So a no-op probe kernel is launched
//! through cubecl while a CUPTI callback on `cuLaunchKernel` reads the stream argument of that
//! one launch, picked out by the kernel's name.

use std::cell::Cell;
use std::ffi::{CStr, c_char, c_void};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

use cubecl::prelude::*;

use super::CublasReason;
use crate::kernels::precompiled::Precompiled;

const PROBE_ENTRY: &str = "reflex_stream_probe";
const PROBE_BODY: &str = "extern \"C\" __global__ void reflex_stream_probe(unsigned int* out) {}\n";

/// `CUPTI_CB_DOMAIN_DRIVER_API`.
const DOMAIN_DRIVER: u32 = 1;
/// `CUPTI_DRIVER_TRACE_CBID_cuLaunchKernel` and its per-thread-stream twin `_ptsz`.
const CBID_LAUNCH: [u32; 2] = [307, 442];
/// `CUPTI_API_ENTER`.
const SITE_ENTER: u32 = 0;
/// `CUPTI_ERROR_MULTIPLE_SUBSCRIBERS_NOT_SUPPORTED`: another CUPTI client (a profiler, the
/// bench's `ktrace.so`) holds the one subscriber slot.
const CUPTI_MULTIPLE_SUBSCRIBERS: i32 = 39;
/// Set by `bench/gpu/ktrace.c` when it, holding the subscriber slot, sees the probe launch.
const STREAM_ENV: &str = "REFLEX_PROBED_CUDA_STREAM";

/// `CUpti_CallbackData` (cupti_callbacks.h).
#[repr(C)]
struct CallbackData {
    site: u32,
    function_name: *const c_char,
    function_params: *const c_void,
    return_value: *mut c_void,
    symbol_name: *const c_char,
    context: *mut c_void,
    context_uid: u32,
    correlation_data: *mut u64,
    correlation_id: u32,
}

/// `cuLaunchKernel_params` (generated_cuda_meta.h).
#[repr(C)]
struct LaunchKernelParams {
    f: *mut c_void,
    grid: [u32; 3],
    block: [u32; 3],
    shared_bytes: u32,
    stream: *mut c_void,
    kernel_params: *mut *mut c_void,
    extra: *mut *mut c_void,
}

type Callback = unsafe extern "C" fn(*mut c_void, u32, u32, *const c_void);
type Subscribe = unsafe extern "C" fn(*mut *mut c_void, Callback, *mut c_void) -> i32;
type Enable = unsafe extern "C" fn(u32, *mut c_void, u32, u32) -> i32;
type Unsubscribe = unsafe extern "C" fn(*mut c_void) -> i32;
type Finalize = unsafe extern "C" fn() -> i32;

struct Cupti {
    subscribe: Subscribe,
    enable: Enable,
    unsubscribe: Unsubscribe,
    finalize: Option<Finalize>,
    _lib: libloading::Library,
}

/// Set to `0` to keep CUPTI attached after the probe (the A/B of the detach).
const FINALIZE_ENV: &str = "REFLEX_CUPTI_FINALIZE";

fn cupti() -> Result<&'static Cupti, CublasReason> {
    static CUPTI: OnceLock<Option<Cupti>> = OnceLock::new();
    CUPTI
        .get_or_init(|| {
            let (lib, _) = super::dylib::open("REFLEX_CUPTI", &["libcupti.so.13", "libcupti.so"])?;
            // SAFETY: the symbols have these C signatures (cupti_callbacks.h).
            unsafe {
                Some(Cupti {
                    subscribe: *lib.get::<Subscribe>(b"cuptiSubscribe\0").ok()?,
                    enable: *lib.get::<Enable>(b"cuptiEnableCallback\0").ok()?,
                    unsubscribe: *lib.get::<Unsubscribe>(b"cuptiUnsubscribe\0").ok()?,
                    finalize: lib.get::<Finalize>(b"cuptiFinalize\0").ok().map(|f| *f),
                    _lib: lib,
                })
            }
        })
        .as_ref()
        .ok_or(CublasReason::NoCupti)
}

/// The stream the probe launch named (0: not seen yet).
static SEEN: AtomicUsize = AtomicUsize::new(0);
/// One probe at a time: [`SEEN`] is shared.
static PROBING: Mutex<()> = Mutex::new(());

unsafe extern "C" fn on_launch(_user: *mut c_void, domain: u32, cbid: u32, data: *const c_void) {
    if domain != DOMAIN_DRIVER || !CBID_LAUNCH.contains(&cbid) || data.is_null() {
        return;
    }
    // SAFETY: for these callback ids CUPTI passes a `CUpti_CallbackData` whose params are
    // `cuLaunchKernel_params`, valid for the duration of the call.
    unsafe {
        let data = &*(data as *const CallbackData);
        if data.site != SITE_ENTER || data.symbol_name.is_null() || data.function_params.is_null() {
            return;
        }
        if CStr::from_ptr(data.symbol_name).to_bytes() == PROBE_ENTRY.as_bytes() {
            let params = &*(data.function_params as *const LaunchKernelParams);
            SEEN.store(params.stream as usize, Ordering::SeqCst);
        }
    }
}

/// The probe: one no-op launch through cubecl, then a flush, which returns once cubecl's device
/// thread has made every earlier launch of this thread's stream (the probe's included).
fn launch_probe(client: &Client) -> Result<(), CublasReason> {
    let buf = client.empty(4);
    Precompiled::new(PROBE_BODY, "", PROBE_ENTRY, 32).launch(client, [1, 1, 1], vec![buf]);
    client.flush().map_err(|_| CublasReason::Cubecl)
}

fn probe(client: &Client) -> Result<usize, CublasReason> {
    let _one = PROBING.lock().unwrap_or_else(|e| e.into_inner());
    let cupti = cupti()?;
    SEEN.store(0, Ordering::SeqCst);
    let mut sub: *mut c_void = std::ptr::null_mut();
    // SAFETY: `sub` is written on success; `on_launch` matches `CUpti_CallbackFunc`.
    let code = unsafe { (cupti.subscribe)(&mut sub, on_launch, std::ptr::null_mut()) };
    if code == CUPTI_MULTIPLE_SUBSCRIBERS {
        // A tracer holds the slot; `ktrace.so` reports the probe's stream through the environment.
        launch_probe(client)?;
        return std::env::var(STREAM_ENV)
            .ok()
            .and_then(|v| super::parse_pointer(&v))
            .ok_or(CublasReason::Cupti {
                call: "cuptiSubscribe",
                code,
            });
    }
    if code != 0 {
        return Err(CublasReason::Cupti {
            call: "cuptiSubscribe",
            code,
        });
    }
    let result = (|| {
        for cbid in CBID_LAUNCH {
            // SAFETY: `sub` is a live subscriber.
            let code = unsafe { (cupti.enable)(1, sub, DOMAIN_DRIVER, cbid) };
            if code != 0 {
                return Err(CublasReason::Cupti {
                    call: "cuptiEnableCallback",
                    code,
                });
            }
        }
        launch_probe(client)?;
        match SEEN.load(Ordering::SeqCst) {
            0 => Err(CublasReason::ProbeMissed),
            s => Ok(s),
        }
    })();
    // SAFETY: `sub` is a live subscriber; after this no callback runs.
    unsafe { (cupti.unsubscribe)(sub) };
    // Detach CUPTI from the process: with it attached (subscriber gone or not), the loop's
    // graph replay ran 1.17x slower on an H200 (bench/gpu/RESULTS.md §00000). A later CUPTI
    // call (another thread's probe, under PROBING) attaches it again.
    if let Some(finalize) = cupti.finalize
        && std::env::var(FINALIZE_ENV).map_or(true, |v| v != "0")
    {
        // SAFETY: no subscriber of ours is live and no CUPTI call is in flight (PROBING).
        unsafe { finalize() };
    }
    result
}

thread_local! {
    /// This thread's cubecl stream (cubecl keeps one stream per calling thread).
    static STREAM: Cell<usize> = const { Cell::new(0) };
}

/// cubecl's stream for work submitted from this thread (a `CUstream`), probed on first use.
pub(crate) fn current(client: &Client) -> Result<*mut c_void, CublasReason> {
    let cached = STREAM.with(Cell::get);
    if cached != 0 {
        return Ok(cached as *mut c_void);
    }
    let s = probe(client)?;
    STREAM.with(|c| c.set(s));
    Ok(s as *mut c_void)
}
