//! A WAN link in user space: delay, jitter and loss on real packets between two groups of a
//! [`Lab`]'s hosts, for a kernel without the `netem` queueing discipline.
//!
//! [`WanLink::split`] moves the "far" hosts' switch ports from the lab's bridge `br0` onto a
//! second bridge `br1` (both in the lab's private switch namespace) and joins the two bridges
//! with a cable made of two TAP devices, `wan0` (a port of `br0`) and `wan1` (a port of `br1`),
//! whose other ends are file descriptors held by this process:
//!
//! ```text
//!  near hosts ── br0 ── wan0 ⇄ [reader → delay line → writer] ⇄ wan1 ── br1 ── far hosts
//! ```
//!
//! Every Ethernet frame that crosses — IP packets of every protocol, ARP, IPv6 neighbour
//! discovery — is read by a reader thread, dropped with probability `loss` (a seeded ChaCha8
//! stream per direction, Bernoulli per frame), else stamped with the release time
//! `max(received + delay ± jitter, previous release)` and handed to the direction's writer
//! thread, which writes it to the other TAP at that time. So TCP sees what it sees on a long,
//! lossy path: round trips of 2·`delay` more, segments that never arrive and are retransmitted,
//! SYNs and ARP requests that time out. As in `netem` with a rate, frames are never reordered
//! (jitter cannot move a frame ahead of an earlier one). A direction's queue holds at most
//! [`QUEUE_FRAMES`] frames; beyond that it drops from the tail (counted apart from the loss).
//!
//! Why this design and not the routed TUN one: the hosts stay on one subnet (198.18.0.0/24,
//! the [`Lab`]'s addressing), so the lab's helpers, addresses and partitions ([`Lab::set_link`])
//! keep working behind the link, there is no routing table, no `rp_filter` and no policy rule to
//! keep re-injected packets from looping — a frame read from `wan0` can only be written to
//! `wan1` — and nothing is created outside the lab's namespaces (the TAP devices live in the
//! switch namespace; this process enters it on one short-lived thread to create them).
//!
//! The devices vanish when the link is dropped (they are not persistent: closing the
//! descriptors deletes them), which leaves the far hosts cut off: drop the link with the lab.
//! [`run_in`] runs a closure on a thread inside a host's namespace (a socket made there stays
//! there), for probes that need no binary.
//!
//! Needs root (CAP_NET_ADMIN, CAP_SYS_ADMIN for `setns`) and `/dev/net/tun`; the errors say
//! which is missing ([`LabError::Unavailable`]) so that tests skip.

use crate::netns::{Lab, LabError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, RawFd};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Most frames one direction holds in its delay line (about 30 MB of full-size frames: far more
/// than a 100 ms line carries at the rates the tests make).
pub const QUEUE_FRAMES: usize = 20_000;

/// The largest frame read from a TAP device (its MTU is 1500; without offloads the kernel
/// segments before handing a frame over, so 64 KiB is never reached).
const FRAME_BYTES: usize = 65_536;

/// How often a blocked reader looks at the stop flag.
const POLL_MS: i32 = 50;

/// What the link does to every frame, in each direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// One-way delay (the round trip grows by twice this).
    pub delay: Duration,
    /// Each frame's delay is uniform in `delay ± jitter` (clamped at 0, and never ahead of the
    /// frame before it).
    pub jitter: Duration,
    /// Probability that a frame is dropped (each frame independently), in `[0, 1)`.
    pub loss: f64,
    /// Seed of the loss and jitter draws (direction near → far uses `seed`, the other `seed + 1`).
    pub seed: u64,
}

impl Impairment {
    /// A link that adds `rtt` to every round trip (`rtt / 2` each way), no jitter, no loss.
    #[must_use]
    pub fn rtt(rtt: Duration) -> Impairment {
        Impairment { delay: rtt / 2, jitter: Duration::ZERO, loss: 0.0, seed: 0 }
    }

    /// The same with loss probability `loss` per frame.
    #[must_use]
    pub fn with_loss(self, loss: f64) -> Impairment {
        Impairment { loss, ..self }
    }

    fn check(&self) -> Result<(), LabError> {
        if !(0.0..1.0).contains(&self.loss) {
            return Err(LabError::Layout(format!("loss {} (a probability in [0, 1))", self.loss)));
        }
        if self.delay > Duration::from_secs(10) || self.jitter > self.delay {
            return Err(LabError::Layout(format!(
                "delay {:?} ± {:?} (at most 10 s, jitter at most the delay)",
                self.delay, self.jitter
            )));
        }
        Ok(())
    }
}

/// What one direction of the link did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DirectionStats {
    /// Frames read from the sending side.
    pub frames: u64,
    /// Of them, dropped by the loss draw.
    pub lost: u64,
    /// Of them, dropped because the delay line was full.
    pub overflowed: u64,
    /// Frames written to the receiving side.
    pub delivered: u64,
}

#[derive(Default)]
struct Counters {
    frames: AtomicU64,
    lost: AtomicU64,
    overflowed: AtomicU64,
    delivered: AtomicU64,
}

impl Counters {
    fn snapshot(&self) -> DirectionStats {
        DirectionStats {
            frames: self.frames.load(Ordering::Relaxed),
            lost: self.lost.load(Ordering::Relaxed),
            overflowed: self.overflowed.load(Ordering::Relaxed),
            delivered: self.delivered.load(Ordering::Relaxed),
        }
    }
}

/// The impaired link between a lab's near and far hosts; see the module docs. Dropping it stops
/// its threads and deletes its devices.
pub struct WanLink {
    impairment: Impairment,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    /// Near → far, far → near.
    counters: [Arc<Counters>; 2],
}

impl std::fmt::Debug for WanLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WanLink")
            .field("impairment", &self.impairment)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl WanLink {
    /// Puts hosts `far` of `lab` behind a link impaired as `impairment` (the others stay near);
    /// one link per lab.
    ///
    /// # Errors
    ///
    /// [`LabError::Layout`] for an impairment out of range, no far host or every host far;
    /// [`LabError::Unavailable`] when the TAP devices cannot be made (no `/dev/net/tun`, no
    /// CAP_NET_ADMIN); [`LabError::Command`] when an `ip` step fails (e.g. a second link).
    ///
    /// # Panics
    ///
    /// When `far` names a host the lab does not have (a test bug).
    pub fn split(lab: &Lab, far: &[&str], impairment: Impairment) -> Result<WanLink, LabError> {
        impairment.check()?;
        if far.is_empty() || far.len() >= lab.hosts().len() {
            return Err(LabError::Layout(format!(
                "{} far hosts of {} (at least one on each side)",
                far.len(),
                lab.hosts().len()
            )));
        }
        let switch = lab.switch_namespace();
        crate::netns::ip(&["-n", switch, "link", "add", "br1", "type", "bridge"])?;
        crate::netns::ip(&["-n", switch, "link", "set", "br1", "up"])?;
        for host in far {
            crate::netns::ip(&["-n", switch, "link", "set", lab.switch_port(host), "master", "br1"])?;
        }
        let (near_tap, far_tap) = run_in(switch, || Ok::<_, std::io::Error>((open_tap("wan0")?, open_tap("wan1")?)))
            .and_then(|r| r)
            .map_err(|e| LabError::Unavailable(format!("cannot make TAP devices in the switch namespace: {e}")))?;
        for (tap, bridge) in [("wan0", "br0"), ("wan1", "br1")] {
            crate::netns::ip(&["-n", switch, "link", "set", tap, "master", bridge, "up"])?;
        }
        let (near_tap, far_tap) = (Arc::new(near_tap), Arc::new(far_tap));
        let stop = Arc::new(AtomicBool::new(false));
        let counters = [Arc::new(Counters::default()), Arc::new(Counters::default())];
        let mut threads = Vec::new();
        for (i, (from, to)) in [(&near_tap, &far_tap), (&far_tap, &near_tap)].into_iter().enumerate() {
            let rng = ChaCha8Rng::seed_from_u64(impairment.seed.wrapping_add(i as u64));
            let (tx, rx) = mpsc::channel();
            let queued = Arc::new(AtomicUsize::new(0));
            let direction = Direction { impairment, counters: counters[i].clone(), queued, stop: stop.clone() };
            let (reader, writer) = (direction.clone(), direction);
            let (from, to) = (from.clone(), to.clone());
            threads.push(std::thread::spawn(move || reader.read(&from, rng, &tx)));
            threads.push(std::thread::spawn(move || writer.write(&to, &rx)));
        }
        Ok(WanLink { impairment, stop, threads, counters })
    }

    /// The impairment it applies.
    #[must_use]
    pub fn impairment(&self) -> Impairment {
        self.impairment
    }

    /// What each direction did so far: `[near → far, far → near]`.
    #[must_use]
    pub fn stats(&self) -> [DirectionStats; 2] {
        [self.counters[0].snapshot(), self.counters[1].snapshot()]
    }
}

impl Drop for WanLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// One direction's shared state (the reader and the writer each hold a copy).
#[derive(Clone)]
struct Direction {
    impairment: Impairment,
    counters: Arc<Counters>,
    queued: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
}

impl Direction {
    /// Reads frames until stopped; drops, stamps and queues them.
    fn read(&self, tap: &File, mut rng: ChaCha8Rng, tx: &mpsc::Sender<(Instant, Vec<u8>)>) {
        let mut buf = vec![0u8; FRAME_BYTES];
        let mut last_release = Instant::now();
        let Impairment { delay, jitter, loss, .. } = self.impairment;
        while !self.stop.load(Ordering::Relaxed) {
            // The descriptor is non-blocking: read while frames are there, else wait in poll.
            let n = match (&*tap).read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if let Err(e) = readable(tap.as_raw_fd(), POLL_MS) {
                        eprintln!("wan link: poll failed, the link is down: {e}");
                        return;
                    }
                    continue;
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    eprintln!("wan link: reading a frame failed, the link is down: {e}");
                    return;
                }
            };
            let received = Instant::now();
            self.counters.frames.fetch_add(1, Ordering::Relaxed);
            // Both draws on every frame, so a seed gives the same decisions for the same frames.
            let dropped = rng.random_bool(loss);
            let offset = rng.random_range(-1.0f64..=1.0) * jitter.as_secs_f64();
            if dropped {
                self.counters.lost.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if self.queued.load(Ordering::Relaxed) >= QUEUE_FRAMES {
                self.counters.overflowed.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            // Without jitter exactly `delay` (a round trip through f64 could shave a nanosecond).
            let wait =
                if jitter.is_zero() { delay } else { Duration::from_secs_f64((delay.as_secs_f64() + offset).max(0.0)) };
            last_release = (received + wait).max(last_release);
            self.queued.fetch_add(1, Ordering::Relaxed);
            if tx.send((last_release, buf[..n].to_vec())).is_err() {
                return;
            }
        }
    }

    /// Writes each queued frame at its release time until the reader is gone.
    fn write(&self, tap: &File, rx: &mpsc::Receiver<(Instant, Vec<u8>)>) {
        loop {
            let (release, frame) = match rx.recv_timeout(Duration::from_millis(POLL_MS as u64)) {
                Ok(item) => item,
                Err(mpsc::RecvTimeoutError::Timeout) if !self.stop.load(Ordering::Relaxed) => continue,
                Err(_) => return,
            };
            self.queued.fetch_sub(1, Ordering::Relaxed);
            let now = Instant::now();
            if release > now {
                std::thread::sleep(release - now);
            }
            if self.stop.load(Ordering::Relaxed) {
                return;
            }
            // A frame the device refuses (e.g. while its bridge port is down) is lost, as on a
            // cable; nothing to retry.
            if let Ok(n) = (&*tap).write(&frame)
                && n == frame.len()
            {
                self.counters.delivered.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Runs `f` on a new thread inside network namespace `namespace` (a name under `/run/netns`, as
/// `ip netns add` makes) and returns its result; sockets it creates stay in that namespace
/// whichever thread uses them later. A panic in `f` is resumed here.
///
/// # Errors
///
/// When the namespace cannot be opened or entered (no such namespace, no CAP_SYS_ADMIN).
pub fn run_in<T: Send>(namespace: &str, f: impl FnOnce() -> T + Send) -> std::io::Result<T> {
    let ns = File::open(Path::new("/run/netns").join(namespace))?;
    std::thread::scope(|scope| {
        let thread = scope.spawn(|| {
            // SAFETY: `setns` only changes the calling thread's network namespace (this thread
            // of ours, which ends with the scope); the descriptor is valid for the call.
            if unsafe { libc::setns(ns.as_raw_fd(), libc::CLONE_NEWNET) } != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(f())
        });
        thread.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}

/// Opens `/dev/net/tun` as a new TAP device `name` of the calling thread's namespace (frames
/// without a packet-info header, non-blocking). Closing the file deletes the device.
fn open_tap(name: &str) -> std::io::Result<File> {
    use std::os::unix::fs::OpenOptionsExt as _;
    let file = File::options().read(true).write(true).custom_flags(libc::O_NONBLOCK).open("/dev/net/tun")?;
    if name.len() >= libc::IFNAMSIZ || !name.is_ascii() {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("bad device name {name}")));
    }
    // SAFETY: `ifreq` is plain data (a name array and a union of integers, arrays and a
    // pointer), for which all zero bytes are a valid value.
    let mut request: libc::ifreq = unsafe { std::mem::zeroed() };
    for (dst, src) in request.ifr_name.iter_mut().zip(name.bytes()) {
        *dst = src as libc::c_char;
    }
    request.ifr_ifru.ifru_flags = (libc::IFF_TAP | libc::IFF_NO_PI) as libc::c_short;
    // SAFETY: TUNSETIFF reads and writes one `ifreq`, which `request` is, on a descriptor we own.
    if unsafe { libc::ioctl(file.as_raw_fd(), libc::TUNSETIFF, &mut request) } < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(file)
}

/// Whether `fd` has something to read within `timeout_ms`.
fn readable(fd: RawFd, timeout_ms: i32) -> std::io::Result<bool> {
    let mut poll = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid `pollfd` and a count of 1.
    match unsafe { libc::poll(&mut poll, 1, timeout_ms) } {
        0 => Ok(false),
        n if n > 0 => {
            if poll.revents & (libc::POLLERR | libc::POLLNVAL) != 0 {
                return Err(std::io::Error::other(format!("poll revents {:#x}", poll.revents)));
            }
            Ok(true)
        }
        _ => {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted { Ok(false) } else { Err(e) }
        }
    }
}
