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

unsafe extern "C" {
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}

/// As `facefit fit` sets it (src/main.rs, `purge_freed_memory_at_once`): mimalloc's
/// `purge_delay` (option 15) to 0, freed memory returned at once. The core benchmarks
/// keep the delay, as the service does.
#[allow(dead_code)]
pub fn purge_freed_memory_at_once() {
    // SAFETY: mi_option_set only stores the value mimalloc reads on its next purge.
    unsafe { mi_option_set(15, 0) }
}
