//! CPU-time clocks. On a machine shared with other jobs wall time says little about what a
//! piece of work costs; the CPU time of the calling thread (single-threaded kernels) or of the
//! whole process (parallel stages) does. Both read `clock_gettime`, which no std API exposes.

/// CPU seconds the calling thread has used; NaN where the clock is not available.
pub fn thread_cpu_seconds() -> f64 {
    #[cfg(unix)]
    {
        read(libc::CLOCK_THREAD_CPUTIME_ID)
    }
    #[cfg(not(unix))]
    {
        f64::NAN
    }
}

/// CPU seconds (user + system, all threads) this process has used; NaN where the clock is not
/// available.
pub fn process_cpu_seconds() -> f64 {
    #[cfg(unix)]
    {
        read(libc::CLOCK_PROCESS_CPUTIME_ID)
    }
    #[cfg(not(unix))]
    {
        f64::NAN
    }
}

#[cfg(unix)]
fn read(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a pointer to a value we own.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;

    #[test]
    fn clocks_advance_with_work_and_a_sleeping_thread_uses_none() {
        let (t0, p0) = (thread_cpu_seconds(), process_cpu_seconds());
        let mut x = 0u64;
        let start = std::time::Instant::now();
        while start.elapsed().as_millis() < 30 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let (t1, p1) = (thread_cpu_seconds(), process_cpu_seconds());
        assert!(t1 - t0 > 0.005, "thread clock moved {}", t1 - t0);
        assert!(p1 - p0 >= t1 - t0 - 1e-3);
        std::thread::sleep(std::time::Duration::from_millis(30));
        assert!(thread_cpu_seconds() - t1 < 0.01);
    }
}
