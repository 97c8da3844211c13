//! `grl ball-in-a-hole`'s arguments: the camera presets, σ₀ per method, another ball start, and
//! refused values (the runs themselves need the emulator and are the experiment of record).

use clap::Parser;
use grl_experiments::ball::BallArgs;
use grl_robot_bridge::config::Method;
use grl_robot_bridge::emulator::CameraSim;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: BallArgs,
}

fn settings(args: &[&str]) -> anyhow::Result<grl_experiments::ball::BallSettings> {
    let cli = Cli::try_parse_from(std::iter::once("grl").chain(args.iter().copied()))?;
    cli.args.settings()
}

#[test]
fn the_realistic_camera_is_the_default_and_clean_is_todays() {
    let s = settings(&[]).expect("defaults");
    assert_eq!((s.camera, s.camera_name.as_str()), (CameraSim::realistic(), "realistic"));
    let s = settings(&["--camera", "clean"]).expect("clean");
    assert_eq!((s.camera, s.camera_name.as_str()), (CameraSim::clean(), "clean"));
    assert!(settings(&["--camera", "blurry"]).is_err());
}

#[test]
fn sigma0_is_set_per_method_and_the_ball_start_moves() {
    let s = settings(&["--sigma0", "0.03", "--sigma0-gpp", "0.01", "--ball-start=-0.05,0.04"]).expect("parse");
    assert_eq!(s.sigma0(Method::Grl), 0.03);
    assert_eq!(s.sigma0(Method::Gpp), 0.01);
    assert_eq!(s.bridge.task.ball_start_m, [-0.05, 0.04]);
    let s = settings(&["--ball-start", "-0.05", "0.04", "--eval-every", "25"]).expect("space form");
    assert_eq!((s.bridge.task.ball_start_m, s.eval_every), ([-0.05, 0.04], 25));
}

#[test]
fn bad_sigma0_or_ball_start_is_refused() {
    assert!(settings(&["--sigma0-grl", "-0.1"]).is_err());
    assert!(settings(&["--sigma0-gpp", "0"]).is_err());
    assert!(settings(&["--sigma0", "-1"]).is_err(), "the bridge config's check");
    assert!(settings(&["--ball-start", "0.01"]).is_err());
    assert!(settings(&["--ball-start=0.5,0.5"]).is_err(), "off the plate");
}
