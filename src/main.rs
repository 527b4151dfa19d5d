//! The `facefit` binary: the command-line shell and the HTTP service around
//! facefit-core. Only this crate touches files, the network, the database, JSON wire
//! types and the terminal.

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

/// mimalloc keeps and reuses the large buffers a fit allocates (textures, rasters),
/// where the system allocator maps and unmaps them per use: measured on the sample
/// subject, it removes most of the page-fault system time of a fit.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    cli::run()
}
