//! The C heap's settings for training on a CPU: keep freed tensor memory for the next update.
//!
//! An update allocates and frees tensors of 0.1 to 60 MB through libtorch's CPU allocator, which
//! is glibc's `malloc`. glibc's defaults give the freed top of the heap back to the kernel once
//! more than 128 KiB (raised only with each freed mmapped chunk) is free, so each update's tensors
//! fault their pages in again: at the pixel test's and dmc-cpu v1's sizes (32x32, batch 128) and
//! at 64x64 with hidden 256 the kernel had about a quarter of an update's CPU time. With
//! allocations below 32 MiB kept on the heap and up to 512 MiB of free heap kept, updates took
//! 0.55-0.82x the time, with the same numbers (docs/benchmarks.md, "The C heap").

/// Allocations from this size on are mapped on their own (glibc's largest allowed value).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free memory at the top of the heap beyond this is given back to the kernel.
pub const TRIM_THRESHOLD: usize = 512 << 20;

/// The same thresholds as glibc tunables (`GLIBC_TUNABLES`), for a process that does not call
/// [`keep_freed_memory`] (the PyTorch side of `scripts/bench_update.py`).
pub fn glibc_tunables() -> String {
    format!(
        "glibc.malloc.mmap_threshold={MMAP_THRESHOLD}:glibc.malloc.trim_threshold={TRIM_THRESHOLD}"
    )
}

/// What [`keep_freed_memory`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeapTuning {
    /// Both thresholds were set.
    Set,
    /// The user set glibc's malloc tunables (`GLIBC_TUNABLES` with `glibc.malloc.`, or a
    /// `MALLOC_*_` variable); theirs are kept.
    UserSettings,
    /// Not glibc, or glibc refused a value: the platform's defaults are kept.
    Unsupported,
}

/// Sets glibc's mmap and trim thresholds to [`MMAP_THRESHOLD`] and [`TRIM_THRESHOLD`], once,
/// before the first update; a no-op where the user chose malloc settings or the C library is not
/// glibc. Process-wide, so binaries call it, the library never does.
pub fn keep_freed_memory() -> HeapTuning {
    let names = std::env::vars_os().filter_map(|(k, _)| k.into_string().ok());
    if user_chose_malloc(std::env::var("GLIBC_TUNABLES").ok().as_deref(), names) {
        return HeapTuning::UserSettings;
    }
    set_thresholds()
}

/// Whether the environment sets glibc's malloc parameters: a `glibc.malloc.` tunable, or one of
/// the `MALLOC_*_` variables (`MALLOC_TRIM_THRESHOLD_`, `MALLOC_TOP_PAD_`, ...).
fn user_chose_malloc(tunables: Option<&str>, mut names: impl Iterator<Item = String>) -> bool {
    tunables.is_some_and(|t| t.contains("glibc.malloc."))
        || names.any(|k| k.starts_with("MALLOC_") && k.ends_with('_'))
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set_thresholds() -> HeapTuning {
    // SAFETY: mallopt only changes the allocator's parameters; both values are within glibc's
    // documented ranges, and a refused value leaves the defaults (return 0).
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int) == 1
    };
    if ok {
        HeapTuning::Set
    } else {
        HeapTuning::Unsupported
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set_thresholds() -> HeapTuning {
    HeapTuning::Unsupported
}

#[cfg(test)]
mod tests {
    use super::user_chose_malloc;

    #[test]
    fn the_users_malloc_settings_are_kept() {
        let none = || std::iter::empty::<String>();
        assert!(!user_chose_malloc(None, none()));
        assert!(!user_chose_malloc(Some("glibc.rtld.nns=4"), none()));
        assert!(user_chose_malloc(
            Some("glibc.rtld.nns=4:glibc.malloc.trim_threshold=0"),
            none()
        ));
        assert!(user_chose_malloc(
            None,
            ["PATH".to_string(), "MALLOC_TOP_PAD_".to_string()].into_iter()
        ));
        assert!(!user_chose_malloc(
            None,
            ["MALLOC_CONF".to_string()].into_iter()
        ));
    }
}
