//! The ball camera over Zenoh: a camera node publishes the ball's position on the plate, the
//! bridge subscribes and takes only fresh readings.
//!
//! **Message.** Key `grl/robot/<robot>/ball` (see [`ball_key`]), payload JSON (encoding
//! `application/json`):
//!
//! ```json
//! {"x": 0.0312, "y": -0.0045, "stamp_ns": 1765800000123456789, "seq": 42}
//! ```
//!
//! `x`, `y`: the ball centre in metres in the plate frame (the tool frame's x and y axes, the
//! hole at the origin); `stamp_ns`: when the image was taken, nanoseconds since the UNIX epoch
//! (the camera's and the bridge's clocks must agree — NTP/PTP on a real cell); `seq`: a counter
//! that increases with every reading. Any camera node that publishes this works (a Python
//! OpenCV script needs `zenoh.open(...).declare_publisher(key).put(json.dumps(...))`).
//!
//! **Freshness.** [`Camera::fresh_after`] returns the first reading taken at or after a given
//! time — after a motion has ended and the ball has settled — or [`CameraError::Stale`] when
//! none comes within the timeout. An old reading is never reused: a camera that stopped, a
//! frozen image pipeline or a lost link is an error, and the bridge stops the episode.

use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tokio::sync::watch;
use zenoh::bytes::Encoding;

/// Largest coordinate accepted (m): a reading beyond is not a ball on a plate.
pub const MAX_COORDINATE_M: f64 = 10.0;

/// The key of robot `robot`'s ball camera.
#[must_use]
pub fn ball_key(robot: &str) -> String {
    format!("grl/robot/{robot}/ball")
}

/// One camera reading (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BallReading {
    /// Ball centre, plate x (m).
    pub x: f64,
    /// Ball centre, plate y (m).
    pub y: f64,
    /// Capture time, ns since the UNIX epoch.
    pub stamp_ns: u64,
    /// Increasing counter.
    pub seq: u64,
}

/// What is wrong with the camera.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A payload that is not a reading.
    #[error("camera payload is not a ball reading: {0}")]
    Malformed(String),
    /// No reading taken after the time asked for arrived in time.
    #[error("no fresh ball reading within {waited:?} (last one {})", match last_age { Some(a) => format!("{a:?} old"), None => "never".to_string() })]
    Stale {
        /// How long it waited.
        waited: Duration,
        /// How old the last reading was, if any came.
        last_age: Option<Duration>,
    },
    /// Zenoh could not open or subscribe.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl BallReading {
    /// Parses and checks a payload: finite coordinates within [`MAX_COORDINATE_M`].
    ///
    /// # Errors
    /// [`CameraError::Malformed`].
    pub fn parse(bytes: &[u8]) -> Result<BallReading, CameraError> {
        let r: BallReading = serde_json::from_slice(bytes).map_err(|e| CameraError::Malformed(e.to_string()))?;
        if !(r.x.is_finite() && r.y.is_finite()) {
            return Err(CameraError::Malformed("x or y is not finite".into()));
        }
        if r.x.abs() > MAX_COORDINATE_M || r.y.abs() > MAX_COORDINATE_M {
            return Err(CameraError::Malformed(format!("({}, {}) is beyond {MAX_COORDINATE_M} m", r.x, r.y)));
        }
        Ok(r)
    }

    /// The JSON payload.
    #[must_use]
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// The capture time.
    #[must_use]
    pub fn time(&self) -> SystemTime {
        UNIX_EPOCH + Duration::from_nanos(self.stamp_ns)
    }
}

/// Nanoseconds since the UNIX epoch now.
#[must_use]
pub fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)).unwrap_or(0)
}

/// A subscription to a ball camera.
#[derive(Debug)]
pub struct Camera {
    latest: watch::Receiver<Option<BallReading>>,
    malformed: Arc<AtomicU64>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Camera {
    /// Subscribes to `key` on `session`.
    ///
    /// # Errors
    /// [`CameraError::Zenoh`].
    pub async fn subscribe(session: &zenoh::Session, key: &str) -> Result<Camera, CameraError> {
        let (tx, latest) = watch::channel(None);
        let malformed = Arc::new(AtomicU64::new(0));
        let bad = Arc::clone(&malformed);
        let subscriber = session
            .declare_subscriber(key.to_string())
            .callback(move |sample: zenoh::sample::Sample| {
                match BallReading::parse(&sample.payload().to_bytes()) {
                    Ok(r) => {
                        // Out-of-order samples (e.g. over two routes) never replace a newer one.
                        tx.send_if_modified(|cur: &mut Option<BallReading>| {
                            if cur.is_none_or(|c: BallReading| r.seq > c.seq || r.stamp_ns > c.stamp_ns) {
                                *cur = Some(r);
                                true
                            } else {
                                false
                            }
                        });
                    }
                    Err(e) => {
                        if bad.fetch_add(1, Ordering::Relaxed) % 100 == 0 {
                            tracing::warn!(%e, "camera reading refused");
                        }
                    }
                }
            })
            .await
            .map_err(|e| CameraError::Zenoh(format!("subscribe to {key}: {e}")))?;
        Ok(Camera { latest, malformed, _subscriber: subscriber })
    }

    /// Payloads refused so far.
    #[must_use]
    pub fn malformed(&self) -> u64 {
        self.malformed.load(Ordering::Relaxed)
    }

    /// The newest reading received, however old.
    #[must_use]
    pub fn latest(&self) -> Option<BallReading> {
        *self.latest.borrow()
    }

    /// The first reading taken at or after `after_ns`, waiting at most `timeout`.
    ///
    /// # Errors
    /// [`CameraError::Stale`].
    pub async fn fresh_after(&mut self, after_ns: u64, timeout: Duration) -> Result<BallReading, CameraError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            if let Some(r) = *self.latest.borrow_and_update()
                && r.stamp_ns >= after_ns
            {
                return Ok(r);
            }
            match tokio::time::timeout_at(deadline, self.latest.changed()).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) | Err(_) => {
                    let last_age = self.latest().map(|r| Duration::from_nanos(now_ns().saturating_sub(r.stamp_ns)));
                    return Err(CameraError::Stale { waited: timeout, last_age });
                }
            }
        }
    }
}

/// Publishes readings (the emulator's camera; a test's fake camera).
#[derive(Debug)]
pub struct CameraPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
}

impl CameraPublisher {
    /// Declares a publisher on `key`.
    ///
    /// # Errors
    /// [`CameraError::Zenoh`].
    pub async fn new(session: &zenoh::Session, key: &str) -> Result<CameraPublisher, CameraError> {
        let publisher = session
            .declare_publisher(key.to_string())
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(|e| CameraError::Zenoh(format!("publish on {key}: {e}")))?;
        Ok(CameraPublisher { publisher })
    }

    /// Publishes one reading.
    ///
    /// # Errors
    /// [`CameraError::Zenoh`].
    pub async fn put(&self, reading: &BallReading) -> Result<(), CameraError> {
        self.publisher.put(reading.to_json()).await.map_err(|e| CameraError::Zenoh(e.to_string()))
    }
}

/// A peer-mode config that listens on `listen` (e.g. `tcp/127.0.0.1:7448`) and connects to
/// `connect`, scouting off — for a camera node or the emulator that others connect to; made by
/// the project's one builder ([`grl_proto::zenoh_config::Node::peer`]).
///
/// # Errors
/// [`CameraError::Zenoh`] for a malformed endpoint, or neither endpoints to listen on nor to
/// connect to.
pub fn peer_config(listen: &[String], connect: &[String]) -> Result<zenoh::Config, CameraError> {
    grl_proto::zenoh_config::Node::peer(listen, connect).config().map_err(|e| CameraError::Zenoh(e.to_string()))
}
