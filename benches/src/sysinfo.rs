//! What machine a benchmark ran on, and the few operating-system controls a real-time run needs:
//! peak resident memory, thread pinning and (optionally) the SCHED_FIFO policy.
//!
//! Linux reads `/proc` and calls glibc's `sched_setaffinity` / `sched_setscheduler`; elsewhere the
//! controls report "unsupported" and the description says "unknown".

/// Description of the machine and its state when the run started.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct MachineInfo {
    /// CPU model name (`/proc/cpuinfo`).
    pub cpu_model: String,
    /// Logical CPUs this process may use.
    pub logical_cpus: usize,
    /// `uname -m`-like architecture of this build.
    pub arch: String,
    /// Kernel release (`/proc/sys/kernel/osrelease`).
    pub kernel: String,
    /// cpufreq governor of CPU 0, or "n/a" (virtual machines often have none).
    pub governor: String,
    /// Whether a hypervisor flag is set (a virtual machine: steal time can add latency).
    pub virtualised: bool,
    /// Nice value of the benchmark process (`/proc/self/stat`); a positive value means other
    /// jobs had priority over the time-shared measurements.
    pub nice: Option<i64>,
    /// 1, 5 and 15 minute load averages when the run started (other jobs on the machine).
    pub load_avg_start: [f64; 3],
    /// Load averages when the run ended.
    pub load_avg_end: [f64; 3],
}

impl MachineInfo {
    /// Reads the description now (`load_avg_end` is filled in later by the caller).
    pub fn probe() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |name: &str| -> Option<String> {
            cpuinfo
                .lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        };
        let cpu_model = field("model name")
            .or_else(|| field("Model"))
            .or_else(|| field("Hardware"))
            .unwrap_or_else(|| "unknown".into());
        let virtualised = field("flags").is_some_and(|f| f.split_whitespace().any(|x| x == "hypervisor"));
        let read = |p: &str| std::fs::read_to_string(p).map(|s| s.trim().to_string()).ok();
        let load = load_avg().unwrap_or([f64::NAN; 3]);
        Self {
            cpu_model,
            logical_cpus: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            arch: std::env::consts::ARCH.to_string(),
            kernel: read("/proc/sys/kernel/osrelease").unwrap_or_else(|| "unknown".into()),
            governor: read("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor").unwrap_or_else(|| "n/a".into()),
            virtualised,
            nice: std::fs::read_to_string("/proc/self/stat").ok().and_then(|s| parse_stat_nice(&s)),
            load_avg_start: load,
            load_avg_end: load,
        }
    }
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`).
pub fn load_avg() -> Option<[f64; 3]> {
    parse_load_avg(&std::fs::read_to_string("/proc/loadavg").ok()?)
}

/// Field 19 (nice) of `/proc/<pid>/stat`; the command name (field 2) may contain spaces, so the
/// fields are counted after its closing parenthesis.
fn parse_stat_nice(stat: &str) -> Option<i64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(16)?.parse().ok()
}

fn parse_load_avg(text: &str) -> Option<[f64; 3]> {
    let mut it = text.split_whitespace().map(str::parse::<f64>);
    Some([it.next()?.ok()?, it.next()?.ok()?, it.next()?.ok()?])
}

/// Steal time of one CPU so far (`/proc/stat`), ms: time the hypervisor ran something else
/// while this virtual CPU wanted to run.
pub fn cpu_steal_ms(cpu: usize) -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    parse_steal_ticks(&stat, cpu).map(|t| t as f64 * 1000.0 / clock_ticks_per_s())
}

fn parse_steal_ticks(stat: &str, cpu: usize) -> Option<u64> {
    let name = format!("cpu{cpu}");
    let line = stat.lines().find(|l| l.split_whitespace().next() == Some(name.as_str()))?;
    // cpuN user nice system idle iowait irq softirq steal ...
    line.split_whitespace().nth(8)?.parse().ok()
}

fn clock_ticks_per_s() -> f64 {
    #[cfg(target_os = "linux")]
    {
        const SC_CLK_TCK: i32 = 2;
        unsafe extern "C" {
            fn sysconf(name: i32) -> i64;
        }
        // SAFETY: sysconf has no memory-safety preconditions.
        let t = unsafe { sysconf(SC_CLK_TCK) };
        if t > 0 {
            return t as f64;
        }
    }
    100.0
}

/// Peak resident set size of this process (`VmHWM`), KiB.
pub fn peak_rss_kib() -> Option<u64> {
    parse_status_kib(&std::fs::read_to_string("/proc/self/status").ok()?, "VmHWM:")
}

/// Current resident set size of this process (`VmRSS`), KiB.
pub fn rss_kib() -> Option<u64> {
    parse_status_kib(&std::fs::read_to_string("/proc/self/status").ok()?, "VmRSS:")
}

fn parse_status_kib(status: &str, key: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with(key))?;
    line[key.len()..].split_whitespace().next()?.parse().ok()
}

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

#[cfg(test)]
#[allow(clippy::expect_used, clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn parses_proc_files() {
        assert_eq!(parse_load_avg("7.52 6.26 4.40 3/512 2345\n"), Some([7.52, 6.26, 4.40]));
        assert_eq!(parse_load_avg("garbage"), None);
        let status = "Name:\tx\nVmPeak:\t  100 kB\nVmHWM:\t   2048 kB\nVmRSS:\t 1024 kB\n";
        assert_eq!(parse_status_kib(status, "VmHWM:"), Some(2048));
        assert_eq!(parse_status_kib(status, "VmRSS:"), Some(1024));
        assert_eq!(parse_status_kib(status, "VmSwap:"), None);
        let ps = "cpu  1 2 3 4 5 6 7 8 9 10\ncpu0 10 0 5 100 0 0 1 42 0 0\ncpu1 1 1 1 1 1 1 1 7 0 0\n";
        assert_eq!(parse_steal_ticks(ps, 0), Some(42));
        assert_eq!(parse_steal_ticks(ps, 1), Some(7));
        assert_eq!(parse_steal_ticks(ps, 2), None);
        let stat = "1234 (a b) S 1 1 1 0 -1 4194560 100 0 0 0 5 3 0 0 20 10 3 0 500 1000 200";
        assert_eq!(parse_stat_nice(stat), Some(10));
        assert_eq!(parse_stat_nice("garbage"), None);
    }

    #[test]
    fn probe_describes_this_machine() {
        let m = MachineInfo::probe();
        assert!(m.logical_cpus >= 1);
        let cpus = allowed_cpus();
        assert!(!cpus.is_empty() && cpus.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(m.arch, std::env::consts::ARCH);
    }
}
