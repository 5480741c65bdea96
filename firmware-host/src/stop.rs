//! SIGINT (Ctrl-C), SIGTERM (`kill`, systemd's stop) and SIGHUP (the terminal went away, an
//! ssh session that dropped) as a request to stop `mosaic serve` cleanly: the serve loop polls
//! [`requested`] once per sample or read timeout and then ends as when the stream ends with
//! `--exit-on-disconnect` (the TUM file flushed, the recording's `imu.csv` and `meta.json`
//! completed, `--stats-json` written, `--adapt-final-rounds` run).
//!
//! The handler only stores the signal's number in an atomic (async-signal-safe). It is installed
//! with `SA_RESTART`, so that no other thread's blocking call fails with EINTR (the serial read
//! returns within its timeout in any case), and with `SA_RESETHAND`: a second signal of the same
//! kind has the default action and ends the process at once, for when the clean end itself is not
//! wanted (long final rounds).

use std::sync::atomic::{AtomicI32, Ordering};

/// The number of the first stop signal received, 0 before one.
static RECEIVED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_stop_signal(signal: libc::c_int) {
    RECEIVED.store(signal, Ordering::Relaxed);
}

/// Installs the handler for SIGINT, SIGTERM and SIGHUP.
#[allow(unsafe_code)]
pub fn install() -> std::io::Result<()> {
    for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        // SAFETY: `action` is fully initialised (zeroed, then its mask emptied) before
        // `sigaction` reads it; the handler only performs an atomic store, which is
        // async-signal-safe.
        let rc = unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_stop_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            action.sa_flags = libc::SA_RESETHAND | libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// The default SIGPIPE, set at start for every command: a closed stdout (`mosaic info | head`)
/// ends the process quietly, as for other command-line tools, instead of panicking inside
/// `println!`.
pub fn default_sigpipe() {
    set_sigpipe(libc::SIG_DFL);
}

/// Ignores SIGPIPE (`serve`), so that a write to a closed pipe returns an error (EPIPE) to the
/// writer instead of ending the process.
pub fn ignore_sigpipe() {
    set_sigpipe(libc::SIG_IGN);
}

#[allow(unsafe_code)]
fn set_sigpipe(disposition: libc::sighandler_t) {
    // SAFETY: sets a standard disposition (SIG_DFL or SIG_IGN); no handler of ours runs.
    unsafe {
        libc::signal(libc::SIGPIPE, disposition);
    }
}

/// The stop signal received, by name; None while none was.
pub fn requested() -> Option<&'static str> {
    match RECEIVED.load(Ordering::Relaxed) {
        0 => None,
        libc::SIGINT => Some("SIGINT"),
        libc::SIGTERM => Some("SIGTERM"),
        libc::SIGHUP => Some("SIGHUP"),
        _ => Some("a stop signal"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The handler turns a SIGTERM into a request, and the next one is not caught.
    #[test]
    #[allow(unsafe_code)]
    fn a_sigterm_becomes_a_request_and_the_handler_resets() {
        install().unwrap();
        assert_eq!(requested(), None);
        // SAFETY: raise() delivers the signal to this thread; the handler installed above runs.
        assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
        assert_eq!(requested(), Some("SIGTERM"));
        // SA_RESETHAND: the disposition is back to the default after the first delivery.
        // SAFETY: reading the current disposition only (a null new action).
        let current = unsafe {
            let mut old: libc::sigaction = std::mem::zeroed();
            assert_eq!(libc::sigaction(libc::SIGTERM, std::ptr::null(), &mut old), 0);
            old.sa_sigaction
        };
        assert_eq!(current, libc::SIG_DFL);
        RECEIVED.store(0, Ordering::Relaxed);
    }
}
