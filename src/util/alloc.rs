//! The allocator's thresholds for a process that handles whole images.
//!
//! glibc serves an allocation above its mmap threshold with a mapping of its own, unmapped
//! when freed, and returns the free top of a heap to the system beyond its trim threshold;
//! the next allocation of that size then faults in and zeroes fresh pages. The mmap
//! threshold adapts upwards to the blocks freed, but only to 32 MB, while a level of SIFT's
//! scale space (the image doubled, in floats) is already 37 MB for a 2.3 MP image, and a run
//! allocates such buffers again for every image. Both raised, the buffers are reused from one
//! image to the next (and one stage to the next): on kuka_1 (30 images of 1928 x 1208) the
//! system time of a whole run fell from 4.3 to 0.7 s and its wall time to 0.82x, on
//! CS_synthetic_1 (1920 x 1080) to 0.97x and on tabb1 (640 x 480) to 0.96x, with the peak
//! memory within 30 MB of the build before in the median (kuka_1's largest of 5 runs 1311 MB
//! against 1178; README, "Benchmarks"). Setting the trim threshold alone would be worse: it
//! also turns off the mmap threshold's adaptation.
//! The memory a stage frees is kept for the next: returned between stages (malloc_trim), the
//! peak was the same but kuka_1 kept only 0.88x of the time and the others none of theirs.

/// Allocations up to this many bytes come from the heap (and are reused once freed).
pub const MMAP_THRESHOLD_BYTES: i32 = 512 << 20;
/// Free memory up to this many bytes at a heap's top is kept for the next allocations.
pub const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;

/// Sets the thresholds (module docs); returns whether the allocator took both (it does
/// under glibc; elsewhere nothing is set and the answer is false).
pub fn keep_large_buffers() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets the allocator's parameters (under its lock); they apply
        // to the allocations after it. `armcal` calls it first thing.
        let mmap = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) };
        let trim = unsafe { libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) };
        mmap == 1 && trim == 1
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// glibc takes both thresholds (a threshold it refused would leave the dynamic one,
    /// capped at 32 MB, and with the trim threshold set, no dynamic one at all).
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_both_thresholds() {
        assert!(keep_large_buffers());
    }
}
