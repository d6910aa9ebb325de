//! Hand-written CUDA C++ kernels handed to cubecl as precompiled source: NVRTC compiles each
//! (text, `#define`s) pair once, on first use, and cubecl launches it on its own stream, so it
//! orders with burn's kernels and records into CUDA graphs.

use cubecl::ir::metadata::Info;
use cubecl::ir::settings::Dim3;
use cubecl::ir::{ElemType, UIntKind};
use cubecl::prelude::*;
use cubecl::server::{Handle, KernelArguments};

/// Whether `client`'s device can run the tensor-core texts: CUDA (cubecl's CPU runtime, in local
/// checks, cannot load CUDA C++) on sm_80 or newer (cp.async and bf16 mma.sync; cubecl reports
/// sm_80+ as `copy_async`).
pub fn tensor_core_client(client: &Client) -> bool {
    client.name() == "cuda" && client.features().copy_async
}

/// The device's multiprocessor count (132 on an H100 when the runtime does not say).
pub fn sms(client: &Client) -> usize {
    client
        .properties()
        .hardware
        .num_streaming_multiprocessors
        .unwrap_or(132) as usize
}

/// One entry point of a kernel text, compiled with `defines` prepended.
pub struct Precompiled {
    /// The kernel text (a constant whose entry points no other text uses).
    pub body: &'static str,
    /// `#define` lines prepended to `body`.
    pub defines: String,
    /// The `extern "C"` entry point.
    pub entry: &'static str,
    /// Threads per CTA (the text's `__launch_bounds__`).
    pub threads: u32,
}

impl Precompiled {
    /// Entry point `entry` of `body` compiled with `defines`, `threads` per CTA.
    pub fn new(body: &'static str, defines: &str, entry: &'static str, threads: u32) -> Self {
        Self {
            body,
            defines: defines.to_string(),
            entry,
            threads,
        }
    }

    /// Launches on `grid` with `buffers` as the kernel's pointer arguments, in order.
    pub fn launch(self, client: &Client, grid: [u32; 3], buffers: Vec<Handle>) {
        let args = buffers
            .into_iter()
            .fold(KernelArguments::new(), |a, h| a.with_buffer(h.binding()));
        let [x, y, z] = grid;
        client.launch(Box::new(self), CubeCount::Static(x, y, z), args);
    }
}

impl KernelMetadata for Precompiled {
    fn id(&self) -> KernelId {
        // Keys cubecl's compilation caches. Entry points are unique across the texts, so with
        // the defines they fix the source.
        KernelId::new::<Self>().info((self.entry, self.defines.clone()))
    }

    fn address_type(&self) -> ElemType {
        ElemType::UInt(UIntKind::U32)
    }
}

impl CubeKernel for Precompiled {
    fn define(&self) -> KernelDefinition {
        let settings = KernelSettings::new(
            Dim3::new_1d(self.threads),
            ExecutionMode::Checked,
            AddressType::U32,
        );
        KernelDefinition {
            body: Scope::root(settings.clone()),
            settings,
            info: Info::default(),
        }
    }

    fn source(&self) -> Option<PrecompiledSource> {
        Some(PrecompiledSource {
            source: format!("{}{}", self.defines, self.body),
            entrypoint_name: self.entry.to_string(),
            lang: "cuda",
        })
    }
}
