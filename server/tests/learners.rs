//! Tests of the episodic learners (CMA-ES, PoWER, external) through their public interface.

use grl_server::learner::{
    Cmaes, CmaesParameters, CmaesSettings, EpisodicLearner, External, Learner, LearnerError, LearnerStatus, Power,
    PowerSettings,
};
use nalgebra::DVector;

// ---------------------------------------------------------------------------------------------
// helpers

fn sphere(x: &DVector<f64>) -> f64 {
    x.norm_squared()
}

fn rosenbrock(x: &DVector<f64>) -> f64 {
    (0..x.len() - 1).map(|i| 100.0 * (x[i + 1] - x[i] * x[i]).powi(2) + (1.0 - x[i]).powi(2)).sum()
}

/// Runs one generation with return = −f.
fn step(l: &mut impl EpisodicLearner, f: impl Fn(&DVector<f64>) -> f64) -> LearnerStatus {
    let returns: Vec<f64> = l.candidates().iter().map(|x| -f(x)).collect();
    l.tell(&returns).expect("tell")
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs())
}

fn assert_rel(name: &str, n: usize, rust: f64, pycma: f64) {
    assert!(rel_close(rust, pycma, 1e-12), "n = {n}: {name}: rust {rust:e} != pycma {pycma:e}");
}

/// Everything observable through the interface, for "unchanged" checks (NaN-safe via bits).
fn snapshot(l: &impl EpisodicLearner) -> (Vec<Vec<u64>>, Vec<u64>, String) {
    let cands = l.candidates().iter().map(|x| x.iter().map(|v| v.to_bits()).collect()).collect();
    let mean = l.mean().iter().map(|v| v.to_bits()).collect();
    let st = l.status();
    let status = format!(
        "{} {} {:x} {:x} {:x}",
        st.generation,
        st.evaluations,
        st.best_return.to_bits(),
        st.mean_return.to_bits(),
        st.sigma.to_bits()
    );
    (cands, mean, status)
}

// ---------------------------------------------------------------------------------------------
// 1. strategy parameters equal pycma's

const PYCMA: &str = include_str!("reference/pycma_params.json");

#[test]
fn cmaes_parameters_match_pycma() {
    let v: serde_json::Value = serde_json::from_str(PYCMA).unwrap();
    assert!(v["pycma_version"].is_string());
    let params = v["params"].as_array().unwrap();
    let dims: Vec<u64> = params.iter().map(|p| p["n"].as_u64().unwrap()).collect();
    assert_eq!(dims, [3, 6, 10]);
    for p in params {
        let n = p["n"].as_u64().unwrap() as usize;
        let f = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("{k}"));
        let cp = CmaesParameters::default_for(n, None).unwrap();
        assert_eq!(cp.lambda as u64, p["lambda"].as_u64().unwrap(), "n = {n}: lambda");
        assert_eq!(cp.mu as u64, p["mu"].as_u64().unwrap(), "n = {n}: mu");
        let w: Vec<f64> = p["weights"].as_array().unwrap().iter().map(|w| w.as_f64().unwrap()).collect();
        assert_eq!(cp.weights.len(), w.len(), "n = {n}: number of weights");
        for (i, (a, b)) in cp.weights.iter().zip(&w).enumerate() {
            assert_rel(&format!("w[{i}]"), n, *a, *b);
        }
        assert_rel("mueff", n, cp.mu_eff, f("mueff"));
        assert_rel("cc", n, cp.c_c, f("cc"));
        assert_rel("c1", n, cp.c_1, f("c1"));
        assert_rel("cmu", n, cp.c_mu, f("cmu"));
        assert_rel("cs", n, cp.c_sigma, f("cs"));
        assert_rel("damps", n, cp.d_sigma, f("damps"));
        assert_rel("chiN", n, cp.chi_n, f("chiN"));
        // The Rust implementation uses c_m = 1 and no mirrored sampling.
        assert_eq!(f("cmean"), 1.0, "n = {n}: cmean");
        assert_eq!(p["lam_mirr"].as_u64(), Some(0), "n = {n}: lam_mirr");
    }
}

fn json_vec(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// ‖a − b‖∞ ≤ tol · max(1, ‖b‖∞).
fn assert_close_vec(what: &str, g: usize, a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let scale = b.iter().fold(1.0_f64, |m, x| m.max(x.abs()));
    let err = a.iter().zip(b).fold(0.0_f64, |m, (x, y)| m.max((x - y).abs()));
    assert!(err <= tol * scale, "generation {g}: {what} differs from pycma by {err:e}: rust {a:?}, pycma {b:?}");
}

#[test]
fn cmaes_updates_match_pycma_trajectory() {
    // Replays pycma's own samples (CMA_active = False) and compares the state after each tell:
    // this checks the mean, path, covariance and step-size updates, not only the constants (h_σ
    // is false in generation 11 of the reference run). Agreement is ~1e-13; the tolerance is 1e-9.
    let v: serde_json::Value = serde_json::from_str(PYCMA).unwrap();
    let t = &v["trajectory"];
    let n = t["n"].as_u64().unwrap() as usize;
    let settings = CmaesSettings {
        mean0: Some(json_vec(&t["x0"])),
        sigma0: t["sigma0"].as_f64().unwrap(),
        population: None,
        seed: 0,
    };
    let mut es = Cmaes::new(n, &settings).unwrap();
    let gens = t["generations"].as_array().unwrap();
    assert!(gens.len() >= 30);
    for (g, step_ref) in gens.iter().enumerate() {
        let xs: Vec<DVector<f64>> =
            step_ref["solutions"].as_array().unwrap().iter().map(|x| DVector::from_vec(json_vec(x))).collect();
        es.replace_candidates(xs).unwrap();
        let returns: Vec<f64> = json_vec(&step_ref["f"]).iter().map(|f| -f).collect();
        es.tell(&returns).unwrap();
        let tol = 1e-9;
        assert_close_vec("mean", g, es.mean().as_slice(), &json_vec(&step_ref["mean"]), tol);
        let sigma = step_ref["sigma"].as_f64().unwrap();
        assert!(rel_close(es.sigma(), sigma, tol), "generation {g}: sigma {} != pycma {sigma}", es.sigma());
        let c: Vec<f64> = step_ref["C"].as_array().unwrap().iter().flat_map(json_vec).collect();
        // C is symmetric, so row- vs column-major does not matter.
        assert_close_vec("C", g, es.covariance().as_slice(), &c, tol);
        let (pc, ps) = es.paths();
        assert_close_vec("pc", g, pc.as_slice(), &json_vec(&step_ref["pc"]), tol);
        assert_close_vec("ps", g, ps.as_slice(), &json_vec(&step_ref["ps"]), tol);
    }
}

#[test]
fn cmaes_parameters_basic_properties() {
    for n in 1..=200 {
        let p = CmaesParameters::default_for(n, None).unwrap();
        assert_eq!(p.lambda, 4 + (3.0 * (n as f64).ln()).floor() as usize);
        assert_eq!(p.mu, p.lambda / 2);
        assert!((p.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(p.weights.windows(2).all(|w| w[0] > w[1]));
        assert!(p.c_1 + p.c_mu <= 1.0 && p.c_1 > 0.0 && p.c_mu > 0.0);
        assert!(p.c_sigma > 0.0 && p.c_sigma <= 0.5 && p.d_sigma > 1.0);
        // E‖N(0,I)‖ ≈ √n (1 − 1/(4n) + 1/(21n²)).
        let nf = n as f64;
        let approx = nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf));
        assert!((p.chi_n - approx).abs() < 0.02 / nf, "n = {n}");
    }
    let p = CmaesParameters::default_for(5, Some(40)).unwrap();
    assert_eq!((p.lambda, p.mu, p.weights.len()), (40, 20, 20));
    assert!(matches!(CmaesParameters::default_for(0, None), Err(LearnerError::InvalidSettings(_))));
    assert!(matches!(CmaesParameters::default_for(3, Some(1)), Err(LearnerError::InvalidSettings(_))));
}

// ---------------------------------------------------------------------------------------------
// 2. CMA-ES converges on sphere and Rosenbrock through ask/tell alone

/// Runs CMA-ES until some candidate has f < 1e-8 or the budget is exhausted; returns the number
/// of evaluations used, or `Err` with the best f reached.
fn minimise(f: fn(&DVector<f64>) -> f64, settings: &CmaesSettings, budget: u64) -> Result<u64, f64> {
    let mut es = Cmaes::new(10, settings).unwrap();
    loop {
        let st = step(&mut es, f);
        if -st.best_return < 1e-8 {
            return Ok(st.evaluations);
        }
        if st.evaluations >= budget {
            return Err(-st.best_return);
        }
    }
}

#[test]
fn cmaes_solves_sphere_10d() {
    let mut used = Vec::new();
    for seed in 0..5 {
        let settings = CmaesSettings { mean0: Some(vec![3.0; 10]), sigma0: 0.5, population: None, seed };
        match minimise(sphere, &settings, 10_000) {
            Ok(evals) => used.push((seed, evals)),
            Err(f) => panic!("sphere, seed {seed}: best f = {f:e} after the budget"),
        }
    }
    println!("sphere-10D evaluations to f < 1e-8 (seed, evals): {used:?}");
}

#[test]
fn cmaes_solves_rosenbrock_10d() {
    // Default CMA-ES from x0 = 0 occasionally ends in the local minimum near (−1, 1, …, 1),
    // f ≈ 3.98658: of seeds 0..100 only seed 43 does (pycma 4.6 without active CMA: 1 of 40
    // seeds). Seeds 0..5 are the first five, not a selection; if a change of the sampling makes
    // one of them fail with f ≈ 3.98658, that is this local minimum, not necessarily a bug.
    let mut used = Vec::new();
    for seed in 0..5 {
        let settings = CmaesSettings { mean0: None, sigma0: 0.5, population: None, seed };
        match minimise(rosenbrock, &settings, 40_000) {
            Ok(evals) => used.push((seed, evals)),
            Err(f) => panic!("rosenbrock, seed {seed}: best f = {f:e} after the budget"),
        }
    }
    println!("rosenbrock-10D evaluations to f < 1e-8 (seed, evals): {used:?}");
}

#[test]
fn cmaes_candidates_stable_until_tell_and_sized() {
    let mut es = Cmaes::new(4, &CmaesSettings::default()).unwrap();
    let lambda = es.parameters().lambda;
    assert_eq!(es.dim(), 4);
    assert_eq!(es.candidates().len(), lambda);
    let a = es.candidates().to_vec();
    assert_eq!(a, es.candidates());
    assert_eq!(es.status().generation, 0);
    assert_eq!(es.status().best_return, f64::NEG_INFINITY);
    assert!(es.status().mean_return.is_nan());
    assert_eq!(es.status().sigma, 0.3);
    let st = step(&mut es, sphere);
    assert_eq!((st.generation, st.evaluations), (1, lambda as u64));
    assert_ne!(a, es.candidates());
    // Different seeds give different candidates, equal seeds equal ones.
    let s1 = |seed| Cmaes::new(4, &CmaesSettings { seed, ..Default::default() }).unwrap().candidates().to_vec();
    assert_eq!(s1(7), s1(7));
    assert_ne!(s1(7), s1(8));
}

// ---------------------------------------------------------------------------------------------
// 3. checkpoint / resume is bit-identical

fn run_and_record(l: &mut Learner, f: fn(&DVector<f64>) -> f64, gens: usize) -> Vec<Vec<u64>> {
    let mut seq = Vec::new();
    for _ in 0..gens {
        for x in l.candidates() {
            seq.push(x.iter().map(|v| v.to_bits()).collect());
        }
        let returns: Vec<f64> = l.candidates().iter().map(f).collect();
        l.tell(&returns).unwrap();
    }
    seq
}

fn check_resume(mut original: Learner, f: fn(&DVector<f64>) -> f64) {
    run_and_record(&mut original, f, 20);
    let json = serde_json::to_string(&original).unwrap();
    let mut resumed: Learner = serde_json::from_str(&json).unwrap();
    // Serialising the copy again gives the same text.
    assert_eq!(serde_json::to_string(&resumed).unwrap(), json);
    assert_eq!(snapshot(&original), snapshot(&resumed));
    let a = run_and_record(&mut original, f, 20);
    let b = run_and_record(&mut resumed, f, 20);
    assert!(!a.is_empty());
    assert_eq!(a, b, "candidate sequences differ after resume");
    assert_eq!(snapshot(&original), snapshot(&resumed));
}

#[test]
fn cmaes_checkpoint_resume_bit_identical() {
    let settings =
        CmaesSettings { mean0: Some(vec![0.3, -1.2, 2.0, 0.7, 0.1, -0.4]), sigma0: 0.37, population: None, seed: 42 };
    let l = Learner::Cmaes(Cmaes::new(6, &settings).unwrap());
    check_resume(l, |x| -rosenbrock(x));
}

fn gaussian_bump(x: &DVector<f64>) -> f64 {
    let target = DVector::from_vec(vec![0.8, -0.6, 0.4, -0.2, 0.5]);
    (-(x - target).norm_squared() / (2.0 * 0.5 * 0.5)).exp()
}

#[test]
fn power_checkpoint_resume_bit_identical() {
    let settings = PowerSettings { seed: 9, ..Default::default() };
    let l = Learner::Power(Power::new(5, &settings).unwrap());
    check_resume(l, gaussian_bump);
}

#[test]
fn fresh_learners_roundtrip_with_non_finite_status() {
    // Before the first tell best_return = −∞ and mean_return = NaN, which plain JSON numbers
    // cannot hold.
    let learners = [
        Learner::Cmaes(Cmaes::new(3, &CmaesSettings::default()).unwrap()),
        Learner::Power(Power::new(3, &PowerSettings::default()).unwrap()),
        Learner::External(External::new()),
    ];
    for l in learners {
        let json = serde_json::to_string(&l).unwrap();
        let back: Learner = serde_json::from_str(&json).unwrap();
        assert_eq!(snapshot(&l), snapshot(&back), "{json}");
        let st: LearnerStatus = serde_json::from_str(&serde_json::to_string(&l.status()).unwrap()).unwrap();
        assert_eq!(st.best_return, f64::NEG_INFINITY);
        assert!(st.mean_return.is_nan());
    }
    let v: serde_json::Value =
        serde_json::to_value(Learner::Power(Power::new(2, &Default::default()).unwrap())).unwrap();
    assert_eq!(v["kind"], "power");
}

#[test]
fn corrupt_checkpoint_is_an_error_not_a_panic() {
    let l = Learner::Cmaes(Cmaes::new(3, &CmaesSettings::default()).unwrap());
    let mut v = serde_json::to_value(&l).unwrap();
    v["dim"] = serde_json::json!(4);
    assert!(serde_json::from_value::<Learner>(v).is_err());
    let p = Learner::Power(Power::new(3, &PowerSettings::default()).unwrap());
    let mut v = serde_json::to_value(&p).unwrap();
    v["rollouts_per_generation"] = serde_json::json!(3);
    assert!(serde_json::from_value::<Learner>(v).is_err());
}

// ---------------------------------------------------------------------------------------------
// 4. PoWER improves on a toy episodic task

#[test]
fn power_improves_mean_return_on_average() {
    const SEEDS: u64 = 20;
    const GENERATIONS: usize = 60;
    const EVERY: usize = 5;
    // Allowed decrease of the across-seed mean between consecutive checkpoints.
    const TOLERANCE: f64 = 1e-3;
    let checkpoints = GENERATIONS / EVERY + 1;
    let mut curve = vec![0.0; checkpoints];
    for seed in 0..SEEDS {
        let mut p = Power::new(5, &PowerSettings { seed, ..Default::default() }).unwrap();
        curve[0] += gaussian_bump(p.mean()) / SEEDS as f64;
        for g in 1..=GENERATIONS {
            let returns: Vec<f64> = p.candidates().iter().map(gaussian_bump).collect();
            p.tell(&returns).unwrap();
            if g % EVERY == 0 {
                curve[g / EVERY] += gaussian_bump(p.mean()) / SEEDS as f64;
            }
        }
        assert!(p.memory().count() <= 10, "memory must stay bounded by n_best");
    }
    println!("PoWER mean return of mean() across seeds, every {EVERY} generations: {curve:.4?}");
    for (i, w) in curve.windows(2).enumerate() {
        assert!(w[1] >= w[0] - TOLERANCE, "mean return decreased between checkpoints {i} and {}: {curve:?}", i + 1);
    }
    // With the defaults (10 rollouts, n_best = 10, variance update) some seeds stop short of the
    // optimum (final returns 0.75..1.0; the variance shrinks faster than the mean moves), so the
    // bar is "far above the start", not "at the optimum".
    assert!(curve[0] < 0.1, "start {curve:?}");
    assert!(curve[checkpoints - 1] > 0.85, "end {curve:?}");
}

#[test]
fn power_update_matches_equations() {
    // dim 2, 3 rollouts per generation, memory of 4: check the first two updates by hand.
    let settings = PowerSettings {
        mean0: Some(vec![0.5, -0.5]),
        sigma0: 0.4,
        rollouts_per_generation: 3,
        n_best: 4,
        variance_update: true,
        min_sigma: 1e-6,
        seed: 3,
    };
    let mut p = Power::new(2, &settings).unwrap();
    let mut memory: Vec<(DVector<f64>, f64)> = Vec::new();
    for returns in [[1.0, 3.0, 0.5], [2.0, 0.0, 4.0]] {
        let mold = p.mean().clone();
        memory.extend(p.candidates().iter().cloned().zip(returns));
        memory.sort_by(|a, b| b.1.total_cmp(&a.1));
        memory.truncate(4);
        let s: f64 = memory.iter().map(|r| r.1).sum();
        let mean: DVector<f64> =
            &mold + memory.iter().map(|(t, r)| (t - &mold) * *r).fold(DVector::zeros(2), |a, b| a + b) / s;
        let var: DVector<f64> =
            memory.iter().map(|(t, r)| (t - &mold).map(|d| d * d) * *r).fold(DVector::zeros(2), |a, b| a + b) / s;
        p.tell(&returns).unwrap();
        for i in 0..2 {
            assert!(rel_close(p.mean()[i], mean[i], 1e-12), "mean {i}");
            assert!(rel_close(p.sigma()[i], var[i].sqrt(), 1e-12), "sigma {i}");
        }
        let got: Vec<f64> = p.memory().map(|(_, r)| r).collect();
        let want: Vec<f64> = memory.iter().map(|r| r.1).collect();
        assert_eq!(got, want);
        let rms = (p.sigma().norm_squared() / 2.0).sqrt();
        assert!(rel_close(p.status().sigma, rms, 1e-15));
    }
    assert_eq!(p.best().unwrap().1, 4.0);
}

#[test]
fn power_all_zero_returns_keep_mean_and_sigma_floor() {
    let mut p = Power::new(3, &PowerSettings::default()).unwrap();
    let mean0 = p.mean().clone();
    let sigma0 = p.sigma().clone();
    p.tell(&[0.0; 10]).unwrap();
    assert_eq!(p.mean(), &mean0);
    assert_eq!(p.sigma(), &sigma0);
    assert_eq!(p.status().generation, 1);
    // Only one rollout ever rewarded: the variance collapses to the floor min_sigma.
    let settings = PowerSettings { n_best: 1, min_sigma: 1e-3, ..Default::default() };
    let mut p = Power::new(3, &settings).unwrap();
    let mut r = [0.0; 10];
    r[4] = 1.0;
    let winner = p.candidates()[4].clone();
    p.tell(&r).unwrap();
    assert_eq!(p.mean(), &winner);
    // The winner's deviation from the old mean sets σ, unless below the floor.
    assert!(p.sigma().iter().all(|&s| s >= 1e-3));
    // Without variance update σ stays.
    let mut p = Power::new(3, &PowerSettings { variance_update: false, ..Default::default() }).unwrap();
    p.tell(&[1.0; 10]).unwrap();
    assert!(p.sigma().iter().all(|&s| s == 0.3));
}

// ---------------------------------------------------------------------------------------------
// 5. bad input leaves the learner unchanged; invalid settings are rejected

fn check_rejects(l: &mut impl EpisodicLearner, returns: &[f64], expected: LearnerError) {
    let before = snapshot(l);
    assert_eq!(l.tell(returns), Err(expected));
    assert_eq!(snapshot(l), before, "learner changed by a rejected tell");
}

#[test]
fn bad_returns_are_rejected_and_leave_learner_unchanged() {
    let mut es = Cmaes::new(3, &CmaesSettings::default()).unwrap();
    step(&mut es, sphere); // not at generation 0, so stats are non-trivial
    let lambda = es.candidates().len();
    check_rejects(&mut es, &vec![1.0; lambda - 1], LearnerError::ReturnCount { expected: lambda, got: lambda - 1 });
    check_rejects(&mut es, &[], LearnerError::ReturnCount { expected: lambda, got: 0 });
    let mut r = vec![1.0; lambda];
    r[2] = f64::NAN;
    check_rejects(&mut es, &r, LearnerError::NonFiniteReturn { index: 2 });
    r[2] = 0.0;
    r[lambda - 1] = f64::INFINITY;
    check_rejects(&mut es, &r, LearnerError::NonFiniteReturn { index: lambda - 1 });
    // Negative returns are fine for CMA-ES.
    assert!(es.tell(&vec![-5.0; lambda]).is_ok());

    let mut p = Power::new(4, &PowerSettings::default()).unwrap();
    p.tell(&[0.5; 10]).unwrap();
    check_rejects(&mut p, &[0.5; 11], LearnerError::ReturnCount { expected: 10, got: 11 });
    let mut r = [0.5; 10];
    r[7] = f64::NEG_INFINITY;
    check_rejects(&mut p, &r, LearnerError::NonFiniteReturn { index: 7 });
    r[7] = 0.5;
    r[3] = -0.25;
    r[8] = -1.0;
    check_rejects(&mut p, &r, LearnerError::NegativeReturn { index: 3, value: -0.25 });
    // Also through the Learner enum.
    let mut l = Learner::Power(p);
    check_rejects(&mut l, &r, LearnerError::NegativeReturn { index: 3, value: -0.25 });

    let mut e = External::new();
    e.tell(&[1.0]).unwrap();
    check_rejects(&mut e, &[1.0, f64::NAN], LearnerError::NonFiniteReturn { index: 1 });
    check_rejects(&mut e, &[], LearnerError::ReturnCount { expected: 1, got: 0 });
}

fn invalid<T: std::fmt::Debug>(r: Result<T, LearnerError>, field: &str) {
    match r {
        Err(LearnerError::InvalidSettings(msg)) => {
            assert!(msg.contains(field), "message {msg:?} does not name {field}")
        }
        other => panic!("expected InvalidSettings naming {field}, got {other:?}"),
    }
}

#[test]
fn invalid_settings_are_rejected() {
    let c = CmaesSettings::default;
    invalid(Cmaes::new(0, &c()), "dim");
    for sigma0 in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        invalid(Cmaes::new(2, &CmaesSettings { sigma0, ..c() }), "sigma0");
    }
    invalid(Cmaes::new(2, &CmaesSettings { mean0: Some(vec![1.0; 3]), ..c() }), "mean0");
    invalid(Cmaes::new(2, &CmaesSettings { mean0: Some(vec![1.0, f64::NAN]), ..c() }), "mean0");
    for population in [0, 1] {
        invalid(Cmaes::new(2, &CmaesSettings { population: Some(population), ..c() }), "population");
    }
    assert!(Cmaes::new(2, &CmaesSettings { population: Some(2), ..c() }).is_ok());

    let p = PowerSettings::default;
    invalid(Power::new(0, &p()), "dim");
    for sigma0 in [0.0, -0.1, f64::NAN] {
        invalid(Power::new(2, &PowerSettings { sigma0, ..p() }), "sigma0");
    }
    invalid(Power::new(2, &PowerSettings { mean0: Some(vec![]), ..p() }), "mean0");
    invalid(Power::new(2, &PowerSettings { rollouts_per_generation: 0, ..p() }), "rollouts_per_generation");
    invalid(Power::new(2, &PowerSettings { n_best: 0, ..p() }), "n_best");
    for min_sigma in [-1e-6, f64::NAN, f64::INFINITY] {
        invalid(Power::new(2, &PowerSettings { min_sigma, ..p() }), "min_sigma");
    }
}

#[test]
fn settings_defaults_and_serde() {
    let c = CmaesSettings::default();
    assert_eq!((c.mean0.clone(), c.sigma0, c.population), (None, 0.3, None));
    let p = PowerSettings::default();
    assert_eq!(
        (p.sigma0, p.rollouts_per_generation, p.n_best, p.variance_update, p.min_sigma),
        (0.3, 10, 10, true, 1e-6)
    );
    // Missing fields take their defaults.
    let c: CmaesSettings = serde_json::from_str(r#"{"sigma0": 0.5}"#).unwrap();
    assert_eq!(c, CmaesSettings { sigma0: 0.5, ..Default::default() });
    let p: PowerSettings = serde_json::from_str(r#"{"n_best": 3, "seed": 5}"#).unwrap();
    assert_eq!((p.n_best, p.seed, p.rollouts_per_generation), (3, 5, 10));
}

// ---------------------------------------------------------------------------------------------
// 6. External tracks statistics only

#[test]
fn external_tracks_best_mean_and_generation() {
    let mut e = Learner::External(External::new());
    assert_eq!(e.dim(), 0);
    assert!(e.candidates().is_empty());
    assert!(e.mean().is_empty());
    let st = e.tell(&[1.0, 3.0, -2.0]).unwrap();
    assert_eq!((st.generation, st.evaluations), (1, 3));
    assert_eq!(st.best_return, 3.0);
    assert!(rel_close(st.mean_return, 2.0 / 3.0, 1e-15));
    let st = e.tell(&[-1.0]).unwrap();
    assert_eq!((st.generation, st.evaluations), (2, 4));
    assert_eq!((st.best_return, st.mean_return), (3.0, -1.0));
    let st = e.tell(&[5.0, 7.0]).unwrap();
    assert_eq!((st.generation, st.evaluations), (3, 6));
    assert_eq!((st.best_return, st.mean_return), (7.0, 6.0));
    assert_eq!(e.status(), st);
    let back: Learner = serde_json::from_str(&serde_json::to_string(&e).unwrap()).unwrap();
    assert_eq!(back.status(), st);
}

// ---------------------------------------------------------------------------------------------
// failed candidates (their action could not be formed): scored by each learner's own rule

/// Candidates 1 and 4 of every generation fail.
fn failing(k: usize) -> bool {
    k == 1 || k == 4
}

/// CMA-ES ranks a failed candidate below every return, so telling `None` must equal telling a
/// return below all reported ones ("min − 1", an independent spelling of the same rule), bit
/// for bit, generation after generation.
#[test]
fn cmaes_ranks_failed_candidates_last() {
    let settings = CmaesSettings { sigma0: 0.5, seed: 11, ..CmaesSettings::default() };
    let mut with_none = Cmaes::new(4, &settings).unwrap();
    let mut with_min = Cmaes::new(4, &settings).unwrap();
    for _ in 0..15 {
        let returns: Vec<f64> = with_none.candidates().iter().map(|x| -rosenbrock(x)).collect();
        let outcomes: Vec<Option<f64>> = returns.iter().enumerate().map(|(k, &r)| (!failing(k)).then_some(r)).collect();
        let low = outcomes.iter().flatten().copied().fold(f64::INFINITY, f64::min) - 1.0;
        let substituted: Vec<f64> =
            returns.iter().enumerate().map(|(k, &r)| if failing(k) { low } else { r }).collect();
        let a = with_none.tell_outcomes(&outcomes).unwrap();
        with_min.tell(&substituted).unwrap();
        assert_eq!(snapshot(&with_none).0, snapshot(&with_min).0, "the same next candidates");
        assert_eq!(snapshot(&with_none).1, snapshot(&with_min).1, "the same mean");
        assert_eq!(with_none.sigma().to_bits(), with_min.sigma().to_bits());
        assert_eq!(with_none.covariance(), with_min.covariance());
        // Statistics leave the failed candidates out of the mean (but count them as evaluated).
        let reported: Vec<f64> = outcomes.iter().flatten().copied().collect();
        assert_eq!(a.mean_return, reported.iter().sum::<f64>() / reported.len() as f64);
    }
    assert_eq!(with_none.status().evaluations, 15 * with_none.candidates().len() as u64);
}

/// PoWER weights rollouts by their returns R ≥ 0: a failed rollout is R = 0, no weight. Its
/// mean and exploration follow exactly the run that reports 0 for the failed rollouts.
#[test]
fn power_gives_failed_rollouts_no_weight() {
    let settings = PowerSettings { sigma0: 0.4, seed: 5, n_best: 6, ..PowerSettings::default() };
    let mut with_none = Power::new(3, &settings).unwrap();
    let mut with_zero = Power::new(3, &settings).unwrap();
    for _ in 0..12 {
        let returns: Vec<f64> = with_none.candidates().iter().map(|x| (-sphere(&(x.add_scalar(-1.0)))).exp()).collect();
        let outcomes: Vec<Option<f64>> = returns.iter().enumerate().map(|(k, &r)| (!failing(k)).then_some(r)).collect();
        let zeros: Vec<f64> = returns.iter().enumerate().map(|(k, &r)| if failing(k) { 0.0 } else { r }).collect();
        with_none.tell_outcomes(&outcomes).unwrap();
        with_zero.tell(&zeros).unwrap();
        assert_eq!(snapshot(&with_none).0, snapshot(&with_zero).0, "the same next candidates");
        assert_eq!(snapshot(&with_none).1, snapshot(&with_zero).1, "the same mean");
        assert_eq!(with_none.sigma(), with_zero.sigma());
        assert!(with_none.memory().all(|(_, r)| r > 0.0), "failed rollouts are not remembered");
    }
}

/// A generation in which every candidate failed (the first one, or a later one) leaves both
/// learners finite and sampling; a failed return is still checked for count and finiteness.
#[test]
fn a_generation_of_only_failures_keeps_the_learners_finite() {
    let mut c = Cmaes::new(3, &CmaesSettings { sigma0: 0.3, seed: 1, ..CmaesSettings::default() }).unwrap();
    let mut p = Power::new(3, &PowerSettings { sigma0: 0.3, seed: 1, ..PowerSettings::default() }).unwrap();
    for g in 0..4 {
        let all_failed = g % 2 == 0;
        let oc: Vec<Option<f64>> = (0..c.candidates().len()).map(|k| (!all_failed).then_some(-(k as f64))).collect();
        let op: Vec<Option<f64>> = (0..p.candidates().len()).map(|k| (!all_failed).then_some(k as f64)).collect();
        let sc = c.tell_outcomes(&oc).unwrap();
        let sp = p.tell_outcomes(&op).unwrap();
        for l in [&c as &dyn EpisodicLearner, &p] {
            assert!(l.mean().iter().all(|x| x.is_finite()));
            assert!(l.candidates().iter().all(|x| x.iter().all(|v| v.is_finite())));
        }
        assert!(sc.sigma.is_finite() && sp.sigma.is_finite());
        assert_eq!(sc.mean_return.is_nan(), all_failed, "no return: no mean");
    }
    let n = c.candidates().len();
    let short: Vec<Option<f64>> = vec![None; n - 1];
    assert_eq!(c.tell_outcomes(&short).unwrap_err(), LearnerError::ReturnCount { expected: n, got: n - 1 });
    let mut bad = vec![None; n];
    bad[2] = Some(f64::NAN);
    assert_eq!(c.tell_outcomes(&bad).unwrap_err(), LearnerError::NonFiniteReturn { index: 2 });
    let mut neg = vec![None; p.candidates().len()];
    neg[3] = Some(-1.0);
    assert_eq!(p.tell_outcomes(&neg).unwrap_err(), LearnerError::NegativeReturn { index: 3, value: -1.0 });
}

// ---------------------------------------------------------------------------------------------
// what each learner owns: its defaults, its return rule, its memory estimate

#[test]
fn cmaes_default_population_is_pycmas_popsize() {
    // pycma's `popsize` default, 4 + int(3 * log(N)).
    for (n, lambda) in [(1, 4), (2, 6), (3, 7), (10, 10), (16, 12), (100, 17), (512, 22)] {
        assert_eq!(Cmaes::default_population(n), lambda, "n = {n}");
        assert_eq!(CmaesParameters::default_for(n, None).unwrap().lambda, lambda, "n = {n}");
    }
}

#[test]
fn memory_estimates_count_the_state_and_saturate() {
    // CMA-ES, n = 10, λ = 10: C, B and a temporary (3·100), candidates and steps (2·100), vectors (8·10).
    assert_eq!(Cmaes::memory_bytes(10, 10), 8 * (300 + 200 + 80));
    // PoWER, n = 5, λ = 10, n_best = 10: candidates 50, memory 50, mean and variances 20.
    assert_eq!(Power::memory_bytes(5, 10, 10), 8 * (50 + 50 + 20));
    assert_eq!(Cmaes::memory_bytes(usize::MAX, 2), usize::MAX);
    assert_eq!(Power::memory_bytes(usize::MAX, 1, 1), usize::MAX);
}

#[test]
fn return_rules_are_the_learners() {
    let power = Learner::from(Power::new(3, &PowerSettings::default()).unwrap());
    assert_eq!(power.check_return(0.0), Ok(()));
    assert!(matches!(power.check_return(-1e-9), Err(LearnerError::ReturnRefused { value, .. }) if value == -1e-9));
    assert_eq!(power.check_return(f64::NAN), Err(LearnerError::NonFiniteReturn { index: 0 }));
    let cmaes = Learner::from(Cmaes::new(3, &CmaesSettings::default()).unwrap());
    assert_eq!(cmaes.check_return(-1e9), Ok(()), "CMA-ES ranks returns: any finite value");
    assert_eq!(cmaes.check_return(f64::INFINITY), Err(LearnerError::NonFiniteReturn { index: 0 }));
    // The rule is the update's: a PoWER generation with a refused return is refused whole.
    let mut p = Power::new(3, &PowerSettings::default()).unwrap();
    let mut returns = vec![1.0; p.candidates().len()];
    returns[3] = -1.0;
    assert!(p.tell(&returns).is_err());
    assert!(p.check_return(returns[3]).is_err());
}
