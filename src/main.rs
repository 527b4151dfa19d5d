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
    disable_transparent_huge_pages();
    cli::run()
}

/// Turns transparent huge pages off for the process, before the work starts.
///
/// mimalloc advises its first 1 GiB arena `MADV_HUGEPAGE` on the first allocation,
/// before `main`, so every fault in it zeroes a whole 2 MiB page; and each purge of a
/// freed buffer splits such a page, so that the next buffer faults and zeroes another.
/// A fit's stages allocate and free buffers of tens of megabytes one after another.
/// Measured on the sample subject on this 2-core machine, `facefit fit` took 8.6-8.9 s
/// with huge pages (5 s of it in the kernel zeroing pages) and 3.6-4.6 s without them,
/// in alternated runs; its peak RSS went from 348 MB to 326 MB.
///
/// The flag applies at fault time to every mapping of the process, the arena already
/// advised included (`prctl(2)`, `PR_SET_THP_DISABLE`); mimalloc's own `allow_thp`
/// option is read once, at its initialisation, which comes before `main`. Failure (a
/// kernel without the flag) leaves the default, which is only slower.
fn disable_transparent_huge_pages() {
    // SAFETY: PR_SET_THP_DISABLE takes one integer argument and touches no memory of
    // the caller; the trailing arguments must be zero.
    #[cfg(target_os = "linux")]
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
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
/// stage allocates buffers of other sizes; with the delay both are resident together.
/// Measured on the sample subject (huge pages off, three alternated runs each): peak RSS
/// 299 MB at once against 338-352 MB with the delay, for 0.05-0.1 s more of a 1.1 s fit.
/// For the one-shot `facefit fit`, where the peak is what counts; the service keeps the
/// delay, which spares its request path from returning and refaulting pages.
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
    #[cfg(target_os = "linux")]
    fn transparent_huge_pages_can_be_turned_off() {
        super::disable_transparent_huge_pages();
        // SAFETY: PR_GET_THP_DISABLE takes no argument; the trailing ones must be zero.
        let flag = unsafe { libc::prctl(libc::PR_GET_THP_DISABLE, 0, 0, 0, 0) };
        assert_eq!(flag, 1);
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
