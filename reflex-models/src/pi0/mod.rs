//! PI0 and PI0.5 (PaliGemma with a Gemma action expert), batch size 1.
//!
//! See the crate docs for the API and its conventions.

pub(crate) mod context;
pub(crate) mod forward;
mod head;
mod infer;
pub mod masks;
mod model;
pub mod paths;
pub(crate) mod sample;

pub use context::{Context, LayerKv, SegmentKv, SegmentPlan};
pub use forward::{ConcatAttention, Embedded, StepConstants, SuffixAttention};
pub use head::{Pi0Head, Pi05Head, PiHead, Suffix};
pub use infer::reconcile;
pub use model::{LoadOptions, LoadedPi, PaliGemma, PaliGemmaWithExpert, PiModel};
pub use sample::{FrameInputs, Noise, Sampled, StepTrace, euler_times};

#[cfg(test)]
mod api_tests;
#[cfg(test)]
mod load_tests;
