//! The paper's central claim in miniature, with no network: CMA-ES learning N = 4 fixed target
//! orientations with a one-hot policy (return Σ exp(−d)) ends with a higher return under G-RL
//! than under normalisation (GPP), over 5 seeds and the same budget of episodes. The training
//! run itself is the example `wahba_grl_vs_gpp`, included here so both stay one piece of code.

#[path = "../examples/wahba_grl_vs_gpp.rs"]
mod example;

use example::{at, mean_std, targets, train};
use grl_manifold::UnitQuat;

const TARGETS: usize = 4;
const SEEDS: u64 = 5;
/// Long enough for both to converge; with only ~300 episodes GPP is marginally ahead
/// (3.553 vs 3.527), which the README reports.
const EPISODES: usize = 1200;

#[test]
fn grl_beats_normalisation_on_a_small_quaternion_problem() {
    let fin = |grl: bool| (0..SEEDS).map(|s| at(&train(grl, TARGETS, EPISODES, s), EPISODES)).collect::<Vec<f64>>();
    let (grl, gpp) = (fin(true), fin(false));
    let ((mg, _), (mn, _)) = (mean_std(&grl), mean_std(&gpp));
    println!("final return (max {TARGETS}): grl {grl:?} mean {mg:.4}; gpp {gpp:?} mean {mn:.4}");
    assert!(mg > mn, "G-RL {mg:.4} did not beat GPP {mn:.4}");
    // Both must actually learn, or the comparison means nothing: the start (identity for every
    // target) is far below the end.
    let start = (0..SEEDS)
        .map(|s| targets(TARGETS, s).iter().map(|t| (-t.antipodal_dist(&UnitQuat::identity())).exp()).sum::<f64>())
        .sum::<f64>()
        / SEEDS as f64;
    assert!(mn > start + 0.5 && mg > start + 0.5, "no learning: start {start:.4}");
}
