//! # reflex-cli
//!
//! The `reflex` command as a library: [`run`] parses arguments, runs one command and returns
//! its [`ExitCode`]; the binary (`src/main.rs`) only calls it with the process's arguments and
//! streams. Tests call [`run`] in-process with their own buffers.
//!
//! | command | module | does |
//! |---|---|---|
//! | `reflex convert <src> -o <dst>` | [`commands::convert`] | LeRobot / openpi checkpoint → Reflex checkpoint (canonical keys, f32/bf16, config, checksums), validated, atomic |
//! | `reflex inspect <ckpt>` | [`commands::inspect`] | model kind, sizes, parameters, dtypes, memory for a window N |
//! | `reflex infer <ckpt>` | [`commands::infer`] | one action chunk from image / state / prompt files, as JSON |
//! | `reflex parity <case-dir>` | [`commands::parity`] | a reference case's per-output max abs / rel error |
//! | `reflex run` | [`commands::run`] | the 50 Hz streaming control loop on a shipped tiny checkpoint, with a summary |
//! | `reflex bench` | [`commands::bench`] | the paper's latency / responsiveness tables, markdown + JSON + SVG |
//! | `reflex selftest` | [`commands::selftest`] | a device against the CPU f32 oracle on seeded random-weight models |
//!
//! Exit codes ([`Exit`]): 0 success, 1 runtime failure (a check failed), 2 usage or bad input,
//! 3 checkpoint problem. Errors are [`CliError`] values rendered as one `error: …` paragraph
//! on stderr.

pub mod checkpoint;
pub mod cli;
pub mod commands;
pub mod device;
pub mod error;
pub mod inputs;
pub mod kernel_args;
pub mod plot;
pub mod progress;
pub mod sched;
pub mod stream;
pub mod summary;
pub mod tensors;
pub mod writer;

use std::ffi::OsString;
use std::io::Write;
use std::process::ExitCode;

use clap::Parser;

pub use cli::{Cli, Command};
pub use error::{CliError, EXIT_CODES_HELP, Exit, Result};

/// Where a command writes: data on `out`, progress and diagnostics on `err`.
pub struct Io<'a> {
    /// Standard output: the command's result (tables, JSON).
    pub out: &'a mut dyn Write,
    /// Standard error: progress, notes, errors.
    pub err: &'a mut dyn Write,
    /// `err` is a terminal: draw progress bars instead of plain progress lines.
    pub interactive: bool,
}

impl Io<'_> {
    /// Writes a line to `err` (diagnostics never fail a command).
    pub fn note(&mut self, line: impl AsRef<str>) {
        let _ = writeln!(self.err, "{}", line.as_ref());
    }
}

/// Writes `s` to `out`, mapping a closed pipe to an I/O error.
pub(crate) fn emit(out: &mut dyn Write, s: &str) -> Result<()> {
    out.write_all(s.as_bytes())
        .and_then(|_| out.flush())
        .map_err(|e| CliError::io("cannot write", "standard output", e))
}

/// `value` as pretty JSON with a final newline.
pub(crate) fn to_json(value: &impl serde::Serialize) -> Result<String> {
    serde_json::to_string_pretty(value)
        .map(|text| text + "\n")
        .map_err(|e| CliError::bad("JSON output", e.to_string()))
}

/// Runs `reflex` with `args` (the first item is the program name) on non-interactive
/// streams and returns the exit code.
pub fn run(
    args: impl IntoIterator<Item = OsString>,
    out: &mut dyn Write,
    err: &mut dyn Write,
) -> ExitCode {
    ExitCode::from(
        run_with(
            args,
            &mut Io {
                out,
                err,
                interactive: false,
            },
        )
        .code(),
    )
}

/// [`run`] with explicit [`Io`] (the binary passes `interactive` when stderr is a terminal),
/// returning the [`Exit`] value.
pub fn run_with(args: impl IntoIterator<Item = OsString>, io: &mut Io<'_>) -> Exit {
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            // Help and version go to stdout and succeed; usage errors go to stderr (exit 2).
            let text = e.render().to_string();
            return if e.use_stderr() {
                let _ = write!(io.err, "{text}");
                Exit::Usage
            } else {
                let _ = write!(io.out, "{text}");
                Exit::Ok
            };
        }
    };
    match commands::dispatch(cli.command, io) {
        Ok(()) => Exit::Ok,
        Err(e) => {
            let _ = writeln!(io.err, "error: {e}");
            e.exit()
        }
    }
}
