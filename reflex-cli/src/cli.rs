//! The command line (clap derive).

use clap::{Parser, Subcommand};

use crate::commands::{bench, convert, infer, inspect, parity, run, selftest};

/// Reflex: real-time streaming inference of flow-matching VLA policies (Pi0, Pi0.5, SmolVLA).
///
/// Start with `reflex run`: a tiny checkpoint shipped in the binary drives a 50 Hz control
/// loop for a few seconds and prints Standard vs Reflex latency, stall rate, reaction latency
/// and the exactness check.
#[derive(Debug, Parser)]
#[command(
    name = "reflex",
    version,
    propagate_version = true,
    after_help = crate::error::EXIT_CODES_HELP
)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// `reflex <command>`.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Convert a LeRobot or openpi PyTorch checkpoint into a Reflex checkpoint.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Convert(convert::ConvertArgs),
    /// Show a checkpoint's model kind, sizes, parameters, dtypes and memory for a window N.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Inspect(inspect::InspectArgs),
    /// Compute one action chunk from image, state and prompt files; print it as JSON.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Infer(infer::InferArgs),
    /// Run reference cases (LeRobot fixture format) and print per-output errors.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Parity(parity::ParityArgs),
    /// Run the 50 Hz streaming control loop and print the summary (the main demo).
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Run(run::RunArgs),
    /// Reproduce the paper's latency and responsiveness tables on the chosen device.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Bench(bench::BenchArgs),
    /// Check a device against the CPU f32 oracle on seeded random-weight models.
    #[command(after_help = crate::error::EXIT_CODES_HELP)]
    Selftest(selftest::SelftestArgs),
}
