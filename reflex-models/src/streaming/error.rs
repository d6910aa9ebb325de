//! The streaming policy's error type.

use reflex_cache::CacheError;

use crate::error::ModelError;

/// Errors of the streaming policy. Every one leaves the policy as it was before the call.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The model rejected an input or failed (wrong image shape, NaN/Inf pixels, state or
    /// noise, a token outside the vocabulary, …).
    #[error("model: {0}")]
    Model(ModelError),
    /// The device failed to execute queued work (seen when waiting for it).
    #[error("device: {0}")]
    Device(#[from] burn::tensor::ExecutionError),
    /// The cache rejected an operation or a layout.
    #[error("cache: {0}")]
    Cache(#[from] CacheError),
    /// A configuration value is invalid (zero frames, zero steps, …).
    #[error("streaming config: {0}")]
    Config(String),
    /// `act` before any frame was observed.
    #[error("act called with an empty window: observe a frame first")]
    EmptyWindow,
    /// The layout has a pinned instruction (`L > 0`) and `reset` was not called yet.
    #[error("the layout pins an instruction of {0} tokens: call reset(instruction) first")]
    NotReset(usize),
    /// The instruction does not have `L` tokens (with their masks), or has no valid token.
    #[error("instruction: {0}")]
    Instruction(String),
    /// A frame does not have the layout's `F` tokens.
    #[error(
        "frame has {got} tokens ({cameras} cameras, {text} text tokens), the layout has F = {expected}"
    )]
    FrameLength {
        /// The layout's `F`.
        expected: usize,
        /// Tokens of the frame.
        got: usize,
        /// Cameras in the frame.
        cameras: usize,
        /// Text tokens in the frame.
        text: usize,
    },
    /// The embedded frame's validity disagrees with the one computed from its masks (a model
    /// whose `frame_validity` and `embed_frame` disagree: a bug, reported rather than hidden).
    #[error("frame validity from the masks disagrees with the model's embedding")]
    FrameValidity,
}

impl From<ModelError> for StreamError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::Cache(c) => Self::Cache(c),
            other => Self::Model(other),
        }
    }
}
