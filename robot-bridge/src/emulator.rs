//! The TM5-900 emulator: the [`World`] behind the controller's two TCP ports and a Zenoh camera,
//! so that the bridge — or any TM client — runs against it as against a robot in a running
//! Listen node.
//!
//! - **Port 5890 (Listen node)**: `TMSCT` / `TMSTA` answered by [`crate::listen_node`], each
//!   connection a client of its own (script ids, PVT mode and held replies are per connection);
//!   the greeting `$TMSCT,9,0,Listen1,*4C` to the connected clients when the flow enters the
//!   node (the `enter` control) — and, with [`EmulatorConfig::greet_on_connect`], to each new
//!   connection while the flow is in the node; queue-tag pushes to every connected client;
//!   `TMSVR` here is a header error (`CPERR 03`).
//! - **Port 5891 (Ethernet Slave)**: `TMSVR` reads and writes answered by
//!   [`crate::ethernet_slave`] from a [`SlaveSnapshot`] of the world (the tool pose, joints,
//!   whether the flow is in the Listen node, whether a motion fault stopped it — until `enter`);
//!   the digital outputs written are shared by every client; other headers `CPERR 03`.
//! - **Clock** ([`Clock`]): `realtime` runs motions and the ball in wall time times `time_scale`;
//!   `lockstep` runs each script's motions to their end at once and lets the ball roll a fixed
//!   dwell after each queue tag, so a run depends only on the seed and what was sent.
//! - **Camera** ([`CameraSim`]): readings of the ball ([`crate::camera`]) on
//!   `grl/robot/<robot>/ball`, with Gaussian noise of `noise_m` per axis (seeded), a latency
//!   `latency_s` and frames lost with probability `drop_rate`. In realtime, frames are taken at
//!   `rate_hz` (wall time), each lost with `drop_rate` (its `seq` is skipped), and published
//!   `latency_s` (emulated) after capture. In lockstep the world stands still between scripts,
//!   so a reading is published every [`LOCKSTEP_PUBLISH_S`] of wall time and shows what a
//!   pipeline with that latency delivers at the moment the bridge looks
//!   ([`CameraSim::lockstep_frame`]): the ball where it was `latency_s` before the world's
//!   current time, or — when that frame was lost — one frame period `1 / rate_hz` earlier per
//!   frame lost in a row (the pipeline still holds its last frame). Noise and losses are drawn
//!   once per change of the world, so whichever reading the bridge takes, the run is the same.
//! - **Control** (test and reset hooks a robot does not have), Zenoh queries on
//!   `grl/robot/<robot>/emulator/<op>`: `place` (payload `{"x":…,"y":…}`, empty = the start
//!   position) puts the ball down at rest; `camera` (`on`/`off`) starts or stops the camera;
//!   `enter` puts the flow back into the Listen node (as an operator restarting the project);
//!   `feedback` (`on`/`off`) starts or stops the ROS 2 simulator's pose publications;
//!   `state` answers the true state as JSON ([`TrueState`]).

pub mod ros2;

pub use ros2::Ros2Sim;

use crate::camera::{BallReading, CameraPublisher, ball_key, now_ns, peer_config};
use crate::codec::{Decoder, Header, Packet};
use crate::ethernet_slave::{EthernetSlave, SlaveSnapshot};
use crate::listen_node::ConnId;
use crate::messages::ProtocolError;
use crate::plate::{Plate, PlateConfig};
use crate::pose::TmPose;
use crate::world::{Events, World, WorldError};
use grl_proto::zenoh_config::resolve_port_zero;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, mpsc, watch};
use tokio::task::JoinHandle;

/// How emulated time runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Clock {
    /// Wall time × `time_scale` (1 = real time).
    Realtime {
        /// Emulated seconds per wall second.
        time_scale: f64,
    },
    /// Each script's motions run to their end at once; the ball rolls `dwell_s` after each tag.
    Lockstep {
        /// Emulated seconds the ball rolls after a tag before it completes.
        dwell_s: f64,
    },
}

/// The camera's behaviour (module docs: how each clock uses it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSim {
    /// Frames per second: wall time in realtime; in lockstep, the frame period `1 / rate_hz`
    /// (emulated) by which a lost frame leaves an older one.
    pub rate_hz: f64,
    /// Standard deviation of the position noise per axis (m).
    pub noise_m: f64,
    /// Capture-to-delivery delay in emulated seconds (realtime: to publication; lockstep: the
    /// age of the ball position shown).
    pub latency_s: f64,
    /// Probability that a frame is lost, independently per frame, in `[0, 0.5]`.
    pub drop_rate: f64,
}

/// Wall seconds between two publications of the lockstep camera.
pub const LOCKSTEP_PUBLISH_S: f64 = 0.005;
/// Most frames lost in a row in lockstep (a camera losing more is a stopped camera; with
/// `drop_rate ≤ 0.5` this happens at most once in `2¹⁰` looks).
pub const MAX_DROPS_IN_A_ROW: u32 = 10;

impl Default for CameraSim {
    /// The emulator's historical camera (50 Hz, 1 mm, 30 ms in realtime, no losses).
    fn default() -> Self {
        CameraSim { rate_hz: 50.0, noise_m: 0.001, latency_s: 0.03, drop_rate: 0.0 }
    }
}

/// What the lockstep camera shows at one look ([`CameraSim::lockstep_frame`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LockstepFrame {
    /// How long before the world's current time the frame shown was taken (s):
    /// `latency_s + dropped / rate_hz`.
    pub age_s: f64,
    /// Frames lost in a row before the one shown.
    pub dropped: u32,
    /// The noise added to the true position (m).
    pub noise_m: [f64; 2],
}

impl CameraSim {
    /// A clean camera: 1 mm of noise, no latency, no losses (the ball-in-a-hole experiment's
    /// camera before the vision model; 200 frames per second).
    #[must_use]
    pub const fn clean() -> CameraSim {
        CameraSim { rate_hz: 200.0, noise_m: 0.001, latency_s: 0.0, drop_rate: 0.0 }
    }

    /// A reasoned default for a vision system as the paper's (not a measurement): a 30 fps USB
    /// camera with a detection pipeline — 3 mm of noise per axis (a few pixels on a plate
    /// about 0.3 m wide seen at 640 px), 2 frames (≈ 67 ms) from exposure to the estimate
    /// (exposure, USB transfer, detection), 3 % of the frames lost (detection failures, USB
    /// hiccups). See docs/robot-bridge.md.
    #[must_use]
    pub const fn realistic() -> CameraSim {
        CameraSim { rate_hz: 30.0, noise_m: 0.003, latency_s: 2.0 / 30.0, drop_rate: 0.03 }
    }

    /// The longest age a lockstep frame can have: `latency_s + MAX_DROPS_IN_A_ROW / rate_hz`.
    #[must_use]
    pub fn max_age_s(&self) -> f64 {
        self.latency_s + f64::from(MAX_DROPS_IN_A_ROW) / self.rate_hz
    }

    /// Checks the settings: `rate_hz ∈ (0, 1000]`, `noise_m ≥ 0`, `latency_s ∈ [0, 10]`,
    /// `drop_rate ∈ [0, 0.5]`, all finite.
    ///
    /// # Errors
    /// A message naming the setting.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 1000.0) {
            return Err(format!("camera rate_hz = {}: must be in (0, 1000]", self.rate_hz));
        }
        if !(self.noise_m.is_finite() && self.noise_m >= 0.0) {
            return Err(format!("camera noise_m = {}: must be finite and ≥ 0", self.noise_m));
        }
        if !(self.latency_s.is_finite() && (0.0..=10.0).contains(&self.latency_s)) {
            return Err(format!("camera latency_s = {}: must be in [0, 10]", self.latency_s));
        }
        if !(self.drop_rate.is_finite() && (0.0..=0.5).contains(&self.drop_rate)) {
            return Err(format!("camera drop_rate = {}: must be in [0, 0.5]", self.drop_rate));
        }
        Ok(())
    }

    /// The lockstep camera's look at the world's `version` (module docs): from a generator
    /// seeded by `seed` and `version`, the noise `(n_x, n_y) ~ N(0, noise_m²)` is drawn first,
    /// then, while `u < drop_rate` (`u ~ U[0, 1)`, at most [`MAX_DROPS_IN_A_ROW`] times), one
    /// more frame counts as lost. The frame shown is `latency_s + dropped / rate_hz` old, so the
    /// number lost is geometric: `P(dropped ≥ k) = drop_rate^k`.
    #[must_use]
    pub fn lockstep_frame(&self, seed: u64, version: u64) -> LockstepFrame {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ version.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let normal = rand_distr::Normal::new(0.0, self.noise_m.max(0.0))
            .unwrap_or_else(|_| rand_distr::Normal::new(0.0, 0.0).expect("zero"));
        let noise_m = [rng.sample(normal), rng.sample(normal)];
        let mut dropped = 0;
        if self.drop_rate > 0.0 {
            while dropped < MAX_DROPS_IN_A_ROW && rng.random::<f64>() < self.drop_rate {
                dropped += 1;
            }
        }
        LockstepFrame { age_s: self.latency_s + f64::from(dropped) / self.rate_hz, dropped, noise_m }
    }
}

/// Everything the emulator needs.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// The robot's name in Zenoh keys.
    pub robot: String,
    /// Listen node address, e.g. `127.0.0.1:5890` (port 0: any free port).
    pub listen_node_addr: String,
    /// Ethernet Slave address, e.g. `127.0.0.1:5891`.
    pub ethernet_slave_addr: String,
    /// The Listen node's name, sent in the greeting.
    pub node_name: String,
    /// Where the tool starts.
    pub start_pose: TmPose,
    /// How time runs.
    pub clock: Clock,
    /// The plate and ball.
    pub plate: PlateConfig,
    /// Where the ball starts and where `place` puts it by default (m, plate frame).
    pub ball_start_m: [f64; 2],
    /// The camera.
    pub camera: CameraSim,
    /// Zenoh endpoints to listen on (peer mode), e.g. `tcp/127.0.0.1:7448`.
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoints to connect to (a router), may be empty.
    pub zenoh_connect: Vec<String>,
    /// Seed of the camera noise and lost frames.
    pub seed: u64,
    /// Greet every new Listen-node connection with `0,<node>` while the flow is in the node.
    /// Off by default: the controller sends the greeting when the flow *enters* the node, and
    /// the vendor's ROS driver asks `TMSTA 00` after connecting instead of waiting for it; a
    /// driver that reads its first packet as a reply (techmanpy's status client) breaks on an
    /// unprompted greeting.
    pub greet_on_connect: bool,
    /// The ROS 2 arm simulator ([`ros2`]): the arm also behind ROS 2 topics on the Zenoh
    /// session (off: `None`).
    pub ros2: Option<Ros2Sim>,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        EmulatorConfig {
            robot: "tm5".into(),
            listen_node_addr: "127.0.0.1:5890".into(),
            ethernet_slave_addr: "127.0.0.1:5891".into(),
            node_name: "Listen1".into(),
            start_pose: DEFAULT_START_POSE,
            clock: Clock::Realtime { time_scale: 1.0 },
            plate: PlateConfig::default(),
            ball_start_m: [0.06, 0.03],
            camera: CameraSim::default(),
            zenoh_listen: vec!["tcp/127.0.0.1:7448".into()],
            zenoh_connect: vec![],
            seed: 0,
            greet_on_connect: false,
            ros2: None,
        }
    }
}

/// The default start pose: tool pointing down (Rx = 180°) in front of the robot, mm and degrees.
pub const DEFAULT_START_POSE: TmPose = TmPose { position_mm: [400.0, -120.0, 400.0], rotation_deg: [180.0, 0.0, 90.0] };

/// Why the emulator could not start.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    /// A bad setting.
    #[error("emulator setting {0}")]
    Config(String),
    /// The world could not be built.
    #[error(transparent)]
    World(#[from] WorldError),
    /// A port could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: String,
        /// Why.
        source: std::io::Error,
    },
    /// Zenoh could not open or declare.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// The true state (the `state` control query; for tests and figures).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueState {
    /// Emulated seconds.
    pub time_s: f64,
    /// Ball position (m, plate frame).
    pub ball: [f64; 2],
    /// Ball velocity (m/s).
    pub velocity: [f64; 2],
    /// Whether the ball is in the hole.
    pub in_hole: bool,
    /// The tool pose (mm, degrees).
    pub pose: [f64; 6],
    /// Joint angles (degrees).
    pub joints_deg: [f64; 6],
    /// Whether the flow is in the Listen node.
    pub listen_active: bool,
    /// Motions running or queued.
    pub moving: bool,
}

struct Shared {
    world: Mutex<World>,
    pushes: broadcast::Sender<Packet>,
    /// Where each Listen-node connection takes the replies of its held scripts.
    replies: Mutex<HashMap<ConnId, mpsc::Sender<Packet>>>,
    next_conn: AtomicU64,
    greet_on_connect: bool,
    camera_on: AtomicBool,
    /// The ROS 2 simulator publishes the arm's pose and joints.
    feedback_on: AtomicBool,
    clock: Clock,
    ball_start_m: [f64; 2],
    /// The Ethernet Slave's own state (the digital outputs written to it).
    slave: Mutex<EthernetSlave>,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, World> {
        self.world.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn publish(&self, events: Events) {
        for f in events.faults {
            tracing::error!(pose = ?f.pose.values(), why = %f.why, "motion fault: the project stops (left the Listen node)");
        }
        for p in events.pushes {
            let _ = self.pushes.send(p);
        }
        if events.replies.is_empty() {
            return;
        }
        let replies = self.replies.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        for (conn, p) in events.replies {
            match replies.get(&conn) {
                Some(tx) => {
                    if tx.try_send(p).is_err() {
                        tracing::warn!(conn, "a client's replies are not read: one dropped");
                    }
                }
                None => tracing::debug!(conn, "the client of a held script has left: its reply is dropped"),
            }
        }
    }

    /// The Ethernet Slave's answer to one `TMSVR` packet, from the world as it is now.
    fn slave_answer(&self, p: &Packet) -> Packet {
        let robot = {
            let w = self.lock();
            SlaveSnapshot {
                tool_pose: *w.node.pose(),
                joints_deg: w.joints().map(f64::to_degrees).into(),
                project_running: w.node.is_active(),
                paused: w.node.is_paused(),
                faulted: w.node.is_faulted(),
                time_s: w.time_s(),
            }
        };
        self.slave.lock().unwrap_or_else(std::sync::PoisonError::into_inner).answer(p, &robot)
    }

    fn true_state(&self) -> TrueState {
        let w = self.lock();
        let b = w.plate.state();
        TrueState {
            time_s: w.time_s(),
            ball: [b.position_m.x, b.position_m.y],
            velocity: [b.velocity_m_s.x, b.velocity_m_s.y],
            in_hole: b.in_hole,
            pose: w.node.pose().values(),
            joints_deg: w.joints().map(f64::to_degrees).into(),
            listen_active: w.node.is_active(),
            moving: w.is_moving(),
        }
    }
}

/// A running emulator; dropping it without [`RunningEmulator::shutdown`] leaves its tasks to
/// the runtime.
pub struct RunningEmulator {
    /// The Listen node's bound address.
    pub listen_node_addr: SocketAddr,
    /// The Ethernet Slave's bound address.
    pub ethernet_slave_addr: SocketAddr,
    /// The Zenoh endpoints it listens on (ports resolved).
    pub zenoh_locators: Vec<String>,
    shared: Arc<Shared>,
    stop: watch::Sender<bool>,
    tasks: Vec<JoinHandle<()>>,
    session: zenoh::Session,
}

impl std::fmt::Debug for RunningEmulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunningEmulator")
            .field("listen_node_addr", &self.listen_node_addr)
            .field("ethernet_slave_addr", &self.ethernet_slave_addr)
            .field("zenoh_locators", &self.zenoh_locators)
            .finish_non_exhaustive()
    }
}

impl RunningEmulator {
    /// The true state now.
    #[must_use]
    pub fn true_state(&self) -> TrueState {
        self.shared.true_state()
    }

    /// Every pose the controller was commanded to move to, oldest first — what the robot was
    /// sent, for tests and audits (see [`World::commanded`]).
    #[must_use]
    pub fn commanded_poses(&self) -> Vec<TmPose> {
        self.shared.lock().commanded().to_vec()
    }

    /// Stops serving and closes the Zenoh session.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        for t in self.tasks {
            t.abort();
            let _ = t.await;
        }
        let _ = self.session.close().await;
    }
}

/// Starts the emulator (needs a multi-threaded tokio runtime).
///
/// # Errors
/// [`EmulatorError`] for a bad setting, an unreachable start pose, a port in use, or Zenoh.
pub async fn start(config: EmulatorConfig) -> Result<RunningEmulator, EmulatorError> {
    match config.clock {
        Clock::Realtime { time_scale } if !(time_scale.is_finite() && time_scale > 0.0 && time_scale <= 1000.0) => {
            return Err(EmulatorError::Config(format!("time_scale = {time_scale}: must be in (0, 1000]")));
        }
        Clock::Lockstep { dwell_s } if !(dwell_s.is_finite() && (0.0..=60.0).contains(&dwell_s)) => {
            return Err(EmulatorError::Config(format!("dwell_s = {dwell_s}: must be in [0, 60]")));
        }
        _ => {}
    }
    let cam = config.camera;
    cam.validate().map_err(EmulatorError::Config)?;
    let plate = Plate::new(config.plate.clone(), Vector2::from(config.ball_start_m)).map_err(WorldError::Plate)?;
    let mut world = World::new(&config.node_name, config.start_pose, plate)?;
    if matches!(config.clock, Clock::Lockstep { .. }) && (cam.latency_s > 0.0 || cam.drop_rate > 0.0) {
        // Twice the oldest frame the camera can show: the history never runs short.
        world.keep_ball_history(2.0 * cam.max_age_s());
    }
    let (pushes, _) = broadcast::channel(64);
    let shared = Arc::new(Shared {
        world: Mutex::new(world),
        pushes,
        replies: Mutex::new(HashMap::new()),
        next_conn: AtomicU64::new(1),
        greet_on_connect: config.greet_on_connect,
        camera_on: AtomicBool::new(true),
        feedback_on: AtomicBool::new(true),
        clock: config.clock,
        ball_start_m: config.ball_start_m,
        slave: Mutex::new(EthernetSlave::new()),
    });
    let bind = |addr: String| async move {
        TcpListener::bind(&addr).await.map_err(|source| EmulatorError::Bind { addr, source })
    };
    let listen_node = bind(config.listen_node_addr.clone()).await?;
    let slave = bind(config.ethernet_slave_addr.clone()).await?;
    let listen_node_addr = listen_node
        .local_addr()
        .map_err(|source| EmulatorError::Bind { addr: config.listen_node_addr.clone(), source })?;
    let ethernet_slave_addr = slave
        .local_addr()
        .map_err(|source| EmulatorError::Bind { addr: config.ethernet_slave_addr.clone(), source })?;

    let zenoh_locators = config
        .zenoh_listen
        .iter()
        .map(|e| resolve_port_zero(e).map_err(|e| EmulatorError::Zenoh(e.to_string())))
        .collect::<Result<Vec<_>, _>>()?;
    let zconfig =
        peer_config(&zenoh_locators, &config.zenoh_connect).map_err(|e| EmulatorError::Zenoh(e.to_string()))?;
    let session = zenoh::open(zconfig).await.map_err(|e| EmulatorError::Zenoh(e.to_string()))?;

    let (stop, stopped) = watch::channel(false);
    let mut tasks = vec![
        tokio::spawn(accept(listen_node, Port::ListenNode, Arc::clone(&shared), stopped.clone())),
        tokio::spawn(accept(slave, Port::EthernetSlave, Arc::clone(&shared), stopped.clone())),
    ];
    if let Clock::Realtime { time_scale } = config.clock {
        tasks.push(tokio::spawn(tick(Arc::clone(&shared), time_scale)));
    }
    let publisher = CameraPublisher::new(&session, &ball_key(&config.robot))
        .await
        .map_err(|e| EmulatorError::Zenoh(e.to_string()))?;
    tasks.push(tokio::spawn(camera(Arc::clone(&shared), publisher, cam, config.seed)));
    tasks.push(tokio::spawn(control(session.clone(), config.robot.clone(), Arc::clone(&shared))));
    if let Some(sim) = config.ros2.clone() {
        let more = ros2::start(session.clone(), sim, Arc::clone(&shared))
            .await
            .map_err(|e| EmulatorError::Zenoh(e.to_string()))?;
        tasks.extend(more);
    }
    tracing::info!(
        %listen_node_addr, %ethernet_slave_addr, zenoh = ?zenoh_locators, robot = %config.robot, clock = ?config.clock,
        "tm-emulator running (Listen node active)"
    );
    Ok(RunningEmulator { listen_node_addr, ethernet_slave_addr, zenoh_locators, shared, stop, tasks, session })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Port {
    ListenNode,
    EthernetSlave,
}

async fn accept(listener: TcpListener, port: Port, shared: Arc<Shared>, mut stopped: watch::Receiver<bool>) {
    loop {
        tokio::select! {
            _ = stopped.changed() => return,
            conn = listener.accept() => match conn {
                Ok((stream, peer)) => {
                    tracing::info!(%peer, ?port, "client connected");
                    let _ = stream.set_nodelay(true);
                    tokio::spawn(serve(stream, port, Arc::clone(&shared), stopped.clone()));
                }
                Err(e) => {
                    tracing::warn!(%e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
}

/// Most bytes a client may send in one script (as the codec's default bound).
const MAX_DATA: usize = crate::codec::DEFAULT_MAX_DATA_BYTES;

async fn serve(mut stream: TcpStream, port: Port, shared: Arc<Shared>, mut stopped: watch::Receiver<bool>) {
    let conn = shared.next_conn.fetch_add(1, Ordering::Relaxed);
    let mut decoder = Decoder::new(MAX_DATA);
    let mut pushes = shared.pushes.subscribe();
    let (reply_tx, mut replies) = mpsc::channel(MAX_HELD_REPLIES);
    let mut buf = vec![0u8; 8192];
    if port == Port::ListenNode {
        shared.replies.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(conn, reply_tx);
        let greeting = {
            let mut w = shared.lock();
            w.node.connect(conn);
            (shared.greet_on_connect && w.node.is_active()).then(|| w.node.greeting())
        };
        if let Some(g) = greeting
            && stream.write_all(&g.encode()).await.is_err()
        {
            leave(&shared, port, conn);
            return;
        }
    }
    loop {
        let out: Vec<u8> = tokio::select! {
            // In this order: a tag's push before the reply of the script it released (both are
            // published together).
            biased;
            _ = stopped.changed() => break,
            push = pushes.recv(), if port == Port::ListenNode => match push {
                Ok(p) => p.encode(),
                Err(broadcast::error::RecvError::Lagged(n)) => { tracing::warn!(n, "client lagged behind pushes"); continue }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            Some(reply) = replies.recv() => reply.encode(),
            read = stream.read(&mut buf) => match read {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    decoder.push(&buf[..n]);
                    let mut out = Vec::new();
                    while let Some(packet) = decoder.next_packet() {
                        for reply in answer(&shared, port, conn, packet) {
                            out.extend(reply.encode());
                        }
                    }
                    out
                }
            },
        };
        if !out.is_empty() && stream.write_all(&out).await.is_err() {
            break;
        }
    }
    leave(&shared, port, conn);
}

/// Most replies of held scripts waiting to be written to one client.
const MAX_HELD_REPLIES: usize = 256;

/// A connection closed: the node forgets it.
fn leave(shared: &Shared, port: Port, conn: ConnId) {
    if port == Port::ListenNode {
        shared.replies.lock().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&conn);
        shared.lock().node.disconnect(conn);
    }
}

/// The replies to one packet on `port` from connection `conn` (to that client); in lockstep, a
/// script's motions run at once and their pushes go to every client.
fn answer(shared: &Shared, port: Port, conn: ConnId, packet: Result<Packet, crate::codec::CodecError>) -> Vec<Packet> {
    if port == Port::EthernetSlave {
        return vec![match packet {
            Ok(p) if p.header == Header::Tmsvr => shared.slave_answer(&p),
            Ok(_) => ProtocolError::Header.to_packet(),
            Err(e) => Packet::new(Header::Cperr, e.cperr()),
        }];
    }
    if matches!(&packet, Ok(p) if p.header == Header::Tmsvr) {
        return vec![ProtocolError::Header.to_packet()];
    }
    let is_script = matches!(&packet, Ok(p) if p.header == Header::Tmsct);
    if let Ok(p) = &packet
        && is_script
    {
        // The priority commands as written, e.g. `script StopAndClearBuffer() received`.
        for word in ["StopAndClearBuffer(", "ScriptExit(", "Pause(", "Resume("] {
            if let Some(at) = p.data.find(word) {
                let call = p.data[at..].split_once(')').map_or(&p.data[at..], |(c, _)| c);
                tracing::info!(conn, "script {call}) received");
            }
        }
    }
    let (replies, mut events) = {
        let mut w = shared.lock();
        let replies = w.node.handle(conn, packet);
        let mut events = match shared.clock {
            Clock::Lockstep { dwell_s } if is_script => w.run_queue(dwell_s),
            _ => Events::default(),
        };
        // Replies of held scripts (of any client) released by this packet, e.g. by a
        // StopAndClearBuffer().
        events.replies.extend(w.node.take_outbox());
        (replies, events)
    };
    // Pushes (tags done) go to every client and held replies to their own; the caller writes
    // its reply first.
    shared.publish(std::mem::take(&mut events));
    replies
}

/// The realtime clock: advances the world every 2 ms of wall time.
async fn tick(shared: Arc<Shared>, time_scale: f64) {
    let mut interval = tokio::time::interval(Duration::from_millis(2));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last = tokio::time::Instant::now();
    loop {
        interval.tick().await;
        let now = tokio::time::Instant::now();
        let dt = (now - last).as_secs_f64() * time_scale;
        last = now;
        let events = shared.lock().advance(dt);
        shared.publish(events);
    }
}

/// The camera (module docs): in realtime, captures the ball at `rate_hz`, loses frames with
/// `drop_rate`, publishes after the latency; in lockstep, publishes every
/// [`LOCKSTEP_PUBLISH_S`] what [`CameraSim::lockstep_frame`] says the camera shows.
async fn camera(shared: Arc<Shared>, publisher: CameraPublisher, cam: CameraSim, seed: u64) {
    let period = match shared.clock {
        Clock::Lockstep { .. } => LOCKSTEP_PUBLISH_S,
        Clock::Realtime { .. } => 1.0 / cam.rate_hz,
    };
    let mut interval = tokio::time::interval(Duration::from_secs_f64(period));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut stream_rng = ChaCha8Rng::seed_from_u64(seed);
    let mut seq = 0u64;
    let mut in_flight: VecDeque<(f64, BallReading)> = VecDeque::new();
    let normal = rand_distr::Normal::new(0.0, cam.noise_m.max(0.0))
        .unwrap_or_else(|_| rand_distr::Normal::new(0.0, 0.0).expect("zero"));
    loop {
        interval.tick().await;
        if !shared.camera_on.load(Ordering::Relaxed) {
            in_flight.clear();
            continue;
        }
        seq += 1;
        let (reading, due, time_s) = {
            let w = shared.lock();
            let time_s = w.time_s();
            match shared.clock {
                Clock::Lockstep { .. } => {
                    let f = cam.lockstep_frame(seed, w.version());
                    let p = w.ball_at(time_s - f.age_s);
                    let reading = BallReading { x: p.x + f.noise_m[0], y: p.y + f.noise_m[1], stamp_ns: now_ns(), seq };
                    (Some(reading), time_s, time_s)
                }
                Clock::Realtime { .. } => {
                    let p = w.plate.state().position_m;
                    let (nx, ny) = (stream_rng.sample(normal), stream_rng.sample(normal));
                    let lost = cam.drop_rate > 0.0 && stream_rng.random::<f64>() < cam.drop_rate;
                    let reading = BallReading { x: p.x + nx, y: p.y + ny, stamp_ns: now_ns(), seq };
                    ((!lost).then_some(reading), time_s + cam.latency_s, time_s)
                }
            }
        };
        if let Some(r) = reading {
            in_flight.push_back((due, r));
        }
        while in_flight.front().is_some_and(|(due, _)| *due <= time_s) {
            if let Some((_, r)) = in_flight.pop_front()
                && let Err(e) = publisher.put(&r).await
            {
                tracing::warn!(%e, "camera publish failed");
            }
        }
    }
}

#[derive(Deserialize)]
struct Place {
    x: f64,
    y: f64,
}

/// Answers the control queries (see the module docs).
async fn control(session: zenoh::Session, robot: String, shared: Arc<Shared>) {
    let key = format!("grl/robot/{robot}/emulator/*");
    let queryable = match session.declare_queryable(key.as_str()).await {
        Ok(q) => q,
        Err(e) => {
            tracing::error!(%e, "cannot declare the emulator's control queryable");
            return;
        }
    };
    while let Ok(query) = queryable.recv_async().await {
        let op = query.key_expr().as_str().rsplit('/').next().unwrap_or_default().to_string();
        let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let result: Result<String, String> = match op.as_str() {
            "place" => {
                let at = if payload.is_empty() {
                    Ok(shared.ball_start_m)
                } else {
                    serde_json::from_slice::<Place>(&payload).map(|p| [p.x, p.y]).map_err(|e| e.to_string())
                };
                at.and_then(|[x, y]| {
                    shared.lock().place_ball(Vector2::new(x, y)).map_err(|e| e.to_string()).map(|()| "placed".into())
                })
            }
            "camera" => match payload.as_slice() {
                b"on" => {
                    shared.camera_on.store(true, Ordering::Relaxed);
                    Ok("camera on".into())
                }
                b"off" => {
                    shared.camera_on.store(false, Ordering::Relaxed);
                    Ok("camera off".into())
                }
                _ => Err("payload must be on or off".into()),
            },
            "feedback" => match payload.as_slice() {
                b"on" => {
                    shared.feedback_on.store(true, Ordering::Relaxed);
                    Ok("feedback on".into())
                }
                b"off" => {
                    shared.feedback_on.store(false, Ordering::Relaxed);
                    Ok("feedback off".into())
                }
                _ => Err("payload must be on or off".into()),
            },
            "enter" => {
                let greeting = {
                    let mut w = shared.lock();
                    w.node.enter();
                    w.node.greeting()
                };
                let _ = shared.pushes.send(greeting);
                Ok("entered the Listen node".into())
            }
            "state" => serde_json::to_string(&shared.true_state()).map_err(|e| e.to_string()),
            other => Err(format!("unknown control '{other}': place, camera, feedback, enter, state")),
        };
        let sent = match result {
            Ok(text) => query.reply(query.key_expr().clone(), text).await,
            Err(text) => query.reply_err(text).await,
        };
        if let Err(e) = sent {
            tracing::warn!(%e, "control reply failed");
        }
    }
}
