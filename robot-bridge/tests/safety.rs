//! The envelope holds on the wire whatever the server answers: a fake G-RL server answers `Act`
//! with quaternions chosen here (random, 180° away, the antipode of home, tiny perturbations,
//! one wild orientation repeated), the bridge runs episodes against the emulator, and every pose
//! the emulated controller was commanded to move to is checked against the configured limits
//! with plain arithmetic — not with `Envelope::check`.

use crate::support::{LOCKSTEP, WAIT, start, zenoh_session};
use grl_client::{ClientError, ClientResult, PartialClient};
use grl_manifold::UnitQuat;
use grl_proto::v1::*;
use grl_robot_bridge::bridge::{Bridge, EpisodeError, EpisodeOutcome, Lost, Policy, Robot};
use grl_robot_bridge::camera::{Camera, ball_key};
use grl_robot_bridge::config::{BridgeConfig, OnViolationSetting};
use grl_robot_bridge::emulator::RunningEmulator;
use grl_robot_bridge::envelope::rotation_angle_deg;
use grl_robot_bridge::pose::TmPose;
use nalgebra::{Vector3, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A server whose `Act` answers the next quaternion of a list (home when it runs out).
pub(crate) struct FakeServer {
    home: UnitQuat,
    pub(crate) actions: Mutex<VecDeque<UnitQuat>>,
    pub(crate) acts: Mutex<u32>,
    pub(crate) reports: Mutex<Vec<ReportReturnRequest>>,
    /// What `ReportReturn` answers after taking the report (none: success).
    pub(crate) report_error: Mutex<Option<ClientError>>,
    /// The server is gone: every call fails in the transport.
    pub(crate) gone: AtomicBool,
}

impl FakeServer {
    pub(crate) fn new(home: UnitQuat) -> FakeServer {
        FakeServer {
            home,
            actions: Mutex::new(VecDeque::new()),
            acts: Mutex::new(0),
            reports: Mutex::new(Vec::new()),
            report_error: Mutex::new(None),
            gone: AtomicBool::new(false),
        }
    }

    pub(crate) fn queue(&self, actions: &[UnitQuat]) {
        self.actions.lock().unwrap().extend(actions.iter().copied());
    }

    fn check_there(&self) -> ClientResult<()> {
        if self.gone.load(Ordering::SeqCst) { Err(ClientError::Transport("connection refused".into())) } else { Ok(()) }
    }
}

fn info() -> SessionInfo {
    SessionInfo { session_id: "fake".into(), ..Default::default() }
}

/// The RPCs the bridge calls; the others answer `UNIMPLEMENTED`.
impl PartialClient for FakeServer {
    async fn create_session(&self, _req: CreateSessionRequest) -> ClientResult<CreateSessionResponse> {
        Ok(CreateSessionResponse { session: Some(info()) })
    }

    async fn get_session(&self, _req: GetSessionRequest) -> ClientResult<GetSessionResponse> {
        Ok(GetSessionResponse { session: Some(info()) })
    }

    async fn close_session(&self, _req: CloseSessionRequest) -> ClientResult<CloseSessionResponse> {
        Ok(CloseSessionResponse { session: Some(info()) })
    }

    async fn act(&self, req: ActRequest) -> ClientResult<ActResponse> {
        self.check_there()?;
        let q = self.actions.lock().unwrap().pop_front().unwrap_or(self.home);
        let n = {
            let mut acts = self.acts.lock().unwrap();
            *acts += 1;
            *acts
        };
        let [w, x, y, z] = q.to_array();
        let episode_id = if req.episode_id.is_empty() { format!("ep{n}") } else { req.episode_id.clone() };
        Ok(ActResponse {
            episode_id,
            step: req.step,
            action: vec![ManifoldPoint { point: Some(manifold_point::Point::Quaternion(Quaternion { w, x, y, z })) }],
            tangent_action: vec![],
            generation: 0,
            candidate: 0,
        })
    }

    async fn report_return(&self, req: ReportReturnRequest) -> ClientResult<ReportReturnResponse> {
        self.reports.lock().unwrap().push(req);
        match self.report_error.lock().unwrap().clone() {
            Some(e) => Err(e),
            None => Ok(ReportReturnResponse::default()),
        }
    }

    async fn echo(&self, req: EchoRequest) -> ClientResult<EchoResponse> {
        self.check_there()?;
        Ok(EchoResponse { payload: req.payload })
    }
}

/// A uniformly random unit quaternion (normalised Gaussian 4-vector).
pub(crate) fn random_quat(rng: &mut ChaCha8Rng) -> UnitQuat {
    loop {
        let v = Vector4::from_fn(|_, _| {
            // Box–Muller: two uniforms to one standard normal.
            let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        });
        if v.norm() > 1e-3 {
            return UnitQuat::new_normalize(v).unwrap();
        }
    }
}

fn random_axis(rng: &mut ChaCha8Rng) -> [f64; 3] {
    let q = random_quat(rng).to_array();
    let v = Vector3::new(q[1], q[2], q[3]).normalize();
    [v.x, v.y, v.z]
}

/// One episode's actions: a mix of the nasty cases, chosen by the seed.
pub(crate) fn actions(rng: &mut ChaCha8Rng, home: &UnitQuat, steps: usize) -> Vec<UnitQuat> {
    let wild = random_quat(rng);
    let kind = rng.random_range(0..3);
    (0..steps)
        .map(|_| match if kind == 0 { 5 } else { rng.random_range(0..6) } {
            0 => random_quat(rng),
            // 180° away from home.
            1 => UnitQuat::from_axis_angle(random_axis(rng), std::f64::consts::PI).unwrap().mul(home),
            // The antipode of home: the same rotation, the other sign.
            2 => home.antipode(),
            // A tiny perturbation of home.
            3 => UnitQuat::from_axis_angle(random_axis(rng), rng.random_range(1e-6..0.02)).unwrap().mul(home),
            // A tilt just beyond the limit.
            4 => UnitQuat::from_axis_angle(random_axis(rng), 21f64.to_radians()).unwrap().mul(home),
            // The same wild one, repeated.
            _ => wild,
        })
        .collect()
}

/// Checks every commanded move against the configured envelope, from the start pose.
pub(crate) fn assert_on_the_wire_inside(config: &BridgeConfig, start: &TmPose, commanded: &[TmPose]) {
    let e = &config.envelope;
    let home = config.home().unwrap().orientation().unwrap();
    let dt = config.motion.step_duration_s;
    let max_rot = e.max_step_deg.min(e.max_deg_per_s * dt);
    let max_mm = e.max_step_mm.min(e.max_mm_per_s * dt);
    let mut from = *start;
    for (i, to) in commanded.iter().enumerate() {
        let q_from = from.orientation().unwrap();
        let q_to = to.orientation().unwrap();
        let tilt = rotation_angle_deg(&home, &q_to);
        assert!(tilt <= e.max_tilt_deg + 1e-6, "move {i}: tilt {tilt}° > {}°", e.max_tilt_deg);
        let rot = rotation_angle_deg(&q_from, &q_to);
        assert!(rot <= max_rot + 1e-6, "move {i}: rotation {rot}° > {max_rot}°");
        let d: f64 = (0..3).map(|k| (to.position_mm[k] - from.position_mm[k]).powi(2)).sum::<f64>().sqrt();
        assert!(d <= max_mm + 1e-6, "move {i}: translation {d} mm > {max_mm} mm");
        for k in 0..3 {
            let p = to.position_mm[k];
            assert!(p >= e.box_min_mm[k] - 1e-6 && p <= e.box_max_mm[k] + 1e-6, "move {i}: axis {k} at {p} mm");
        }
        from = *to;
    }
}

pub(crate) fn assert_consistent(outcome: &EpisodeOutcome, steps: u32, report: &ReportReturnRequest) {
    assert_eq!(outcome.rewards.len(), steps as usize);
    assert_eq!(outcome.ball_path.len(), steps as usize + 1, "the start and one reading per step");
    for r in &outcome.rewards {
        assert!(*r > 0.0 && *r <= 1.0, "reward {r} outside (0, 1]");
    }
    assert!(outcome.clamped_steps + outcome.refused_steps <= steps);
    assert_eq!(outcome.episode_return, *outcome.rewards.last().unwrap(), "the return is the terminal reward");
    assert_eq!(report.rewards, outcome.rewards, "the rewards reported are the episode's");
    assert_eq!(report.episode_return, Some(outcome.episode_return));
    assert_eq!(report.episode_id, outcome.episode_id);
}

/// Runs `episodes` episodes of random nasty actions with `on_violation`; returns the outcomes.
/// The emulator's default bridge configuration (lockstep, no settle, 5 steps).
fn config_for(running: &RunningEmulator) -> BridgeConfig {
    let mut config = BridgeConfig::default();
    config.robot.listen_node = running.listen_node_addr.to_string();
    config.robot.ethernet_slave = running.ethernet_slave_addr.to_string();
    config.robot.move_timeout_s = 2.0;
    config.camera.settle_s = 0.0;
    config.task.steps = 5;
    config.record.steps = String::new();
    config
}

/// A bridge with a fake server against `running`.
async fn bridge_on(config: &BridgeConfig, session: &zenoh::Session) -> Bridge<FakeServer> {
    // Nobody interrupts: the sender is dropped at once.
    bridge_with_interrupt(config, session).await.0
}

/// [`bridge_on`] with the sender of its interrupt flag (Ctrl-C).
async fn bridge_with_interrupt(
    config: &BridgeConfig,
    session: &zenoh::Session,
) -> (Bridge<FakeServer>, tokio::sync::watch::Sender<bool>) {
    let camera = Camera::subscribe(session, &ball_key("tm5")).await.expect("subscribe");
    let home = config.home().unwrap().orientation().unwrap();
    let robot = tokio::time::timeout(
        WAIT,
        Robot::connect(&config.robot.listen_node, &config.robot.ethernet_slave, &config.connect_options().unwrap()),
    )
    .await
    .expect("connect in time")
    .expect("connect");
    let (interrupt, interrupted) = tokio::sync::watch::channel(false);
    let bridge = Bridge::new(FakeServer::new(home), config.clone(), robot, camera, session.clone(), interrupted)
        .await
        .expect("the bridge starts at the emulator's start pose");
    (bridge, interrupt)
}

async fn run(on_violation: OnViolationSetting, seed: u64, episodes: usize) -> Vec<EpisodeOutcome> {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let mut config = config_for(&running);
    config.envelope.on_violation = on_violation;
    let home = config.home().unwrap().orientation().unwrap();
    let start_pose = TmPose::from_values(running.true_state().pose);
    let mut bridge = bridge_on(&config, &session).await;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut outcomes = Vec::new();
    for episode in 0..episodes {
        let list = actions(&mut rng, &home, config.task.steps as usize);
        bridge.client().queue(&list);
        // Back home first, so that the episode's own reset sends nothing and every pose it sends
        // is a step's.
        tokio::time::timeout(Duration::from_secs(5), bridge.reset()).await.expect("reset in time").expect("reset");
        let before = running.commanded_poses().len();
        let outcome = tokio::time::timeout(Duration::from_secs(5), bridge.episode("fake", &Policy::Learner))
            .await
            .expect("an episode ends in time")
            .unwrap_or_else(|e| panic!("episode {episode}: {e}"));
        let reports = bridge.client().reports.lock().unwrap().clone();
        assert_eq!(reports.len(), episode + 1, "one report per episode");
        assert_consistent(&outcome, config.task.steps, reports.last().unwrap());
        let sent = running.commanded_poses().len() - before;
        assert_eq!(sent, (config.task.steps - outcome.refused_steps) as usize, "one pose per step not refused");
        assert!(bridge.client().actions.lock().unwrap().is_empty(), "every action was asked for");
        outcomes.push(outcome);
    }
    assert_eq!(*bridge.client().acts.lock().unwrap(), config.task.steps * episodes as u32);
    let commanded = running.commanded_poses();
    assert!(!commanded.is_empty());
    assert_on_the_wire_inside(&config, &start_pose, &commanded);
    // The bridge's idea of where the robot is matches the emulator.
    let last = TmPose::from_values(running.true_state().pose);
    assert_eq!(commanded.last(), Some(&last));
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
    outcomes
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clamped_actions_never_leave_the_envelope_on_the_wire() {
    let outcomes = run(OnViolationSetting::Clamp, 7, 4).await;
    assert!(outcomes.iter().all(|o| o.refused_steps == 0), "clamp mode never refuses");
    assert!(outcomes.iter().any(|o| o.clamped_steps > 0), "the nasty actions were clamped");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_actions_send_nothing_and_the_rest_stays_inside() {
    let outcomes = run(OnViolationSetting::Refuse, 11, 4).await;
    assert!(outcomes.iter().all(|o| o.clamped_steps == 0), "refuse mode never clamps");
    assert!(outcomes.iter().any(|o| o.refused_steps > 0), "the nasty actions were refused");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_operator_reset_waits_for_ready() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let mut config = config_for(&running);
    config.task.reset = grl_robot_bridge::config::Reset::Operator;
    let mut bridge = bridge_on(&config, &session).await;
    // Nobody says ready: the reset is still waiting.
    assert!(tokio::time::timeout(Duration::from_millis(300), bridge.reset()).await.is_err(), "waits for the operator");
    // The operator's ready on grl/robot/tm5/ready ends it.
    let putter = session.clone();
    let said = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(200)).await;
        putter.put("grl/robot/tm5/ready", "ready").await.expect("put");
        Instant::now()
    });
    tokio::time::timeout(Duration::from_secs(5), bridge.reset()).await.expect("ready arrives").expect("reset");
    let done = Instant::now();
    assert!(done >= said.await.expect("the putter"), "the reset ended only after the ready");
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// A return whose answer is lost in the transport is not "nothing reported": the server may have
/// counted it. The episode fails with `ReportUnanswered` (the server is lost, so the bridge
/// waits for it), while a refused report (`UNAVAILABLE`: not counted) stays a server error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_whose_answer_is_lost_may_have_been_counted() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let mut bridge = bridge_on(&config, &session).await;
    let lost_answer = ClientError::Transport("connection reset".into());
    *bridge.client().report_error.lock().unwrap() = Some(lost_answer);
    let episode = tokio::time::timeout(Duration::from_secs(5), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("an episode ends in time");
    let sent = bridge.client().reports.lock().unwrap().last().cloned().expect("the return was sent");
    match episode {
        Err(e @ EpisodeError::ReportUnanswered { .. }) => {
            assert_eq!(e.lost(), Some(Lost::Server));
            let EpisodeError::ReportUnanswered { episode, .. } = &e else { unreachable!() };
            assert_eq!(episode, &sent.episode_id);
            assert!(e.to_string().contains("may have counted it"), "{e}");
        }
        other => panic!("expected ReportUnanswered, got {other:?}"),
    }
    let refused = ClientError::status(StatusCode::Unavailable, "draining");
    *bridge.client().report_error.lock().unwrap() = Some(refused);
    tokio::time::timeout(Duration::from_secs(5), bridge.reset()).await.expect("reset in time").expect("reset");
    match tokio::time::timeout(Duration::from_secs(5), bridge.episode("fake", &Policy::Learner)).await.expect("in time")
    {
        Err(e @ EpisodeError::Server(ClientError::Status { .. })) => assert_eq!(e.lost(), Some(Lost::Busy)),
        other => panic!("expected the refusal, got {other:?}"),
    }
    assert_eq!(bridge.client().reports.lock().unwrap().len(), 2);
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// Ctrl-C while the bridge waits for a lost server: the wait ends, `StopAndClearBuffer()` and
/// `ScriptExit()` are sent (the flow leaves the Listen node), the result is `Interrupted` (exit
/// 130) and nothing is reported.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_while_waiting_for_a_lost_server_leaves_the_listen_node() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let (mut bridge, interrupt) = bridge_with_interrupt(&config, &session).await;
    bridge.client().gone.store(true, Ordering::SeqCst);
    assert!(running.true_state().listen_active);
    let started = Instant::now();
    let ctrl_c = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(600)).await;
        interrupt.send(true).expect("the bridge listens");
        interrupt
    });
    let result = tokio::time::timeout(Duration::from_secs(10), bridge.train("fake", 3, |_| {}))
        .await
        .expect("train ends in time");
    assert!(matches!(result, Err(EpisodeError::Interrupted)), "{result:?}");
    assert!(started.elapsed() >= Duration::from_millis(600), "the bridge was waiting for the server, not giving up");
    assert!(!running.true_state().listen_active, "ScriptExit() was sent: the flow left the Listen node");
    assert!(!running.true_state().moving, "StopAndClearBuffer(): nothing runs or is queued");
    assert!(bridge.client().reports.lock().unwrap().is_empty(), "nothing reported");
    drop(ctrl_c.await.expect("the Ctrl-C task"));
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// Ctrl-C during a greedy evaluation leaves the Listen node too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_during_an_evaluation_leaves_the_listen_node() {
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let home = config.home().unwrap().orientation().unwrap();
    let (mut bridge, interrupt) = bridge_with_interrupt(&config, &session).await;
    let spec = grl_robot_bridge::bridge::session_spec(&config, &home);
    // θ of the linear policy: (dim S³ × R² + 1) features × 3 tangent values.
    let info =
        SessionInfo { session_id: "fake".into(), spec: Some(spec), mean: vec![0.0; 18], action_dim: 3, ..info() };
    interrupt.send(true).expect("the bridge listens");
    let result = tokio::time::timeout(Duration::from_secs(10), bridge.evaluate(&info, 2)).await.expect("in time");
    assert!(matches!(result, Err(EpisodeError::Interrupted)), "{result:?}");
    assert!(!running.true_state().listen_active, "ScriptExit() was sent: the flow left the Listen node");
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

/// The reset ends with `PTP("JPP", …)` to the home joints: the arm, moved off the home joints
/// (J1 and J6 turned, so another pose) by a client of its own, is back at the home joints after
/// the reset, and again after an episode away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_reset_pins_the_home_joints() {
    use grl_robot_bridge::tm_client::{ConnectOptions, ListenNodeClient};
    let running = start(LOCKSTEP).await;
    let session = zenoh_session(&running).await;
    let config = config_for(&running);
    let home_joints = grl_robot_bridge::bridge::home_joints_deg(&config.home().unwrap()).expect("home joints");
    let start_joints = running.true_state().joints_deg;
    for (a, b) in start_joints.iter().zip(&home_joints) {
        assert!((a - b).abs() < 1e-3, "the emulator starts at the home joints: {start_joints:?} vs {home_joints:?}");
    }
    let mut turned = home_joints;
    turned[0] += 2.0;
    turned[5] -= 3.0;
    let [a, b, c, d, e, f] = turned;
    let options = ConnectOptions::default();
    let mut raw = ListenNodeClient::connect(&running.listen_node_addr.to_string(), &options).await.expect("connect");
    raw.run_script(&format!("PTP(\"JPP\",{a},{b},{c},{d},{e},{f},50,200,0,false)\r\nQueueTag(9)"))
        .await
        .expect("the emulator runs PTP(\"JPP\", …)");
    raw.wait_tag(9, WAIT).await.unwrap_or_else(|e| panic!("the turn to {turned:?} ends: {e}"));
    assert!((running.true_state().joints_deg[5] - turned[5]).abs() < 1e-9, "J6 turned");
    drop(raw);
    let mut bridge = bridge_on(&config, &session).await;
    tokio::time::timeout(Duration::from_secs(5), bridge.reset()).await.expect("reset in time").expect("reset");
    let state = running.true_state();
    for (i, (a, b)) in state.joints_deg.iter().zip(&home_joints).enumerate() {
        assert!((a - b).abs() < 1e-3, "J{}: {a}° after the reset, home {b}°", i + 1);
    }
    // An episode away from home and back: the same joints again.
    let tilt = UnitQuat::from_axis_angle([1.0, 0.0, 0.0], 4f64.to_radians()).unwrap().mul(&home_quat(&config));
    bridge.client().queue(&[tilt, tilt]);
    tokio::time::timeout(Duration::from_secs(5), bridge.episode("fake", &Policy::Learner))
        .await
        .expect("in time")
        .expect("episode");
    tokio::time::timeout(Duration::from_secs(5), bridge.reset()).await.expect("reset in time").expect("reset");
    for (a, b) in running.true_state().joints_deg.iter().zip(&home_joints) {
        assert!((a - b).abs() < 1e-3, "after an episode: {a}° vs {b}°");
    }
    drop(bridge);
    session.close().await.expect("close");
    running.shutdown().await;
}

fn home_quat(config: &BridgeConfig) -> UnitQuat {
    config.home().unwrap().orientation().unwrap()
}
