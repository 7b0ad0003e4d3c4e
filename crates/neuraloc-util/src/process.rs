//! What a process cost: its resident memory now and at its peak, and for a child its wall
//! time, CPU time and peak memory together. Benchmarks that compare the memory of runs of different sizes run
//! each as a child process, since a process's peak only grows and its allocator keeps what an
//! earlier run freed. std reports a child's exit status but not its resource use; `wait4`
//! (and `getrusage` for the process itself) do, so they are read here. Also what the
//! allocator does with freed memory: large blocks handed back at once for processes with
//! bounded caches ([`return_large_frees_promptly`]), and what a phase freed handed back before
//! the next ([`release_freed_memory`]).

use std::io;
use std::process::{Child, ExitStatus};
use std::time::Instant;

/// A finished child process and what it used.
#[derive(Debug, Clone, Copy)]
pub struct ChildUsage {
    pub status: ExitStatus,
    /// From the call to [`wait_measured`] to the child's exit.
    pub wall_seconds: f64,
    /// User + system CPU seconds of the child (its own children not included).
    pub cpu_seconds: f64,
    /// The child's peak resident set, in bytes (0 where the platform does not say).
    pub peak_rss_bytes: u64,
}

/// Waits for `child` and reads its resource use. Call it right after spawning: the wall time
/// runs from the call.
pub fn wait_measured(child: Child) -> io::Result<ChildUsage> {
    let start = Instant::now();
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        let pid = child.id() as libc::pid_t;
        let mut status: libc::c_int = 0;
        // SAFETY: rusage is plain data that wait4 fills; status is a valid out-pointer.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        loop {
            // SAFETY: pid is our own unreaped child (std has not waited for it: we own it).
            let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
            if r == pid {
                break;
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        }
        // std's Child would otherwise try to reap the pid again (harmlessly failing) on drop.
        drop(child);
        Ok(ChildUsage {
            status: ExitStatus::from_raw(status),
            wall_seconds: start.elapsed().as_secs_f64(),
            cpu_seconds: seconds(usage.ru_utime) + seconds(usage.ru_stime),
            peak_rss_bytes: max_rss_bytes(usage.ru_maxrss),
        })
    }
    #[cfg(not(unix))]
    {
        let mut child = child;
        let status = child.wait()?;
        Ok(ChildUsage {
            status,
            wall_seconds: start.elapsed().as_secs_f64(),
            cpu_seconds: f64::NAN,
            peak_rss_bytes: 0,
        })
    }
}

/// This process's peak resident set so far, in bytes (0 where the platform does not say).
pub fn peak_rss_bytes() -> u64 {
    #[cfg(unix)]
    {
        // SAFETY: rusage is plain data that getrusage fills.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: a valid out-pointer.
        if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
            return 0;
        }
        max_rss_bytes(usage.ru_maxrss)
    }
    #[cfg(not(unix))]
    {
        0
    }
}

/// Makes the allocator give large freed blocks back to the system at once, for processes that
/// hold a bounded cache of large objects (a localizer's submaps and rendered candidates, a few
/// MiB each, dropped and reloaded as queries move). glibc serves blocks of 128 KiB and more
/// with their own mappings, but raises that threshold, up to 32 MiB, whenever such a block is
/// freed; from then on the cache's blocks come from the heap, and what the cache evicts stays
/// resident there, fragmented (measured: a 12-room map at a 64 MiB submap budget, 500 MiB
/// resident instead of 400). Fixing the threshold at 1 MiB keeps every block that large in a
/// mapping of its own. A no-op elsewhere than on glibc.
pub fn return_large_frees_promptly() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes the allocator's parameters; M_MMAP_THRESHOLD takes a
        // byte count. Called before other threads allocate much, as glibc recommends.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
        }
    }
}

/// Gives the system back the memory the allocator holds freed, for a process that moves from
/// one phase to the next (mapping: the feature pass, training, the keyframe corrections). glibc
/// keeps what is freed inside its heaps for reuse, one heap per thread that allocated, and a
/// phase whose work runs on other threads than the last one's finds none of it; the process's
/// resident memory then adds up the phases instead of following the largest (measured: a
/// submap's corrections raised it by 50 MiB while the heap was smaller than in training).
/// `malloc_trim` releases the free pages of every heap. A no-op elsewhere than on glibc.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim only returns free pages to the system; 0 keeps no padding.
        unsafe {
            libc::malloc_trim(0);
        }
    }
}

/// This process's resident set now, in bytes (Linux: `/proc/self/statm`; 0 elsewhere).
pub fn resident_bytes() -> u64 {
    let Ok(text) = std::fs::read_to_string("/proc/self/statm") else {
        return 0;
    };
    let pages: u64 = text
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    #[cfg(unix)]
    {
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        pages * page.max(0) as u64
    }
    #[cfg(not(unix))]
    {
        let _ = pages;
        0
    }
}

#[cfg(unix)]
fn seconds(t: libc::timeval) -> f64 {
    t.tv_sec as f64 + t.tv_usec as f64 * 1e-6
}

/// `ru_maxrss` is in kibibytes on Linux and in bytes on macOS.
#[cfg(unix)]
fn max_rss_bytes(v: libc::c_long) -> u64 {
    let v = v.max(0) as u64;
    if cfg!(target_os = "macos") {
        v
    } else {
        v * 1024
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::process::Command;

    #[test]
    fn a_child_that_holds_memory_reports_it_and_its_exit_status() {
        // A shell that fills 64 MiB: the peak must show at least that, the status its code.
        let child = Command::new("sh")
            .args([
                "-c",
                "x=$(head -c 67108864 /dev/zero | tr '\\0' a); echo ${#x} >/dev/null; exit 3",
            ])
            .spawn()
            .unwrap();
        let u = wait_measured(child).unwrap();
        assert_eq!(u.status.code(), Some(3));
        assert!(u.peak_rss_bytes >= 64 << 20, "{}", u.peak_rss_bytes);
        assert!(u.wall_seconds > 0.0 && u.cpu_seconds > 0.0, "{u:?}");
        let small = wait_measured(Command::new("true").spawn().unwrap()).unwrap();
        assert!(small.status.success());
        assert!(small.peak_rss_bytes < u.peak_rss_bytes);
    }

    #[test]
    fn this_process_has_a_peak_and_a_resident_set_below_it() {
        let peak = peak_rss_bytes();
        assert!(peak > 1 << 20);
        if cfg!(target_os = "linux") {
            let now = resident_bytes();
            assert!(now > 1 << 20 && now <= peak + (1 << 20), "{now} {peak}");
        }
    }
}
