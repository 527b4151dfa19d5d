//! The `facefit` binary: the command-line shell and the HTTP service around
//! facefit-core. Only this crate touches files, the network, the database, JSON wire
//! types and the terminal.

mod allocator;
mod cli;
mod config;
mod dto;
mod fit;
mod http;
mod jobs;
mod sample;
mod serve;
mod storage;
mod webhook;

use std::process::ExitCode;

fn main() -> ExitCode {
    allocator::configure();
    cli::run()
}
