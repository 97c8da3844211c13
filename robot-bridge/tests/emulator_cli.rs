//! The `tm-emulator` command line: list options in the comma form `--help` shows, negative
//! numbers included, and the space form.

use grl_robot_bridge::emulator::DEFAULT_START_POSE;
use grl_robot_bridge::emulator_cli::{Args, CountError, Parser};

fn parse(args: &[&str]) -> Result<Args, clap::Error> {
    Args::try_parse_from(std::iter::once("tm-emulator").chain(args.iter().copied()))
}

#[test]
fn the_comma_forms_of_help_parse_negative_numbers_included() {
    let a = parse(&["--start-pose", "400,-120,400,180,0,90", "--ball-start", "0.06,-0.03", "--seed", "3"]).unwrap();
    let c = a.config().unwrap();
    assert_eq!(c.start_pose.values(), [400.0, -120.0, 400.0, 180.0, 0.0, 90.0]);
    assert_eq!(c.ball_start_m, [0.06, -0.03]);
    assert_eq!(c.seed, 3, "the option after a list is still an option");
    // `=` form, also for a list that starts with a negative number.
    let a = parse(&["--start-pose=-400,120,350,-180,0,-90", "--ball-start=-0.05,0.02"]).unwrap();
    assert_eq!(a.config().unwrap().start_pose.values(), [-400.0, 120.0, 350.0, -180.0, 0.0, -90.0]);
    assert_eq!(a.config().unwrap().ball_start_m, [-0.05, 0.02]);
}

#[test]
fn the_space_forms_parse_too() {
    let a = parse(&["--start-pose", "400", "-120", "400", "180", "0", "90", "--ball-start", "-0.01", "0.02"]).unwrap();
    let c = a.config().unwrap();
    assert_eq!(c.start_pose.values(), [400.0, -120.0, 400.0, 180.0, 0.0, 90.0]);
    assert_eq!(c.ball_start_m, [-0.01, 0.02]);
}

#[test]
fn defaults_and_wrong_counts() {
    let c = parse(&[]).unwrap().config().unwrap();
    assert_eq!(c.start_pose, DEFAULT_START_POSE);
    assert_eq!(c.ball_start_m, [0.06, 0.03]);
    let short = parse(&["--start-pose", "400,-120,400"]).unwrap().config().unwrap_err();
    assert_eq!(short, CountError { option: "start-pose", expected: 6, got: 3 });
    assert!(short.to_string().contains("--start-pose takes 6 numbers, got 3"), "{short}");
    let long = parse(&["--ball-start", "1,2,3"]).unwrap().config().unwrap_err();
    assert_eq!(long, CountError { option: "ball-start", expected: 2, got: 3 });
    assert!(parse(&["--start-pose", "400,x,400,180,0,90"]).is_err(), "not a number");
    assert!(parse(&["--start-pose"]).is_err(), "no value");
}
