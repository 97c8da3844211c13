//! The process's open-file limit (`RLIMIT_NOFILE`).
//!
//! Every connection is a file descriptor: accepted gRPC connections, Zenoh links and the Zenoh
//! connections still in their handshake (up to `[zenoh] accept_pending`). Many systems start
//! processes with a soft limit of 1024 while allowing far more (the hard limit), so a few
//! hundred idle connections would exhaust a server that could have had thousands. The
//! `grl-server` binary therefore raises its soft limit to the hard limit at start
//! ([`raise_to_hard`]) and logs both. Raising the soft limit up to the hard one needs no
//! privilege; the hard limit itself is the administrator's (systemd's `LimitNOFILE=`, `ulimit
//! -Hn`, a container's `--ulimit nofile=`). An embedded server (`crate::app`) leaves the limit
//! of its host process alone.

/// The limit before and after [`raise_to_hard`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NofileLimit {
    /// The soft limit found at start.
    pub was: u64,
    /// The soft limit now (the hard limit, or `was` when it already was the hard limit).
    pub now: u64,
    /// The hard limit.
    pub hard: u64,
}

/// Why the limit could not be read or raised.
#[derive(Debug, thiserror::Error)]
pub enum FdLimitError {
    /// `getrlimit(RLIMIT_NOFILE)` failed.
    #[error("cannot read the open-file limit: {0}")]
    Read(std::io::Error),
    /// `setrlimit(RLIMIT_NOFILE)` refused the new soft limit.
    #[error("cannot raise the open-file limit from {was} to {to}: {source}")]
    Raise {
        /// The soft limit, unchanged.
        was: u64,
        /// The limit asked for.
        to: u64,
        /// The OS error.
        source: std::io::Error,
    },
    /// This platform has no `RLIMIT_NOFILE`.
    #[error("the open-file limit cannot be changed on this platform")]
    Unsupported,
}

/// The soft and hard `RLIMIT_NOFILE` of this process.
///
/// # Errors
///
/// [`FdLimitError::Read`] when the OS refuses, [`FdLimitError::Unsupported`] off Unix.
// `rlim_t` is `u64` on most targets, not all: the conversions are needed where it is not.
#[allow(clippy::useless_conversion)]
pub fn current() -> Result<(u64, u64), FdLimitError> {
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: `limit` is a valid, writable `rlimit` for the duration of the call.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &raw mut limit) } != 0 {
            return Err(FdLimitError::Read(std::io::Error::last_os_error()));
        }
        Ok((u64::from(limit.rlim_cur), u64::from(limit.rlim_max)))
    }
    #[cfg(not(unix))]
    Err(FdLimitError::Unsupported)
}

/// The most a soft limit may be on Linux when the hard limit is unlimited (`fs.nr_open`,
/// 1 048 576 unless changed); elsewhere 1 048 576 as well (macOS refuses more than
/// `kern.maxfilesperproc`, and the call then fails and leaves the limit as it was).
fn unlimited_cap() -> u64 {
    std::fs::read_to_string("/proc/sys/fs/nr_open").ok().and_then(|s| s.trim().parse().ok()).unwrap_or(1 << 20)
}

/// Raises the soft `RLIMIT_NOFILE` to the hard limit (to `fs.nr_open` when the hard limit is
/// unlimited). Never lowers it.
///
/// # Errors
///
/// [`FdLimitError`] when the limit cannot be read or set; the limit is then unchanged.
#[allow(clippy::useless_conversion)]
pub fn raise_to_hard() -> Result<NofileLimit, FdLimitError> {
    let (was, hard) = current()?;
    #[cfg(unix)]
    {
        let target = if hard == u64::from(libc::RLIM_INFINITY) { unlimited_cap() } else { hard };
        if target <= was {
            return Ok(NofileLimit { was, now: was, hard });
        }
        let limit = libc::rlimit {
            rlim_cur: libc::rlim_t::try_from(target).unwrap_or(libc::RLIM_INFINITY),
            rlim_max: libc::rlim_t::try_from(hard).unwrap_or(libc::RLIM_INFINITY),
        };
        // SAFETY: `limit` is a valid `rlimit`, only read during the call.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raw const limit) } != 0 {
            return Err(FdLimitError::Raise { was, to: target, source: std::io::Error::last_os_error() });
        }
        Ok(NofileLimit { was, now: target, hard })
    }
    #[cfg(not(unix))]
    {
        let _ = (was, hard, unlimited_cap);
        Err(FdLimitError::Unsupported)
    }
}

/// [`raise_to_hard`], logged: `info` with the limits, `warn` when it fails or when the limit
/// stays under 4096 (a flood of idle connections exhausts it sooner; raise the hard limit).
pub fn raise_and_log() {
    match raise_to_hard() {
        Ok(NofileLimit { was, now, hard }) if now > was => {
            tracing::info!("open-file limit raised from {was} to {now} (the hard limit is {hard})");
        }
        Ok(NofileLimit { now, hard, .. }) => tracing::info!("open-file limit {now} (the hard limit is {hard})"),
        Err(e) => tracing::warn!("{e}"),
    }
    if let Ok((soft, _)) = current()
        && soft < 4096
    {
        tracing::warn!(
            "the open-file limit is only {soft}: every connection takes a file descriptor; raise the hard \
             limit (systemd LimitNOFILE=, ulimit -Hn) for more workers and headroom against idle connections"
        );
    }
}
