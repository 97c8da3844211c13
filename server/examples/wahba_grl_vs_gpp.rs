//! G-RL vs. normalisation (GPP) on a small quaternion Wahba problem, with CMA-ES — one training
//! run that reads top to bottom: targets → action map → policy → learner → ask / roll out / tell.
//!
//! N fixed target orientations; a one-hot policy holds one action per target (θ = N × 3 tangent
//! coordinates for G-RL, N × 4 quaternion values for GPP); one episode visits every target once
//! and earns Σₖ exp(−d(Qₖ, Q̂ₖ)), d the antipodal-aware rotation distance, so the best return is N.
//!
//! ```text
//! cargo run --release -p grl-server --example wahba_grl_vs_gpp -- [targets] [episodes] [seeds]
//! ```

use grl_manifold::{Component, ComponentPoint, Manifold, Product, Sphere3, UnitQuat};
use grl_server::learner::{Cmaes, CmaesSettings, EpisodicLearner};
use grl_server::parameterization::{ActionMap, ComponentParam, LocalBase};
use grl_server::policy::{Features, LinearPolicy, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The problem instance of one seed: `n` uniformly random target orientations.
pub fn targets(n: usize, seed: u64) -> Vec<UnitQuat> {
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
    (0..n).map(|_| Sphere3.random_point(&mut rng)).collect()
}

/// S³ actions with G-RL (P = L = identity) or GPP (normalise identity + x).
pub fn action_map(grl: bool) -> ActionMap {
    let space = Product::new(vec![Component::Sphere3(Sphere3)]);
    let param = if grl {
        ComponentParam::Grl { base: ComponentPoint::Quat(UnitQuat::identity()), local: LocalBase::Fixed }
    } else {
        ComponentParam::Gpp { base: UnitQuat::identity() }
    };
    ActionMap::new(space, vec![param]).expect("a valid S^3 parameterization")
}

/// One episode of candidate θ: one step per target.
pub fn rollout(map: &ActionMap, policy: &LinearPolicy, theta: &[f64], targets: &[UnitQuat]) -> f64 {
    let mut bases = map.start_episode();
    (0..targets.len())
        .map(|k| {
            let obs = Observation { step: k, horizon: targets.len(), ..Default::default() };
            let x = policy.act(theta, &obs).expect("θ has the policy's length");
            let a = map.map(x.as_slice(), &mut bases, None).expect("finite outputs map to actions");
            let ComponentPoint::Quat(q) = a[0] else { unreachable!("an S^3 action space") };
            (-q.antipodal_dist(&targets[k])).exp()
        })
        .sum()
}

/// A learning curve: (episodes so far, return of the mean policy) after every generation.
pub type Curve = Vec<(usize, f64)>;

/// Trains for `episodes` rollouts and returns the learning curve.
pub fn train(grl: bool, n_targets: usize, episodes: usize, seed: u64) -> Curve {
    let targets = targets(n_targets, seed);
    let map = action_map(grl);
    let policy = LinearPolicy::new(Features::OneHot { n: n_targets }, map.input_dim()).expect("valid features");
    let settings = CmaesSettings { sigma0: 0.3, seed, ..Default::default() };
    let mut learner = Cmaes::new(policy.n_params(), &settings).expect("valid settings");
    let mut curve = vec![(0, rollout(&map, &policy, learner.mean().as_slice(), &targets))];
    let mut done = 0;
    while done < episodes {
        let returns: Vec<f64> =
            learner.candidates().iter().map(|th| rollout(&map, &policy, th.as_slice(), &targets)).collect();
        done += returns.len();
        learner.tell(&returns).expect("finite returns, one per candidate");
        curve.push((done, rollout(&map, &policy, learner.mean().as_slice(), &targets)));
    }
    curve
}

/// The return of the curve at (the last generation not after) `episodes`.
pub fn at(curve: &[(usize, f64)], episodes: usize) -> f64 {
    curve.iter().take_while(|(e, _)| *e <= episodes).last().map_or(f64::NAN, |(_, r)| *r)
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len().max(2) - 1) as f64;
    (m, var.sqrt())
}

#[allow(dead_code)] // the tests include this file for its functions
fn main() {
    let args: Vec<usize> =
        std::env::args().skip(1).map(|a| a.parse().expect("numbers: targets episodes seeds")).collect();
    let (n, episodes, seeds) =
        (*args.first().unwrap_or(&10), *args.get(1).unwrap_or(&3000), *args.get(2).unwrap_or(&5));
    println!("Wahba-quat, {n} targets, CMA-ES, {seeds} seeds; return of the mean policy (max {n})");
    let curves: Vec<Vec<Curve>> =
        [true, false].iter().map(|&g| (0..seeds as u64).map(|s| train(g, n, episodes, s)).collect()).collect();
    println!("{:>9} | {:>17} | {:>17}", "episodes", "grl mean ± std", "gpp mean ± std");
    for k in 0..=10 {
        let e = episodes * k / 10;
        let cell = |g: usize| {
            let (m, s) = mean_std(&curves[g].iter().map(|c| at(c, e)).collect::<Vec<_>>());
            format!("{m:8.4} ± {s:6.4}")
        };
        println!("{e:>9} | {} | {}", cell(0), cell(1));
    }
}
