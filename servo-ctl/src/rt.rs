//! Real-time scheduling for the thread that times the bus.
//!
//! The driver's deadlines come from the wire: an 18-servo SYNC_READ at 1 Mbaud gets its bytes' time plus the adapter
//! latency and 0.5 ms. A thread under normal (CFS) scheduling on a loaded machine can be kept off the CPU for longer
//! than that, and a reply it reads late is a timeout, which the safety checks rightly count as a missed tick. The
//! thread that runs the control loop (the bus driver's caller) should therefore run under `SCHED_FIFO`:
//! [`promote_current_thread`] does that for the calling thread only; threads it spawns afterwards inherit the policy,
//! so start helper threads first (or give them their own policy).
//!
//! What it needs: root, the capability `CAP_SYS_NICE` (`sudo setcap cap_sys_nice+ep BINARY`), or a real-time priority
//! limit at least as high as the priority asked for: `ulimit -r` shows it; raise it in `/etc/security/limits.conf`
//! (`USER - rtprio 95`, then log in again) or with systemd's `LimitRTPRIO=`. In a container, the runtime must grant
//! `CAP_SYS_NICE` (`docker run --cap-add SYS_NICE`), and on cgroup v1 with `RT_GROUP_SCHED` the group needs a
//! `cpu.rt_runtime_us` budget. Without any of these the kernel refuses with `EPERM`, and the error says so.
//!
//! A runaway real-time thread cannot lock up the machine: the kernel's real-time throttling
//! (`/proc/sys/kernel/sched_rt_runtime_us`, by default 950 000 of every `sched_rt_period_us` = 1 000 000 µs; since
//! Linux 6.12 the fair server reserves the same share) keeps at least 5 % of each CPU for normal threads. Busy-waiting
//! under `SCHED_FIFO` is still a bug: a real-time thread must sleep (in `poll`, `read`, a timer) whenever it has
//! nothing due.
//!
//! What `SCHED_FIFO` does not buy, measured with the simulated bus on a pty under CPU load (`hil_sim::PtyTiming`):
//! - On a kernel that does not preempt itself (`preempt=none` or `voluntary`; `dmesg | grep -i preempt` tells, a
//!   `PREEMPT_DYNAMIC` kernel takes `preempt=full` on its command line) a real-time thread still waits for whatever
//!   kernel code another process is running on its CPU: up to milliseconds under a parallel build.
//! - Serial input reaches a reader through the kernel's tty worker thread (`flush_to_ldisc`, run by a `kworker` at
//!   normal priority), for a USB adapter as for a pty. When normal-priority threads keep every CPU busy it is
//!   sometimes delayed by milliseconds, and no priority of ours reaches it (busy threads at nice 19 in the same process
//!   still delayed it here; keeping one CPU free of them by affinity is untried).

use std::io;

/// The priority a control loop (the bus driver's caller) asks for: above every normal thread, below the kernel's own
/// real-time threads (threaded interrupt handlers at 50, the per-CPU stoppers at 99) and below the simulated bus's
/// default ([`TWIN_PRIORITY`]).
pub const CONTROL_PRIORITY: i32 = 40;

/// The priority the simulated bus on a pseudo-terminal serves at by default: above [`CONTROL_PRIORITY`], so the twin
/// standing in for the servos is never held up by the loop it answers.
pub const TWIN_PRIORITY: i32 = 45;

/// What to do when the kernel refuses a real-time policy, in one line for an error or a warning.
pub const HOW_TO_GRANT: &str = "run as root, grant CAP_SYS_NICE (`sudo setcap cap_sys_nice+ep BINARY`; in a container \
     `--cap-add SYS_NICE`), or raise the real-time priority limit (`ulimit -r`; `USER - rtprio 95` in \
     /etc/security/limits.conf, then log in again)";

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1..=99 on Linux; higher runs first).
///
/// Errors: `InvalidInput` for a priority outside the kernel's range; `PermissionDenied` (with [`HOW_TO_GRANT`] in the
/// message) when the kernel refuses; `Unsupported` on systems other than Linux.
pub fn promote_current_thread(priority: i32) -> io::Result<()> {
    imp::promote(priority)
}

/// Puts the calling thread back under normal scheduling (`SCHED_OTHER`; always permitted). For a thread that must
/// not inherit its creator's real-time policy.
pub fn demote_current_thread() -> io::Result<()> {
    imp::demote()
}

/// Whether the calling thread runs under a real-time policy (`SCHED_FIFO` or `SCHED_RR`).
pub fn current_thread_is_realtime() -> bool {
    imp::is_realtime()
}

#[cfg(target_os = "linux")]
mod imp {
    use std::io;

    pub fn promote(priority: i32) -> io::Result<()> {
        // SAFETY: plain queries of the scheduler's constants.
        let (lo, hi) =
            unsafe { (libc::sched_get_priority_min(libc::SCHED_FIFO), libc::sched_get_priority_max(libc::SCHED_FIFO)) };
        if priority < lo || priority > hi {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("SCHED_FIFO priority {priority} is outside {lo}..={hi}"),
            ));
        }
        let param = libc::sched_param { sched_priority: priority };
        // SAFETY: pthread_self() is the calling thread, alive for the call; `param` is a valid sched_param.
        let r = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        match r {
            0 => Ok(()),
            libc::EPERM => Err(io::Error::new(
                io::ErrorKind::PermissionDenied,
                format!("the kernel refused SCHED_FIFO priority {priority} (EPERM): {}", super::HOW_TO_GRANT),
            )),
            e => Err(io::Error::from_raw_os_error(e)),
        }
    }

    pub fn demote() -> io::Result<()> {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: as in `promote`.
        match unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) } {
            0 => Ok(()),
            e => Err(io::Error::from_raw_os_error(e)),
        }
    }

    pub fn is_realtime() -> bool {
        let mut policy = 0;
        // SAFETY: an all-zero sched_param is valid; both pointers are live for the call.
        let mut param: libc::sched_param = unsafe { std::mem::zeroed() };
        let r = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
        r == 0 && (policy == libc::SCHED_FIFO || policy == libc::SCHED_RR)
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use std::io;

    pub fn promote(_priority: i32) -> io::Result<()> {
        Err(io::Error::new(io::ErrorKind::Unsupported, "SCHED_FIFO promotion is implemented for Linux only"))
    }

    pub fn demote() -> io::Result<()> {
        Ok(())
    }

    pub fn is_realtime() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_priorities_are_refused_before_the_kernel_is_asked() {
        for p in [0, -1, 100, 1000] {
            let e = promote_current_thread(p).unwrap_err();
            let want = if cfg!(target_os = "linux") { io::ErrorKind::InvalidInput } else { io::ErrorKind::Unsupported };
            assert_eq!(e.kind(), want, "priority {p}: {e}");
        }
    }

    #[test]
    fn promotion_is_reported_truthfully() {
        // On a thread of its own, so the test harness's threads keep their policy.
        std::thread::spawn(|| match promote_current_thread(CONTROL_PRIORITY) {
            Ok(()) => {
                assert!(current_thread_is_realtime());
                demote_current_thread().unwrap();
                assert!(!current_thread_is_realtime());
            }
            Err(e) => {
                assert!(!current_thread_is_realtime());
                if e.kind() == io::ErrorKind::PermissionDenied {
                    assert!(e.to_string().contains("CAP_SYS_NICE"), "{e}");
                }
            }
        })
        .join()
        .unwrap();
    }
}
