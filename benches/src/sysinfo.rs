//! What machine a benchmark ran on (Linux reads `/proc`; elsewhere the description says
//! "unknown"), its peak resident memory, and the thread controls a real-time run needs, which
//! live in `mosaic-sched` (shared with `mosaic serve`) and are re-exported here.

pub use mosaic_sched::{allowed_cpus, pin_current_thread, set_fifo, set_low_priority, set_normal, LowPriority};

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
