//! The window keeps the heap memory it has grown instead of handing it back every frame.
//!
//! glibc returns the top of the heap to the kernel whenever more than 128 KiB lie free there.
//! A frame of the fit screen allocates and frees several megabytes (meshes, vertex buffers,
//! the software renderer's copies), so every frame gave those pages back and faulted them in
//! again: under Xvfb with llvmpipe a perf profile put a third of the UI thread's time in page
//! faults and `brk`, and strace counted 2821 `brk` calls in 2 s (about 50 a frame). With a high trim
//! threshold the pages stay mapped and are reused.

/// Free memory at the top of the heap is returned to the kernel only beyond this.
pub const TRIM_THRESHOLD_BYTES: i32 = 256 << 20;
/// Extra room requested whenever the heap grows, so that it grows in few steps.
pub const TOP_PAD_BYTES: i32 = 16 << 20;

/// Applies the thresholds to the process's allocator (glibc on Linux); returns whether it took
/// them. Elsewhere it does nothing and returns false: the window only draws a little slower.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt takes two integers and only changes allocator tunables; setting the
        // trim threshold turns off glibc's dynamic adjustment of it, which is the point.
        unsafe {
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TOP_PAD, TOP_PAD_BYTES) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    #[test]
    fn glibc_takes_the_thresholds() {
        assert!(keep_freed_memory());
    }
}
