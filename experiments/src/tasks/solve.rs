//! Reference solutions on the tasks' manifolds: the Fréchet mean (a study centre), and the
//! least-squares answers of the Wahba problems (to check that targets are what their
//! observations say).

use super::WahbaObservation;
use grl_manifold::{Component, ComponentPoint, Manifold, UnitQuat};
use nalgebra::{Matrix3, Vector3};

/// The Fréchet (Karcher) mean `argmin_m Σᵢ d(m, xᵢ)²` by the fixed-point iteration
/// `m ← Exp_m(mean_i Log_m(xᵢ))` (Karcher 1977; Pennec 2006), from the first point — on S³
/// from the chordal mean (the leading eigenvector of Σ qᵢ qᵢᵀ, Markley et al. 2007), every qᵢ
/// taken on the hemisphere of the current m (q and −q are one rotation). At most 200 steps,
/// stopping when the step is below 1e-12. An empty list gives the identity.
#[must_use]
pub fn frechet_mean(space: &Component, points: &[ComponentPoint]) -> ComponentPoint {
    let identity = space.origin();
    if points.is_empty() {
        return identity;
    }
    let mut m = match (space, &points[0]) {
        (Component::Sphere3(_), _) => {
            let mut s = nalgebra::Matrix4::zeros();
            for p in points {
                if let ComponentPoint::Quat(q) = p {
                    s += q.as_vector() * q.as_vector().transpose();
                }
            }
            let eig = s.symmetric_eigen();
            let v = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
            UnitQuat::new_normalize(v).map_or(identity.clone(), ComponentPoint::Quat)
        }
        (_, p) => p.clone(),
    };
    let n = points.len() as f64;
    for _ in 0..200 {
        let mut sum = vec![0.0; space.dim()];
        for p in points {
            let p = match (&m, p) {
                (ComponentPoint::Quat(mq), ComponentPoint::Quat(q)) => ComponentPoint::Quat(q.to_hemisphere_of(mq)),
                _ => p.clone(),
            };
            let Ok(v) = space.log(&m, &p) else { continue };
            for (s, c) in sum.iter_mut().zip(space.to_coords(&m, &v).iter()) {
                *s += c / n;
            }
        }
        let step = sum.iter().map(|x| x * x).sum::<f64>().sqrt();
        let Ok(v) = space.from_coords(&m, &sum) else { break };
        match space.exp(&m, &v) {
            Ok(next) => m = next,
            Err(_) => break,
        }
        if step < 1e-12 {
            break;
        }
    }
    m
}

/// The least-squares rotation of Wahba's problem from vector pairs (Markley's SVD method,
/// Markley 1988): B = Σ zₖ yₖᵀ = U S Vᵀ, R = U diag(1, 1, det U det V) Vᵀ. Used to check that a
/// target is what its observations say.
#[must_use]
pub fn wahba_svd(obs: &WahbaObservation) -> Matrix3<f64> {
    let mut b = Matrix3::zeros();
    for (y, z) in obs.inputs.iter().zip(&obs.images) {
        b += z * y.transpose();
    }
    let svd = b.svd(true, true);
    let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let d = (u.determinant() * vt.determinant()).signum();
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt
}

/// The rotation matrix of a unit quaternion (columns are the rotated axes).
#[must_use]
pub fn rotation_matrix(q: &UnitQuat) -> Matrix3<f64> {
    q.to_rotation_matrix()
}

/// The least-squares stiffness from displacement/force pairs, K = F Xᵀ (X Xᵀ)⁻¹, symmetrised —
/// the SPD analogue of [`wahba_svd`].
#[must_use]
pub fn stiffness_least_squares(obs: &WahbaObservation) -> Matrix3<f64> {
    let mut fx = Matrix3::zeros();
    let mut xx = Matrix3::zeros();
    for (x, f) in obs.inputs.iter().zip(&obs.images) {
        fx += f * x.transpose();
        xx += x * x.transpose();
    }
    let k = fx * xx.try_inverse().expect("10 random displacements span R³");
    (k + k.transpose()) * 0.5
}
