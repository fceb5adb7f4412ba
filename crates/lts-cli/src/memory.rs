//! How the process's allocator keeps freed memory, and its peak.
//!
//! Candle's CPU backend allocates a fresh buffer for every tensor of every step, many of them
//! several MiB. glibc serves such blocks with `mmap` (and gives them back with `munmap`) or
//! trims the top of its heap as soon as they are freed, so every training step faults in and
//! zeroes the same memory again: `lts bench model` measured the `small` network's backward
//! pass at twice the time it takes once freed blocks are kept for the next step. Commands that
//! run the network therefore ask glibc to serve blocks up to 32 MiB (its largest allowed
//! threshold) from the heap and to keep up to 1 GiB of freed memory at its top.

/// Keeps freed blocks for reuse instead of returning them to the kernel (glibc only; elsewhere
/// the platform allocator is left as it is). Logs and carries on if glibc refuses.
pub fn keep_freed_blocks() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD: libc::c_int = 32 << 20;
        const TRIM_THRESHOLD: libc::c_int = 1 << 30;
        // SAFETY: `mallopt` only sets two of the allocator's integer parameters under its own
        // lock; it takes no pointers and is safe to call at any time from any thread.
        #[allow(unsafe_code)]
        let ok = unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        };
        if !ok {
            tracing::debug!("glibc refused the allocator thresholds; left as they were");
        }
    }
}

/// The process's peak resident memory so far (`VmHWM`), KiB; Linux only.
pub fn peak_resident_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}
