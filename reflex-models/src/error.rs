//! The crate's one error type.

use std::path::PathBuf;

/// A tensor whose shape in the file is not the one the architecture needs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Misshaped {
    /// Canonical key (see [`crate::loader::keys`]).
    pub key: String,
    /// Shape the model expects, torch layout.
    pub expected: Vec<usize>,
    /// Shape found in the file.
    pub found: Vec<usize>,
}

impl std::fmt::Display for Misshaped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (expected {:?}, found {:?})",
            self.key, self.expected, self.found
        )
    }
}

/// Every problem found while matching a checkpoint against a model, collected in one pass so
/// that a user sees the whole list at once (never a silent partial load).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MismatchReport {
    /// Tensors the model needs that the file lacks (canonical keys).
    pub missing: Vec<String>,
    /// Tensors in the file that no part of the model took (file keys).
    pub unexpected: Vec<String>,
    /// Tensors present with the wrong shape.
    pub misshaped: Vec<Misshaped>,
    /// Tensors holding NaN or ±Inf (after conversion to the compute dtype).
    pub non_finite: Vec<String>,
    /// Tensors stored in a dtype the loader cannot convert (key, dtype).
    pub unsupported_dtype: Vec<(String, String)>,
}

impl MismatchReport {
    /// True when nothing went wrong.
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.misshaped.is_empty()
            && self.non_finite.is_empty()
            && self.unsupported_dtype.is_empty()
    }
}

impl std::fmt::Display for MismatchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut first = true;
        let mut section = |f: &mut std::fmt::Formatter<'_>, name: &str, items: Vec<String>| {
            if items.is_empty() {
                return Ok(());
            }
            if !first {
                write!(f, "; ")?;
            }
            first = false;
            write!(f, "{} {name}: {}", items.len(), items.join(", "))
        };
        section(f, "missing", self.missing.clone())?;
        section(f, "unexpected", self.unexpected.clone())?;
        section(
            f,
            "misshaped",
            self.misshaped.iter().map(ToString::to_string).collect(),
        )?;
        section(f, "non-finite", self.non_finite.clone())?;
        section(
            f,
            "unsupported dtype",
            self.unsupported_dtype
                .iter()
                .map(|(k, d)| format!("{k} ({d})"))
                .collect(),
        )
    }
}

/// Errors of `reflex-models`: loading, configuration, inputs and parity.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A JSON file (config, case) could not be parsed.
    #[error("cannot parse {path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser error.
        source: serde_json::Error,
    },
    /// A safetensors file is truncated or corrupt (bad header, bad offsets, wrong length).
    #[error("corrupt safetensors file {path}: {reason}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The checkpoint does not match the model; every problem is listed.
    #[error("checkpoint does not match the model: {0}")]
    Mismatch(Box<MismatchReport>),
    /// The architecture cannot be determined from the config and the tensors.
    #[error("cannot determine {what}: {hint}")]
    AmbiguousArch {
        /// The dimension in question.
        what: String,
        /// How to resolve it.
        hint: String,
    },
    /// A configuration value is invalid or unsupported.
    #[error("invalid config: {0}")]
    Config(String),
    /// An input tensor or slice has the wrong shape or length.
    #[error("{what}: expected {expected}, got {got}")]
    Shape {
        /// Which input.
        what: String,
        /// Expected shape/length.
        expected: String,
        /// Actual shape/length.
        got: String,
    },
    /// An input holds NaN or ±Inf.
    #[error("{0} holds NaN or Inf")]
    NonFinite(String),
    /// A token id is outside the vocabulary.
    #[error("token id {id} at index {index} is outside the vocabulary of {vocab}")]
    TokenOutOfRange {
        /// The offending id.
        id: u32,
        /// Where it is.
        index: usize,
        /// Vocabulary size.
        vocab: usize,
    },
    /// The model needs a state vector and none was given (Pi0), or got one it does not take
    /// (Pi0.5 puts the discretised state into its prompt instead).
    #[error("{0}")]
    State(String),
    /// A position exceeds the RoPE table.
    #[error("position {position} exceeds the maximum of {max}")]
    PositionOutOfRange {
        /// The position.
        position: usize,
        /// Largest supported position + 1.
        max: usize,
    },
    /// A norm rejected its input.
    #[error("norm: {0}")]
    Norm(#[from] reflex_norm::NormError),
    /// A fused kernel (or its reference) rejected its inputs.
    #[error("kernel: {0}")]
    Kernel(#[from] reflex_kernels::KernelError),
    /// The streaming cache rejected an operation (raised inside a denoising step that attends
    /// over the cache's merged buffer).
    #[error("cache: {0}")]
    Cache(#[from] reflex_cache::CacheError),
    /// A parity case is malformed or asks for something this crate cannot run.
    #[error("parity case {case}: {reason}")]
    Case {
        /// The case directory.
        case: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;
