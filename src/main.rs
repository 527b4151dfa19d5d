//! The `facefit` binary: the command-line shell around facefit-core (and, later, the
//! HTTP service). Only this crate touches files, JSON wire types and the terminal.

mod cli;
mod dto;
mod fit;
mod sample;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::run()
}
