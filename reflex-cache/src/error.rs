//! The crate's one error type: every caller mistake is reported, never panicked on.

use burn::tensor::DType;
use thiserror::Error;

/// Errors of the cache's bookkeeping and tensor layers.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CacheError {
    /// A layout size that must be positive is zero.
    #[error("cache layout: {what} must be at least 1")]
    ZeroSize {
        /// Which size (e.g. `"frame_len"`).
        what: &'static str,
    },
    /// Rotate-half RoPE needs an even head dimension.
    #[error("cache layout: head_dim must be even for rotate-half RoPE, got {0}")]
    OddHeadDim(usize),
    /// A pad mask (validity vector) has the wrong length.
    #[error("{what}: validity mask has {got} entries, expected {expected}")]
    ValidityLength {
        /// Which region the mask belongs to.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Length received.
        got: usize,
    },
    /// The suffix rule's block-start vector does not have one entry per dynamic token.
    #[error("suffix rule has {got} entries, layout has {expected} dynamic tokens")]
    SuffixLength {
        /// The layout's dynamic length `S`.
        expected: usize,
        /// The rule's length.
        got: usize,
    },
    /// More frames were given than the window holds.
    #[error("{got} frames given, the window holds at most {max}")]
    TooManyFrames {
        /// The window size `N`.
        max: usize,
        /// Frames given.
        got: usize,
    },
    /// A per-layer argument has the wrong number of layers.
    #[error("{what}: {got} layers given, the cache has {expected}")]
    LayerCount {
        /// Which argument.
        what: &'static str,
        /// The layout's layer count.
        expected: usize,
        /// Layers given.
        got: usize,
    },
    /// A layer index is out of range.
    #[error("layer {layer} out of range (the cache has {layers} layers)")]
    LayerOutOfRange {
        /// The index asked for.
        layer: usize,
        /// The layout's layer count.
        layers: usize,
    },
    /// A logical frame index is out of range of the current window.
    #[error("frame {index} out of range (the window holds {frames} frames)")]
    FrameOutOfRange {
        /// The index asked for (0 = oldest).
        index: usize,
        /// Frames in the window.
        frames: usize,
    },
    /// A tensor has the wrong shape.
    #[error("{what}: shape {got:?}, expected {expected:?}")]
    Shape {
        /// Which tensor.
        what: &'static str,
        /// Expected dims.
        expected: Vec<usize>,
        /// Dims received.
        got: Vec<usize>,
    },
    /// A tensor has the wrong dtype.
    #[error("{what}: dtype {got:?}, the cache stores {expected:?}")]
    DType {
        /// Which tensor.
        what: &'static str,
        /// The cache's dtype.
        expected: DType,
        /// The dtype received.
        got: DType,
    },
    /// A tensor lives on another device than the cache.
    #[error("{what}: tensor is on another device than the cache")]
    Device {
        /// Which tensor.
        what: &'static str,
    },
    /// The cache only stores float dtypes.
    #[error("the cache stores float K/V, {0:?} is not a float dtype")]
    NotFloat(DType),
    /// The RoPE table does not fit the layout.
    #[error(
        "RoPE table: head_dim {table_head_dim} / {table_positions} positions, layout needs head_dim {head_dim} / {positions} positions"
    )]
    RopeTable {
        /// The table's head dimension.
        table_head_dim: usize,
        /// Positions the table covers.
        table_positions: usize,
        /// The layout's head dimension.
        head_dim: usize,
        /// Positions the layout can produce.
        positions: usize,
    },
    /// The layout has a pinned prefix (`L > 0`) but `set_prefix` was not called yet.
    #[error("the layout has a pinned prefix of {0} tokens but set_prefix was not called")]
    PrefixNotSet(usize),
    /// A partial write of `D` does not fit its `S` rows.
    #[error("dynamic rows {start}..{start}+{rows} do not fit the {dynamic_len} dynamic rows")]
    DynamicRows {
        /// First `D` row written.
        start: usize,
        /// Rows given.
        rows: usize,
        /// The layout's dynamic length `S`.
        dynamic_len: usize,
    },
    /// A [`DynamicRowsPlan`](crate::DynamicRowsPlan) made for a merge with another `D` offset
    /// (the window held another number of frames).
    #[error(
        "dynamic-rows plan made for D at row {planned}, the merged buffer's D is at row {offset}"
    )]
    StaleDynamicPlan {
        /// The `D` offset the plan was made for.
        planned: usize,
        /// The current merge's `D` offset.
        offset: usize,
    },
    /// A merged-buffer operation was called outside `merge() .. split()`.
    #[error("{0}: the cache is not merged (call merge() first)")]
    NotMerged(&'static str),
    /// A [`WindowGather`](crate::WindowGather) failed (its own error is the source).
    #[error("window gather: {0}")]
    Gather(#[source] GatherError),
}

/// The error of a [`WindowGather`](crate::WindowGather) implementation, shared (cheap to clone;
/// two are equal when they are the same error).
#[derive(Debug, Clone)]
pub struct GatherError(pub std::sync::Arc<dyn std::error::Error + Send + Sync>);

impl GatherError {
    /// Wraps `error`.
    pub fn new(error: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self(std::sync::Arc::new(error))
    }
}

impl PartialEq for GatherError {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl std::fmt::Display for GatherError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for GatherError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(self.0.as_ref())
    }
}
