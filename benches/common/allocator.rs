//! The allocator settings `facefit` runs with (src/main.rs), shared by the benchmarks so
//! that they time the code as the binary runs it.

/// mimalloc, as in `facefit`.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// As `facefit` does first thing (src/main.rs, `disable_transparent_huge_pages`).
pub fn disable_transparent_huge_pages() {
    // SAFETY: PR_SET_THP_DISABLE takes one integer argument; the others must be zero.
    #[cfg(target_os = "linux")]
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}
