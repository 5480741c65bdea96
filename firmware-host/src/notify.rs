//! systemd's service notifications (the `sd_notify` protocol) for `mosaic serve` under a
//! `Type=notify` unit: `READY=1` once the start is accepted, `STATUS=` lines that
//! `systemctl status` shows, `WATCHDOG=1` keep-alives from the reading loop when the unit sets
//! `WatchdogSec=`, and `STOPPING=1` when serve begins to end.
//!
//! The protocol is one datagram per message on the unix socket named by `$NOTIFY_SOCKET` (a path,
//! or an abstract name written with a leading `@`). Without that variable (serve run by hand, by
//! another supervisor, under `Type=simple`) every call here does nothing. The socket is connected
//! and every message formatted at start, so the keep-alive on the reading thread is one `send`
//! with no allocation.
//!
//! The watchdog is systemd's `$WATCHDOG_USEC`, for this process when `$WATCHDOG_PID` is unset or
//! names it; a keep-alive goes every half of it, as sd_watchdog_enabled(3) recommends. A reading
//! loop that stops coming round (a write to stdout that blocks for good, a thread that hangs)
//! then lets the watchdog end serve and `Restart=` start it again; waiting for a port that is not
//! there yet, or reconnecting to one, is not a hang and keeps the keep-alives going.

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

/// The notifications of one serve run; inert when serve is not run by systemd's notify protocol.
pub struct Notifier {
    /// The socket connected to `$NOTIFY_SOCKET`, if any.
    socket: Option<UnixDatagram>,
    /// Half of `$WATCHDOG_USEC`: the keep-alive interval, if the watchdog is this process's.
    keepalive: Option<Duration>,
    /// When the last keep-alive (or `READY=1`, which restarts systemd's watchdog timer) went.
    last: Instant,
    ready: String,
    serving: String,
    reconnecting: String,
    /// When the last live `STATUS=` line went ([`Notifier::live_status`]).
    last_status: Option<Instant>,
    /// The live status line's text, formatted in place (no allocation on the reading thread).
    status_buf: StackText<STATUS_BYTES>,
}

/// Bytes a live `STATUS=` line may take (longer text is cut).
const STATUS_BYTES: usize = 384;
/// Seconds between live `STATUS=` lines.
const STATUS_EVERY: Duration = Duration::from_secs(5);

/// Text formatted into a fixed buffer; what does not fit is cut at a character boundary.
struct StackText<const N: usize> {
    buf: [u8; N],
    len: usize,
}

impl<const N: usize> StackText<N> {
    const fn new() -> Self {
        Self { buf: [0; N], len: 0 }
    }

    fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}

impl<const N: usize> std::fmt::Write for StackText<N> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        let room = N - self.len;
        let mut take = s.len().min(room);
        while !s.is_char_boundary(take) {
            take -= 1;
        }
        self.buf[self.len..self.len + take].copy_from_slice(&s.as_bytes()[..take]);
        self.len += take;
        Ok(())
    }
}

/// The keep-alive interval for `$WATCHDOG_USEC` / `$WATCHDOG_PID` as given (half the timeout),
/// if the watchdog is enabled and is this process's.
fn keepalive_interval(usec: Option<&str>, pid: Option<&str>, own_pid: u32) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok().filter(|u| *u > 0)?;
    match pid {
        Some(p) if p.trim().parse::<u32>().ok() != Some(own_pid) => None,
        _ => Some(Duration::from_micros(usec / 2)),
    }
}

fn connect(target: &str) -> std::io::Result<UnixDatagram> {
    let socket = UnixDatagram::unbound()?;
    match target.strip_prefix('@') {
        Some(name) => {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
            socket.connect_addr(&addr)?;
        }
        None => socket.connect(target)?,
    }
    // A message is a datagram to a local socket; one that would block (systemd not reading) is
    // dropped rather than holding up the reading loop.
    socket.set_nonblocking(true)?;
    Ok(socket)
}

impl Notifier {
    /// From the environment systemd gives a `Type=notify` service; `port` names the IMU in the
    /// status lines. A socket that cannot be reached is reported once and left out (serve runs on;
    /// under `Type=notify` systemd then ends the start at its `TimeoutStartSec`).
    pub fn from_env(port: &str) -> Self {
        let var = |name: &str| std::env::var(name).ok();
        let socket = var("NOTIFY_SOCKET").filter(|s| !s.is_empty()).and_then(|target| match connect(&target) {
            Ok(s) => Some(s),
            Err(e) => {
                eprintln!("[serve] warning: NOTIFY_SOCKET {target}: {e}; systemd is not told that serve is ready");
                None
            }
        });
        let keepalive = socket.as_ref().and_then(|_| {
            keepalive_interval(var("WATCHDOG_USEC").as_deref(), var("WATCHDOG_PID").as_deref(), std::process::id())
        });
        Self {
            socket,
            keepalive,
            last: Instant::now(),
            ready: format!("READY=1\nSTATUS=waiting for the IMU on {port}"),
            serving: format!("STATUS=serving the IMU on {port}"),
            reconnecting: format!("STATUS=reconnecting to the IMU on {port}"),
            last_status: None,
            status_buf: StackText::new(),
        }
    }

    /// Whether serve reports to systemd.
    pub fn active(&self) -> bool {
        self.socket.is_some()
    }

    /// The keep-alive interval, when systemd's watchdog is this process's.
    pub fn keepalive(&self) -> Option<Duration> {
        self.keepalive
    }

    fn send(&self, message: &str) {
        if let Some(s) = &self.socket {
            // A lost notification is not serve's failure: systemd acts on the missing message.
            let _ = s.send(message.as_bytes());
        }
    }

    /// The start is accepted: everything is checked and loaded, serve now waits for the port.
    pub fn ready(&mut self) {
        self.send(&self.ready);
        self.last = Instant::now();
    }

    /// The port is open and samples are read.
    pub fn serving(&self) {
        self.send(&self.serving);
    }

    /// The port went away; serve reopens it.
    pub fn reconnecting(&self) {
        self.send(&self.reconnecting);
    }

    /// Serve ends (a stop, the end of the stream, an error): after this systemd's watchdog no
    /// longer applies, and `TimeoutStopSec` bounds what is left (final adaptation rounds).
    pub fn stopping(&self) {
        self.send("STOPPING=1\nSTATUS=stopping");
    }

    /// A live `STATUS=` line for `systemctl status` (what the status line on stderr says), at most
    /// every 5 s: `text` is formatted only when one is due, into a fixed buffer (no allocation).
    pub fn live_status(&mut self, text: std::fmt::Arguments<'_>) {
        if self.socket.is_none() || self.last_status.is_some_and(|t| t.elapsed() < STATUS_EVERY) {
            return;
        }
        self.last_status = Some(Instant::now());
        self.status_buf.len = 0;
        let _ = std::fmt::Write::write_fmt(&mut self.status_buf, format_args!("STATUS={text}"));
        if let Some(s) = &self.socket {
            let _ = s.send(self.status_buf.as_bytes());
        }
    }

    /// Called from every turn of the reading loop: a keep-alive when one is due. One clock read
    /// when none is; no allocation either way.
    pub fn tick(&mut self) {
        if let Some(every) = self.keepalive {
            let now = Instant::now();
            if now.duration_since(self.last) >= every {
                self.send("WATCHDOG=1");
                self.last = now;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_watchdog_is_this_processs_only_when_systemd_says_so() {
        assert_eq!(keepalive_interval(Some("10000000"), None, 7), Some(Duration::from_secs(5)));
        assert_eq!(keepalive_interval(Some("10000000"), Some("7"), 7), Some(Duration::from_secs(5)));
        // Another process's watchdog (a variable inherited from a parent), or none.
        assert_eq!(keepalive_interval(Some("10000000"), Some("8"), 7), None);
        assert_eq!(keepalive_interval(Some("10000000"), Some("not a pid"), 7), None);
        for usec in [None, Some("0"), Some(""), Some("-5"), Some("ten")] {
            assert_eq!(keepalive_interval(usec, None, 7), None, "{usec:?}");
        }
    }

    #[test]
    fn a_status_longer_than_its_buffer_is_cut_at_a_character() {
        use std::fmt::Write;
        let mut t = StackText::<8>::new();
        write!(t, "ab{}", "cdéfgh").unwrap();
        // "abcd" + "é" (2 bytes) + "fg" = 8 bytes; "h" does not fit.
        assert_eq!(std::str::from_utf8(t.as_bytes()).unwrap(), "abcdéfg");
        let mut t = StackText::<5>::new();
        write!(t, "abcdé").unwrap();
        assert_eq!(t.as_bytes(), b"abcd", "é does not fit whole");
    }

    #[test]
    fn messages_reach_a_path_socket_and_an_abstract_one() {
        let path = std::env::temp_dir().join(format!("mosaic-notify-unit-{}.sock", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let at_path = UnixDatagram::bind(&path).unwrap();
        let name = format!("mosaic-notify-unit-{}", std::process::id());
        let abstract_addr = {
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap()
        };
        let abstract_socket = UnixDatagram::bind_addr(&abstract_addr).unwrap();
        for (target, socket) in [(path.to_str().unwrap().to_string(), &at_path), (format!("@{name}"), &abstract_socket)]
        {
            let s = connect(&target).unwrap();
            s.send(b"READY=1").unwrap();
            let mut buf = [0u8; 64];
            let n = socket.recv(&mut buf).unwrap();
            assert_eq!(&buf[..n], b"READY=1", "{target}");
        }
        assert!(connect("/nonexistent/notify.sock").is_err());
        let _ = std::fs::remove_file(&path);
    }
}
