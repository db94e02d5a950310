//! Background threads run at a lower scheduling priority than the UI thread.
//!
//! On a machine without a GPU the window is rasterised on the CPU, and a fit that keeps a core
//! busy competes with the renderer's threads for it. A fit that yields to them finishes a little
//! later; a renderer that yields to the fit drops frames. So compute threads (evaluation,
//! maps, health, reports) lower their own priority; the acquisition reader does not, because it
//! must keep up with the serial link, and neither does the fit, which the operator waits for:
//! niced, it lost its core to the renderer's own threads and to every other program (see
//! [`crate::tasks::Priority`]); the window keeps its frame rate by its pace instead.

/// How much nicer than the UI a background thread is (Linux nice steps: at 10 the scheduler
/// gives a contended core to a normal thread about nine times in ten).
pub const BACKGROUND_NICE_STEPS: i32 = 10;

/// Lowers the calling thread's priority by [`BACKGROUND_NICE_STEPS`]. Best effort: on failure,
/// or off Linux, the thread keeps its priority, which is only slower, never wrong.
pub fn lower_this_thread() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and get/setpriority take no pointers; on Linux the nice value is a
        // per-thread attribute, so PRIO_PROCESS with a thread id affects this thread only.
        unsafe {
            let tid = libc::gettid() as libc::id_t;
            *libc::__errno_location() = 0;
            let current = libc::getpriority(libc::PRIO_PROCESS, tid);
            if *libc::__errno_location() == 0 {
                let target = (current + BACKGROUND_NICE_STEPS).min(19);
                let _ = libc::setpriority(libc::PRIO_PROCESS, tid, target);
            }
        }
    }
}

/// The calling thread's nice value (Linux), for tests and diagnostics.
#[cfg(target_os = "linux")]
pub fn this_thread_nice() -> Option<i32> {
    // SAFETY: as in `lower_this_thread`.
    unsafe {
        let tid = libc::gettid() as libc::id_t;
        *libc::__errno_location() = 0;
        let nice = libc::getpriority(libc::PRIO_PROCESS, tid);
        (*libc::__errno_location() == 0).then_some(nice)
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn lowering_affects_only_the_calling_thread() {
        let before = this_thread_nice().unwrap();
        let lowered = std::thread::Builder::new()
            .name("priority-test".into())
            .spawn(|| {
                let start = this_thread_nice().unwrap();
                lower_this_thread();
                (start, this_thread_nice().unwrap())
            })
            .unwrap()
            .join()
            .unwrap();
        assert_eq!(lowered.1, (lowered.0 + BACKGROUND_NICE_STEPS).min(19));
        assert!(lowered.1 > lowered.0 || lowered.0 == 19);
        // The spawning thread is untouched.
        assert_eq!(this_thread_nice().unwrap(), before);
    }
}
