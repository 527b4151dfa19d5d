//! The allocator `facefit` runs with and its settings, made first thing in `main`; the
//! benchmarks include this file, so that they time the code as the binary runs it.

/// mimalloc keeps and reuses the large buffers a fit allocates (textures, rasters),
/// where the system allocator maps and unmaps them per use: measured on the sample
/// subject, it removes most of the page-fault system time of a fit.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The settings, before any other thread starts: transparent huge pages off
/// ([`disable_transparent_huge_pages`]) and freed memory kept for reuse for a second
/// ([`keep_freed_memory`]).
pub fn configure() {
    disable_transparent_huge_pages();
    keep_freed_memory();
}

/// mimalloc's `purge_delay` option (`mi_option_purge_delay` in mimalloc.h of the v2
/// series; libmimalloc-sys names no constant for it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// How long freed memory stays with the process before it goes back to the system,
/// milliseconds (`purge_delay`; mimalloc's v3 series has it as its default).
const PURGE_DELAY_MS: std::ffi::c_long = 1000;

/// Keeps freed memory for [`PURGE_DELAY_MS`] before returning it to the system, where
/// mimalloc v2 returns it after 10 ms; the `MIMALLOC_PURGE_DELAY` environment variable
/// still overrides it.
///
/// A fit allocates and frees buffers of tens of megabytes from stage to stage and from
/// fit to fit; returned after 10 ms, each is faulted in and zeroed again by the kernel
/// at its next use. Measured on this 2-core machine with `/usr/bin/time -v`: the
/// fusion benchmark (one fusion after another, as the service runs fits) took about
/// 30 000 page faults per fusion with 10 ms and about 2 700 with 1 s, and its system
/// time fell from 1.10 s to 0.26 s per run; the sample fit (`facefit fit`, one fit in
/// a fresh process, three alternated runs each) went from 95 000–99 500 to
/// 58 500–61 600 page faults, from 0.39–0.42 s to 0.23–0.27 s of system time and from
/// 1.48–1.49 s to 1.27–1.39 s of wall time, and its peak RSS from 218–236 MB to
/// 256–268 MB (the target is 400 MB).
fn keep_freed_memory() {
    // SAFETY: mi_option_set_default only stores the value (unless the environment set
    // it); it is not thread-safe, and no other thread exists yet.
    unsafe { libmimalloc_sys::mi_option_set_default(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS) };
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
    fn freed_memory_is_kept_for_a_second() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return; // the environment's value stands
        }
        // SAFETY: reads one option's value.
        let get = || unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) };
        // The option's index holds purge_delay's default, 10 ms (its neighbours' are 1
        // and 0), until it is set. No other test sets it.
        assert_eq!(get(), 10);
        super::keep_freed_memory();
        assert_eq!(get(), super::PURGE_DELAY_MS);
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn transparent_huge_pages_can_be_turned_off() {
        super::disable_transparent_huge_pages();
        // SAFETY: PR_GET_THP_DISABLE takes no argument; the trailing ones must be zero.
        let flag = unsafe { libc::prctl(libc::PR_GET_THP_DISABLE, 0, 0, 0, 0) };
        assert_eq!(flag, 1);
    }
}
