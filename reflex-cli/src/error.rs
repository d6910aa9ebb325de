//! The crate's one error type, its exit codes and how it is shown to people.

use std::path::PathBuf;

use reflex_models::ModelError;
use reflex_sched::SchedError;

/// Process exit codes of `reflex` (also listed in `reflex --help` and the README).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// 0: success.
    Ok,
    /// 1: the command ran but its check failed or a runtime step failed (parity over
    /// tolerance, Reflex ≠ Standard, a scheduler or I/O failure while running).
    Failure,
    /// 2: usage or bad input (unknown flag, unreadable image, malformed state, output exists).
    Usage,
    /// 3: a checkpoint problem (missing, corrupt, truncated, mismatched or non-finite tensors).
    Checkpoint,
}

impl Exit {
    /// The numeric code.
    pub fn code(self) -> u8 {
        match self {
            Exit::Ok => 0,
            Exit::Failure => 1,
            Exit::Usage => 2,
            Exit::Checkpoint => 3,
        }
    }
}

/// The exit-code table as shown in `--help`.
pub const EXIT_CODES_HELP: &str = "Exit codes:
  0  success
  1  runtime failure: a check failed (parity over tolerance, Reflex vs Standard not bitwise
     equal) or a step failed while running
  2  usage or bad input: unknown flag, unreadable image or state, existing output without --force,
     a device this build does not support
  3  checkpoint problem: missing files, corrupt or truncated safetensors, missing, unexpected,
     misshaped or non-finite tensors";

/// Everything that can go wrong in a `reflex` command.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A file or directory could not be read or written.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done ("cannot read", "cannot write", …).
        action: &'static str,
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A user-supplied input is unusable.
    #[error("{what}: {reason}")]
    BadInput {
        /// Which input (a flag or a file).
        what: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The output path exists and `--force` was not given.
    #[error("{0} already exists (pass --force to replace it)")]
    OutputExists(PathBuf),
    /// The requested device is not compiled into this build.
    #[error("built without CUDA support; rebuild with --features cuda")]
    NoCuda,
    /// A checkpoint directory is not usable.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The directory or file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A checkpoint failed validation; every problem is listed.
    #[error("checkpoint {path} is invalid ({}):\n{}", count(.problems), bullet(.problems))]
    Invalid {
        /// The source checkpoint.
        path: PathBuf,
        /// One line per problem.
        problems: Vec<String>,
    },
    /// An error from the model library while loading a checkpoint.
    #[error("cannot load checkpoint {path}: {source}")]
    Load {
        /// The checkpoint.
        path: PathBuf,
        /// The model library's error.
        source: ModelError,
    },
    /// An error from the model library while running it (inputs, shapes).
    #[error("{0}")]
    Model(ModelError),
    /// The streaming policy failed.
    #[error("streaming policy: {0}")]
    Stream(#[from] reflex_models::streaming::StreamError),
    /// The scheduler failed.
    #[error("scheduler: {0}")]
    Sched(#[from] SchedError),
    /// A tokenizer could not be loaded or failed to encode.
    #[error("tokenizer {path}: {source}")]
    Tokenizer {
        /// The tokenizer.json.
        path: PathBuf,
        /// The tokenizers crate's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// An image could not be decoded.
    #[error("image {path}: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// A plot could not be drawn.
    #[error("plot {path}: {reason}")]
    Plot {
        /// The output file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A tensor could not be read back from the device.
    #[error("cannot read a tensor back from the device: {0}")]
    Readback(String),
    /// The profiler range could not be opened (`bench --profile-chunk`).
    #[error("profiler range: {0}")]
    Profiler(reflex_kernels::KernelError),
    /// A check the command exists to make failed (parity, exactness).
    #[error("{0}")]
    CheckFailed(String),
}

fn count(items: &[String]) -> String {
    match items.len() {
        1 => "1 problem".into(),
        n => format!("{n} problems"),
    }
}

fn bullet(items: &[String]) -> String {
    items
        .iter()
        .map(|p| format!("  - {p}"))
        .collect::<Vec<_>>()
        .join("\n")
}

impl CliError {
    /// The exit code this error ends the process with.
    pub fn exit(&self) -> Exit {
        match self {
            CliError::BadInput { .. }
            | CliError::OutputExists(_)
            | CliError::NoCuda
            | CliError::Tokenizer { .. }
            | CliError::Image { .. } => Exit::Usage,
            CliError::Checkpoint { .. } | CliError::Invalid { .. } | CliError::Load { .. } => {
                Exit::Checkpoint
            }
            CliError::Model(e) => model_exit(e),
            CliError::Stream(reflex_models::streaming::StreamError::Model(e)) => model_exit(e),
            CliError::Io { .. }
            | CliError::Stream(_)
            | CliError::Sched(_)
            | CliError::Plot { .. }
            | CliError::Readback(_)
            | CliError::Profiler(_)
            | CliError::CheckFailed(_) => Exit::Failure,
        }
    }

    /// A bad-input error.
    pub fn bad(what: impl Into<String>, reason: impl Into<String>) -> Self {
        CliError::BadInput {
            what: what.into(),
            reason: reason.into(),
        }
    }

    /// An I/O error on `path`.
    pub fn io(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CliError::Io {
            action,
            path: path.into(),
            source,
        }
    }
}

/// The exit code of a model error met while running (inputs are the user's, tensors the
/// checkpoint's).
fn model_exit(e: &ModelError) -> Exit {
    match e {
        ModelError::Shape { .. }
        | ModelError::NonFinite(_)
        | ModelError::TokenOutOfRange { .. }
        | ModelError::State(_) => Exit::Usage,
        ModelError::Mismatch(_)
        | ModelError::Safetensors { .. }
        | ModelError::AmbiguousArch { .. } => Exit::Checkpoint,
        _ => Exit::Failure,
    }
}

/// Turns a loading error into the problem list of [`CliError::Invalid`] when it is a tensor
/// mismatch, keeps it a [`CliError::Load`] otherwise.
pub fn load_error(path: &std::path::Path, e: ModelError) -> CliError {
    match e {
        ModelError::Mismatch(report) => {
            let mut problems = Vec::new();
            problems.extend(report.missing.iter().map(|k| format!("missing tensor {k}")));
            problems.extend(
                report
                    .unexpected
                    .iter()
                    .map(|k| format!("unexpected tensor {k}")),
            );
            problems.extend(report.misshaped.iter().map(|m| format!("wrong shape: {m}")));
            problems.extend(
                report
                    .non_finite
                    .iter()
                    .map(|k| format!("NaN or Inf in {k}")),
            );
            problems.extend(
                report
                    .unsupported_dtype
                    .iter()
                    .map(|(k, d)| format!("unsupported dtype {d} in {k}")),
            );
            CliError::Invalid {
                path: path.to_path_buf(),
                problems,
            }
        }
        source => CliError::Load {
            path: path.to_path_buf(),
            source,
        },
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, CliError>;
