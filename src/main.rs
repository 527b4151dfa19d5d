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

/// mimalloc's option `purge_delay` (its position in the `mi_option_e` enum of the v2
/// series' mimalloc.h; the Rust binding names no constant for it). The test below
/// checks the position by the option's documented default.
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;

unsafe extern "C" {
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}

/// Has the allocator return freed memory to the system at once instead of 10 ms later
/// (100 ms for whole arenas). A fit frees each stage's buffers just before the next
/// stage allocates buffers of other sizes; with the delay both are resident together,
/// which raised the sample fit's peak RSS from 348 MB to 377-405 MB. For the one-shot
/// `facefit fit`, where the peak is what counts; the service keeps the delay, which
/// spares its request path from returning and refaulting pages.
pub fn purge_freed_memory_at_once() {
    // SAFETY: mi_option_set only stores the value mimalloc reads on its next purge.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, 0) }
}

#[cfg(test)]
mod tests {
    unsafe extern "C" {
        fn mi_option_get(option: std::ffi::c_int) -> std::ffi::c_long;
    }

    #[test]
    fn option_15_is_mimallocs_purge_delay() {
        // The documented defaults of purge_delay (10 ms) and of its neighbours in the
        // enum, eager_commit_delay (1) and use_numa_nodes (0).
        // SAFETY: reading an option has no preconditions.
        let get = |option| unsafe { mi_option_get(option) };
        let at = super::MI_OPTION_PURGE_DELAY;
        assert_eq!([get(at - 1), get(at), get(at + 1)], [1, 10, 0]);
    }
}
