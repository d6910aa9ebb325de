//! One module per command; [`dispatch`] runs the parsed one.

pub mod bench;
pub mod convert;
pub mod infer;
pub mod inspect;
pub mod parity;
pub mod run;
pub mod selftest;

use crate::cli::Command;
use crate::{Io, Result};

/// Runs `command`.
///
/// # Errors
/// The command's [`crate::CliError`].
pub fn dispatch(command: Command, io: &mut Io<'_>) -> Result<()> {
    match command {
        Command::Convert(a) => convert::run(&a, io),
        Command::Inspect(a) => inspect::run(&a, io),
        Command::Infer(a) => infer::run(&a, io),
        Command::Parity(a) => parity::run(&a, io),
        Command::Run(a) => run::run(&a, io),
        Command::Bench(a) => bench::run(&a, io),
        Command::Selftest(a) => selftest::run(&a, io),
    }
}
