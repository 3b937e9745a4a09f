//! The process allocator's one setting: mimalloc keeps the memory it frees.
//!
//! candle allocates a fresh buffer for every op's output, and a paper-preset
//! learner update frees and allocates tens of megabytes of them. mimalloc
//! returns freed pages to the kernel ("purges" them, `mi_option_purge_delay`)
//! and the next update faults them in again, zero-filled by the kernel:
//! `clear_page_erms` was 16% of an update in `perf`, and the page faults of
//! `bench-update` grew by ~50 per update (6,487 over 120 updates against 560
//! with purging off, which stays flat). With purging off the process keeps
//! the pages of its peak (the learner's working set, ~100 MB; a serving-only
//! server far less) for reuse.

/// mimalloc's `mi_option_purge_delay` (its position in `mi_option_e`,
/// mimalloc.h, the same in v2 and v3): milliseconds before freed memory is
/// returned to the kernel; -1 never. libmimalloc-sys names no constant for it.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never return freed memory to the kernel; call first thing in `main`.
pub fn keep_freed_memory() {
    // SAFETY: setting an option is a plain store into mimalloc's option
    // table; it takes effect at the next purge decision.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// The purge delay in force (ms; -1: never).
pub fn purge_delay_ms() -> i64 {
    // SAFETY: reading an option.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The option's index is mimalloc's purge delay: its default is v3's
    /// 1000 ms (`options.c`) unless the environment set it, and it reads
    /// back as set.
    #[test]
    fn the_option_set_is_mimallocs_purge_delay() {
        match std::env::var("MIMALLOC_PURGE_DELAY") {
            Ok(v) => assert_eq!(purge_delay_ms().to_string(), v),
            Err(_) => assert_eq!(purge_delay_ms(), 1000),
        }
        keep_freed_memory();
        assert_eq!(purge_delay_ms(), -1);
    }
}
