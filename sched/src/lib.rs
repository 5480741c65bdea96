//! Thread placement and scheduling for the real-time path, on Linux: which CPUs a thread may
//! run on, pinning it to some, `SCHED_FIFO` for the estimator thread and a lowered priority for
//! the helpers that share its CPU (the network's worker thread, an adaptation round).
//!
//! The calls go straight to glibc (`sched_getaffinity`, `sched_setaffinity`,
//! `sched_setscheduler`, `setpriority`) and act on the calling thread. Elsewhere than Linux they
//! return an error that says so (`set_normal` succeeds: there is nothing to undo), and
//! [`allowed_cpus`] falls back to `0..available_parallelism`. Errors are messages with the
//! operating system's reason, for the caller to report.

#[cfg(target_os = "linux")]
mod linux {
    /// `cpu_set_t` of glibc: 1024 bits.
    #[repr(C)]
    pub struct CpuSet {
        pub bits: [u64; 16],
    }
    #[repr(C)]
    pub struct SchedParam {
        pub priority: i32,
    }
    pub const SCHED_OTHER: i32 = 0;
    pub const SCHED_FIFO: i32 = 1;
    pub const SCHED_IDLE: i32 = 5;
    pub const PRIO_PROCESS: i32 = 0;
    unsafe extern "C" {
        pub fn sched_getaffinity(pid: i32, size: usize, mask: *mut CpuSet) -> i32;
        pub fn sched_setaffinity(pid: i32, size: usize, mask: *const CpuSet) -> i32;
        pub fn sched_setscheduler(pid: i32, policy: i32, param: *const SchedParam) -> i32;
        pub fn setpriority(which: i32, who: u32, prio: i32) -> i32;
    }
}

/// CPUs the calling thread may run on (ascending); `0..available_parallelism` where the mask
/// cannot be read.
pub fn allowed_cpus() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        let mut set = linux::CpuSet { bits: [0; 16] };
        // SAFETY: the mask is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
        let rc = unsafe { linux::sched_getaffinity(0, std::mem::size_of::<linux::CpuSet>(), &mut set) };
        if rc == 0 {
            let cpus: Vec<usize> = (0..1024).filter(|&c| set.bits[c / 64] & (1 << (c % 64)) != 0).collect();
            if !cpus.is_empty() {
                return cpus;
            }
        }
    }
    (0..std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).collect()
}

/// Restricts the calling thread to the given CPUs (0-based). Threads it creates afterwards
/// inherit the mask.
pub fn pin_current_thread(cpus: &[usize]) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let mut set = linux::CpuSet { bits: [0; 16] };
        for &c in cpus {
            if c >= 1024 {
                return Err(format!("CPU {c} out of range"));
            }
            set.bits[c / 64] |= 1 << (c % 64);
        }
        if cpus.is_empty() {
            return Err("no CPU given".into());
        }
        // SAFETY: the mask is a valid, initialised cpu_set_t of the size passed; pid 0 is the
        // calling thread.
        let rc = unsafe { linux::sched_setaffinity(0, std::mem::size_of::<linux::CpuSet>(), &set) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!("sched_setaffinity({cpus:?}) failed: {}", std::io::Error::last_os_error()))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("thread pinning to {cpus:?} is only implemented on Linux"))
    }
}

/// Switches the calling thread to SCHED_FIFO at `priority` (1..=99; needs CAP_SYS_NICE).
pub fn set_fifo(priority: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let p = linux::SchedParam { priority };
        // SAFETY: valid sched_param for the calling thread (pid 0).
        let rc = unsafe { linux::sched_setscheduler(0, linux::SCHED_FIFO, &p) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!("sched_setscheduler(SCHED_FIFO, {priority}) failed: {}", std::io::Error::last_os_error()))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("SCHED_FIFO {priority} is only implemented on Linux"))
    }
}

/// A low-priority policy for a helper thread that shares a CPU with a real-time one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LowPriority {
    /// Time-sharing (SCHED_OTHER) at this nice value (1..=19).
    Nice(i32),
    /// SCHED_IDLE: runs only when nothing else on its CPU wants to.
    Idle,
}

impl LowPriority {
    /// Human-readable name, e.g. `SCHED_OTHER nice 10`.
    pub fn describe(&self) -> String {
        match self {
            Self::Nice(n) => format!("SCHED_OTHER nice {n}"),
            Self::Idle => "SCHED_IDLE".into(),
        }
    }
}

/// Puts the calling thread under `policy` (no privilege needed: it only lowers the priority).
/// On Linux the nice value of `setpriority(PRIO_PROCESS, 0)` is the calling thread's.
pub fn set_low_priority(policy: LowPriority) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let (pol, nice) = match policy {
            LowPriority::Nice(n) => (linux::SCHED_OTHER, n),
            LowPriority::Idle => (linux::SCHED_IDLE, 0),
        };
        let p = linux::SchedParam { priority: 0 };
        // SAFETY: valid sched_param for the calling thread (pid 0).
        if unsafe { linux::sched_setscheduler(0, pol, &p) } != 0 {
            return Err(format!(
                "sched_setscheduler({}) failed: {}",
                policy.describe(),
                std::io::Error::last_os_error()
            ));
        }
        // SAFETY: plain integer arguments; who = 0 is the calling thread.
        if nice != 0 && unsafe { linux::setpriority(linux::PRIO_PROCESS, 0, nice) } != 0 {
            return Err(format!("setpriority(nice {nice}) failed: {}", std::io::Error::last_os_error()));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("{} is only implemented on Linux", policy.describe()))
    }
}

/// Puts the calling thread back under the normal time-sharing policy (after [`set_fifo`]).
pub fn set_normal() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let p = linux::SchedParam { priority: 0 };
        // SAFETY: valid sched_param for the calling thread (pid 0).
        let rc = unsafe { linux::sched_setscheduler(0, linux::SCHED_OTHER, &p) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!("sched_setscheduler(SCHED_OTHER) failed: {}", std::io::Error::last_os_error()))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Ok(())
    }
}

/// The scheduling of the calling thread as the kernel reports it (`/proc/thread-self/stat`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ThreadPolicy {
    /// Policy number: 0 `SCHED_OTHER`, 1 `SCHED_FIFO`, 2 `SCHED_RR`, 3 `SCHED_BATCH`,
    /// 5 `SCHED_IDLE`.
    pub policy: u32,
    /// Real-time priority (1..=99 under `SCHED_FIFO` / `SCHED_RR`, else 0).
    pub rt_priority: u32,
    /// Nice value (-20..=19; used by the time-sharing policies).
    pub nice: i32,
}

impl ThreadPolicy {
    /// E.g. `SCHED_FIFO 50` or `SCHED_OTHER nice 10`.
    pub fn describe(&self) -> String {
        match self.policy {
            1 => format!("SCHED_FIFO {}", self.rt_priority),
            2 => format!("SCHED_RR {}", self.rt_priority),
            0 => format!("SCHED_OTHER nice {}", self.nice),
            3 => format!("SCHED_BATCH nice {}", self.nice),
            5 => "SCHED_IDLE".into(),
            p => format!("policy {p}"),
        }
    }
}

/// The calling thread's policy, priority and nice value; `None` where `/proc/thread-self` cannot
/// be read (not Linux, or a kernel before 3.17).
pub fn current_thread_policy() -> Option<ThreadPolicy> {
    parse_thread_stat(&std::fs::read_to_string("/proc/thread-self/stat").ok()?)
}

/// Fields 19 (nice), 40 (rt_priority) and 41 (policy) of a `/proc/<pid>/task/<tid>/stat` line.
fn parse_thread_stat(stat: &str) -> Option<ThreadPolicy> {
    // The command name (field 2) is in parentheses and may hold spaces: count after its end.
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // `rest` starts at field 3 (state), so field n is f[n - 3].
    Some(ThreadPolicy {
        nice: f.get(16)?.parse().ok()?,
        rt_priority: f.get(37)?.parse().ok()?,
        policy: f.get(38)?.parse().ok()?,
    })
}

#[cfg(test)]
#[allow(clippy::expect_used, clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_thread_stat_line() {
        // A thread named "a b) c" at nice 10 under SCHED_OTHER, then one under SCHED_FIFO 50.
        let other = "4321 (a b) c) S 1 1 1 0 -1 4194624 10 0 0 0 1 2 0 0 30 10 5 0 100 2000 300 \
                     18446744073709551615 1 1 0 0 0 0 0 0 0 0 0 0 -1 1 0 0 0 0 0";
        assert_eq!(parse_thread_stat(other), Some(ThreadPolicy { policy: 0, rt_priority: 0, nice: 10 }));
        let fifo = other.replace(" 30 10 5 ", " -51 0 5 ").replace(" -1 1 0 0 0 0 0", " -1 1 50 1 0 0 0");
        let p = parse_thread_stat(&fifo).unwrap();
        assert_eq!(p, ThreadPolicy { policy: 1, rt_priority: 50, nice: 0 });
        assert_eq!(p.describe(), "SCHED_FIFO 50");
        assert_eq!(parse_thread_stat("12 (x) S 1 2"), None);
    }

    #[test]
    fn pinning_and_lowering_a_thread_read_back() {
        let first = allowed_cpus()[0];
        let (cpus, policy) = std::thread::spawn(move || {
            pin_current_thread(&[first]).expect("pin");
            set_low_priority(LowPriority::Nice(7)).expect("nice");
            (allowed_cpus(), current_thread_policy())
        })
        .join()
        .unwrap();
        assert_eq!(cpus, vec![first]);
        if cfg!(target_os = "linux") {
            assert_eq!(policy, Some(ThreadPolicy { policy: 0, rt_priority: 0, nice: 7 }));
        }
        assert!(pin_current_thread(&[]).is_err() && pin_current_thread(&[4096]).is_err());
    }

    #[test]
    fn fifo_is_applied_or_refused_with_the_reason() {
        let got = std::thread::spawn(|| (set_fifo(10), current_thread_policy())).join().unwrap();
        match got {
            (Ok(()), Some(p)) => assert_eq!((p.policy, p.rt_priority), (1, 10)),
            #[cfg(target_os = "linux")]
            (Ok(()), None) => panic!("SCHED_FIFO applied but /proc/thread-self/stat unreadable"),
            #[cfg(not(target_os = "linux"))]
            (Ok(()), None) => {}
            (Err(e), _) => assert!(e.contains("SCHED_FIFO"), "{e}"),
        }
    }
}
