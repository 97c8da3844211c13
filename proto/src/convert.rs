//! Between the wire points and spaces of [`crate::v1`] and the typed points of `grl-manifold`,
//! with validation: every failure is a message that names the field (a server turns it into
//! `INVALID_ARGUMENT`). Used by the server on every request and by clients that work with typed
//! points, so both sides convert the same way.
//!
//! Layouts: a quaternion is scalar-first `(w, x, y, z)`; an SPD matrix is its `dim × dim` entries
//! in row-major order; a Euclidean point is its values.

use crate::v1 as pb;
use grl_manifold::{Component, ComponentPoint, Euclidean, Product, Spd, SpdMatrix, SpdTransport, Sphere3, UnitQuat};
use nalgebra::DVector;

/// Largest SPD matrix size a session may use.
pub const MAX_SPD_DIM: u32 = 32;
/// Largest Euclidean component.
pub const MAX_EUCLIDEAN_DIM: u32 = 4096;
/// Most components in an action or state space.
pub const MAX_COMPONENTS: usize = 64;

/// A validation failure: what was wrong, naming the field.
pub type Invalid = String;

/// A wire point → a library point.
pub fn point_from_proto(p: &pb::ManifoldPoint, field: &str) -> Result<ComponentPoint, Invalid> {
    match &p.point {
        Some(pb::manifold_point::Point::Quaternion(q)) => {
            UnitQuat::try_new(q.w, q.x, q.y, q.z).map(ComponentPoint::Quat).map_err(|e| format!("{field}: {e}"))
        }
        Some(pb::manifold_point::Point::Spd(m)) => {
            if m.dim == 0 || m.dim > MAX_SPD_DIM {
                return Err(format!("{field}: SPD dim must be in 1..={MAX_SPD_DIM}, got {}", m.dim));
            }
            SpdMatrix::try_from_row_major(m.dim as usize, &m.entries)
                .map(ComponentPoint::Spd)
                .map_err(|e| format!("{field}: {e}"))
        }
        Some(pb::manifold_point::Point::Euclidean(v)) => {
            if let Some(i) = v.values.iter().position(|x| !x.is_finite()) {
                return Err(format!("{field}: Euclidean value #{i} is not finite"));
            }
            Ok(ComponentPoint::Vector(DVector::from_column_slice(&v.values)))
        }
        None => Err(format!("{field}: no point given")),
    }
}

/// A library point → a wire point.
#[must_use]
pub fn point_to_proto(p: &ComponentPoint) -> pb::ManifoldPoint {
    let point = match p {
        ComponentPoint::Quat(q) => {
            let [w, x, y, z] = q.to_array();
            pb::manifold_point::Point::Quaternion(pb::Quaternion { w, x, y, z })
        }
        ComponentPoint::Spd(s) => {
            let d = s.d();
            let m = s.matrix();
            let entries = (0..d * d).map(|k| m[(k / d, k % d)]).collect();
            pb::manifold_point::Point::Spd(pb::SpdMatrix { dim: d as u32, entries })
        }
        ComponentPoint::Vector(v) => pb::manifold_point::Point::Euclidean(pb::Vector { values: v.as_slice().to_vec() }),
    };
    pb::ManifoldPoint { point: Some(point) }
}

/// Several wire points (a product point), checked against `space` when given.
pub fn product_point_from_proto(
    points: &[pb::ManifoldPoint],
    field: &str,
    space: Option<&Product>,
) -> Result<Vec<ComponentPoint>, Invalid> {
    let pts = points
        .iter()
        .enumerate()
        .map(|(i, p)| point_from_proto(p, &format!("{field}[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(space) = space {
        space.check_point(&pts).map_err(|e| format!("{field}: {e}"))?;
    }
    Ok(pts)
}

/// A wire manifold → a component.
pub fn manifold_from_proto(m: Option<&pb::ManifoldSpec>, field: &str) -> Result<Component, Invalid> {
    match m.and_then(|m| m.kind.as_ref()) {
        Some(pb::manifold_spec::Kind::Sphere3(_)) => Ok(Component::Sphere3(Sphere3)),
        Some(pb::manifold_spec::Kind::Spd(s)) => {
            if s.dim == 0 || s.dim > MAX_SPD_DIM {
                return Err(format!("{field}: SPD dim must be in 1..={MAX_SPD_DIM}, got {}", s.dim));
            }
            let transport = match pb::SpdTransport::try_from(s.transport) {
                Ok(pb::SpdTransport::Parallel) => SpdTransport::Parallel,
                Ok(pb::SpdTransport::PaperIsometry) => SpdTransport::PaperIsometry,
                Err(_) => return Err(format!("{field}: unknown SPD transport {}", s.transport)),
            };
            Ok(Component::Spd(Spd::with_transport(s.dim as usize, transport)))
        }
        Some(pb::manifold_spec::Kind::Euclidean(e)) => {
            if e.dim == 0 || e.dim > MAX_EUCLIDEAN_DIM {
                return Err(format!("{field}: Euclidean dim must be in 1..={MAX_EUCLIDEAN_DIM}, got {}", e.dim));
            }
            Ok(Component::Euclidean(Euclidean::new(e.dim as usize)))
        }
        None => Err(format!("{field}: no manifold given")),
    }
}
