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
///
/// Its default 10 ms `purge_delay` stays, for `facefit fit` as for the service: freed
/// buffers are reused by the next stage instead of being returned and faulted in again.
/// Returning them at once (`purge_delay` 0) lowered the sample fit's peak RSS only from
/// 285 to 266 MB (the target is 400 MB) and made the whole job 12% slower (the job
/// benchmark 569 against 649 ms), measured in alternated runs.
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

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(target_os = "linux")]
    fn transparent_huge_pages_can_be_turned_off() {
        super::disable_transparent_huge_pages();
        // SAFETY: PR_GET_THP_DISABLE takes no argument; the trailing ones must be zero.
        let flag = unsafe { libc::prctl(libc::PR_GET_THP_DISABLE, 0, 0, 0, 0) };
        assert_eq!(flag, 1);
    }
}
