//! The paper's central claim in miniature, with no network: CMA-ES learning N = 4 fixed target
//! orientations with a one-hot policy (one quaternion per target, return Σ exp(−d)) reaches a
//! higher return with the G-RL parameterization than with normalisation (GPP), over 5 seeds and
//! the same budget of episodes.
//!
//! It also reads as the executable spec of one training run: targets → action map → policy →
//! learner → ask / roll out / tell.

use grl_manifold::{Component, ComponentPoint, Manifold, Product, Sphere3, UnitQuat};
use grl_server::learner::{Cmaes, CmaesSettings, EpisodicLearner};
use grl_server::parameterization::{ActionMap, ComponentParam, LocalBase};
use grl_server::policy::{Features, LinearPolicy, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const TARGETS: usize = 4;
const SEEDS: u64 = 5;
const EPISODES: usize = 1200;

fn action_map(grl: bool) -> ActionMap {
    let space = Product::new(vec![Component::Sphere3(Sphere3)]);
    let param = if grl {
        ComponentParam::Grl { base: ComponentPoint::Quat(UnitQuat::identity()), local: LocalBase::Fixed }
    } else {
        ComponentParam::Gpp { base: UnitQuat::identity() }
    };
    ActionMap::new(space, vec![param]).unwrap()
}

/// One episode: one step per target; reward exp(−d(Q, Q̂)) with the antipodal-aware distance.
fn rollout(map: &ActionMap, policy: &LinearPolicy, theta: &[f64], targets: &[UnitQuat]) -> f64 {
    let mut bases = map.start_episode();
    (0..targets.len())
        .map(|k| {
            let x = policy.act(theta, &Observation { step: k, horizon: targets.len(), ..Default::default() }).unwrap();
            let a = map.map(x.as_slice(), &mut bases, None).unwrap();
            let ComponentPoint::Quat(q) = a[0] else { unreachable!() };
            (-q.antipodal_dist(&targets[k])).exp()
        })
        .sum()
}

/// Trains with a fixed episode budget and returns the return of the final mean policy.
fn train(grl: bool, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
    let targets: Vec<UnitQuat> = (0..TARGETS).map(|_| Sphere3.random_point(&mut rng)).collect();
    let map = action_map(grl);
    let policy = LinearPolicy::new(Features::OneHot { n: TARGETS }, map.input_dim()).unwrap();
    let settings = CmaesSettings { sigma0: 0.3, seed, ..Default::default() };
    let mut learner = Cmaes::new(policy.n_params(), &settings).unwrap();
    let mut episodes = 0;
    while episodes < EPISODES {
        let returns: Vec<f64> =
            learner.candidates().iter().map(|th| rollout(&map, &policy, th.as_slice(), &targets)).collect();
        episodes += returns.len();
        learner.tell(&returns).unwrap();
    }
    rollout(&map, &policy, learner.mean().as_slice(), &targets)
}

#[test]
fn grl_beats_normalisation_on_a_small_quaternion_problem() {
    let grl: Vec<f64> = (0..SEEDS).map(|s| train(true, s)).collect();
    let gpp: Vec<f64> = (0..SEEDS).map(|s| train(false, s)).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!("final return (max {TARGETS}): grl {grl:?} mean {:.4}; gpp {gpp:?} mean {:.4}", mean(&grl), mean(&gpp));
    assert!(mean(&grl) > mean(&gpp), "G-RL {:.4} did not beat GPP {:.4}", mean(&grl), mean(&gpp));
    // Both must actually learn something, or the comparison means nothing.
    let start: f64 = (0..SEEDS)
        .map(|s| {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + s);
            let targets: Vec<UnitQuat> = (0..TARGETS).map(|_| Sphere3.random_point(&mut rng)).collect();
            targets.iter().map(|t| (-t.antipodal_dist(&UnitQuat::identity())).exp()).sum::<f64>()
        })
        .sum::<f64>()
        / SEEDS as f64;
    assert!(mean(&gpp) > start && mean(&grl) > start, "no learning: start {start:.4}");
}
