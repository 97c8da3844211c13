//! Between the wire points and spaces of [`crate::v1`] and the typed points of `grl-manifold`,
//! with validation: every failure is an [`Invalid`] whose message names the field (a server
//! turns it into `INVALID_ARGUMENT`). Used by the server on every request and by clients that work with typed
//! points, so both sides convert the same way.
//!
//! Layouts: a quaternion is scalar-first `(w, x, y, z)`; an SPD matrix is its `dim × dim` entries
//! in row-major order; a Euclidean point is its values. Every registered manifold kind
//! (`grl_manifold::registry`) is also reachable by name — `NamedManifold { name, params }` and
//! `NamedPoint { manifold, values }` — through the kind's own registration, so a new kind needs
//! no change here.

use crate::v1 as pb;
use grl_manifold::{
    Component, ComponentPoint, Euclidean, ManifoldError, Product, Spd, SpdMatrix, SpdTransport, Sphere3, UnitQuat,
};
use nalgebra::DVector;

/// Largest Euclidean component (the Euclidean kind's limit).
pub use grl_manifold::MAX_EUCLIDEAN_DIM;
/// Largest SPD matrix size a session may use (the SPD kind's limit).
pub use grl_manifold::MAX_SPD_DIM;
/// Most components in an action or state space.
pub const MAX_COMPONENTS: usize = 64;
/// Longest kind name a named manifold or point may carry.
pub const MAX_KIND_NAME_BYTES: usize = 64;
/// Most parameters of a named manifold.
pub const MAX_KIND_PARAMS: usize = 8;

/// Why a wire value cannot be used; the message names the field (e.g. `state[0]: quaternion is
/// not unit: norm 2 (tolerance 0.000001)`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    /// A required point or manifold is absent.
    #[error("{field}: no {what} given")]
    Missing {
        /// The field, e.g. `state[1]`.
        field: String,
        /// `point` or `manifold`.
        what: &'static str,
    },
    /// A manifold size outside its limit.
    #[error("{field}: {what} dim must be in 1..={max}, got {got}")]
    Dim {
        /// The field.
        field: String,
        /// `SPD` or `Euclidean`.
        what: &'static str,
        /// The largest size allowed.
        max: u32,
        /// The size given.
        got: u32,
    },
    /// A Euclidean value that is NaN or ±∞.
    #[error("{field}: Euclidean value #{index} is not finite")]
    NotFinite {
        /// The field.
        field: String,
        /// Which value.
        index: usize,
    },
    /// An SPD transport number the proto does not define.
    #[error("{field}: unknown SPD transport {value}")]
    UnknownTransport {
        /// The field.
        field: String,
        /// The number given.
        value: i32,
    },
    /// A value the manifold rejects: a non-unit quaternion, a non-SPD matrix, a point that does not
    /// fit its component.
    #[error("{field}: {source}")]
    Manifold {
        /// The field.
        field: String,
        /// The manifold's reason.
        source: ManifoldError,
    },
    /// A spec the server cannot build from its parts (parameterization, policy, learner), with a
    /// message that names the field.
    #[error("{0}")]
    Spec(String),
}

impl From<String> for Invalid {
    fn from(message: String) -> Self {
        Invalid::Spec(message)
    }
}

impl From<&str> for Invalid {
    fn from(message: &str) -> Self {
        Invalid::Spec(message.to_string())
    }
}

fn manifold(field: &str) -> impl FnOnce(ManifoldError) -> Invalid + '_ {
    move |source| Invalid::Manifold { field: field.to_string(), source }
}

/// A wire point → a library point.
pub fn point_from_proto(p: &pb::ManifoldPoint, field: &str) -> Result<ComponentPoint, Invalid> {
    match &p.point {
        Some(pb::manifold_point::Point::Quaternion(q)) => {
            UnitQuat::try_new(q.w, q.x, q.y, q.z).map(ComponentPoint::Quat).map_err(manifold(field))
        }
        Some(pb::manifold_point::Point::Spd(m)) => {
            if m.dim == 0 || m.dim > MAX_SPD_DIM {
                return Err(Invalid::Dim { field: field.into(), what: "SPD", max: MAX_SPD_DIM, got: m.dim });
            }
            SpdMatrix::try_from_row_major(m.dim as usize, &m.entries).map(ComponentPoint::Spd).map_err(manifold(field))
        }
        Some(pb::manifold_point::Point::Euclidean(v)) => {
            if let Some(i) = v.values.iter().position(|x| !x.is_finite()) {
                return Err(Invalid::NotFinite { field: field.into(), index: i });
            }
            Ok(ComponentPoint::Vector(DVector::from_column_slice(&v.values)))
        }
        Some(pb::manifold_point::Point::Named(n)) => {
            check_kind_name(&n.manifold, field)?;
            ComponentPoint::from_named_values(&n.manifold, &n.values).map_err(manifold(field))
        }
        None => Err(Invalid::Missing { field: field.into(), what: "point" }),
    }
}

fn check_kind_name(name: &str, field: &str) -> Result<(), Invalid> {
    if name.len() > MAX_KIND_NAME_BYTES {
        return Err(Invalid::from(format!(
            "{field}: a manifold name has at most {MAX_KIND_NAME_BYTES} bytes, got {}",
            name.len()
        )));
    }
    Ok(())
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
        // Every other registered kind is self-described by name.
        #[allow(unreachable_patterns)]
        p => {
            pb::manifold_point::Point::Named(pb::NamedPoint { manifold: p.manifold_name().into(), values: p.values() })
        }
    };
    pb::ManifoldPoint { point: Some(point) }
}

/// Several wire points (a product point), checked against `space` when given.
pub fn product_point_from_proto(
    points: &[pb::ManifoldPoint],
    field: &str,
    space: Option<&Product>,
) -> Result<Vec<ComponentPoint>, Invalid> {
    if points.len() > MAX_COMPONENTS {
        return Err(Invalid::from(format!(
            "{field}: {} points exceed the limit of {MAX_COMPONENTS} components",
            points.len()
        )));
    }
    let pts = points
        .iter()
        .enumerate()
        .map(|(i, p)| point_from_proto(p, &format!("{field}[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(space) = space {
        space.check_point(&pts).map_err(manifold(field))?;
    }
    Ok(pts)
}

/// A wire manifold → a component.
pub fn manifold_from_proto(m: Option<&pb::ManifoldSpec>, field: &str) -> Result<Component, Invalid> {
    match m.and_then(|m| m.kind.as_ref()) {
        Some(pb::manifold_spec::Kind::Sphere3(_)) => Ok(Component::Sphere3(Sphere3)),
        Some(pb::manifold_spec::Kind::Spd(s)) => {
            if s.dim == 0 || s.dim > MAX_SPD_DIM {
                return Err(Invalid::Dim { field: field.into(), what: "SPD", max: MAX_SPD_DIM, got: s.dim });
            }
            let transport = match pb::SpdTransport::try_from(s.transport) {
                Ok(pb::SpdTransport::Parallel) => SpdTransport::Parallel,
                Ok(pb::SpdTransport::PaperIsometry) => SpdTransport::PaperIsometry,
                Err(_) => return Err(Invalid::UnknownTransport { field: field.into(), value: s.transport }),
            };
            Ok(Component::Spd(Spd::with_transport(s.dim as usize, transport)))
        }
        Some(pb::manifold_spec::Kind::Euclidean(e)) => {
            if e.dim == 0 || e.dim > MAX_EUCLIDEAN_DIM {
                return Err(Invalid::Dim {
                    field: field.into(),
                    what: "Euclidean",
                    max: MAX_EUCLIDEAN_DIM,
                    got: e.dim,
                });
            }
            Ok(Component::Euclidean(Euclidean::new(e.dim as usize)))
        }
        Some(pb::manifold_spec::Kind::Named(n)) => {
            check_kind_name(&n.name, field)?;
            if n.params.len() > MAX_KIND_PARAMS {
                return Err(Invalid::from(format!(
                    "{field}: a named manifold has at most {MAX_KIND_PARAMS} parameters, got {}",
                    n.params.len()
                )));
            }
            Component::from_named(&n.name, &n.params).map_err(manifold(field))
        }
        None => Err(Invalid::Missing { field: field.into(), what: "manifold" }),
    }
}

/// A component → its wire manifold: the message of its own for S³, SPD(d) and Rⁿ, a
/// [`pb::NamedManifold`] for every other kind.
#[must_use]
pub fn manifold_to_proto(c: &Component) -> pb::ManifoldSpec {
    use pb::manifold_spec::Kind;
    let kind = match c {
        Component::Sphere3(_) => Kind::Sphere3(pb::Sphere3 {}),
        Component::Spd(s) => Kind::Spd(pb::Spd {
            dim: s.d() as u32,
            transport: match s.transport_kind() {
                SpdTransport::Parallel => pb::SpdTransport::Parallel,
                SpdTransport::PaperIsometry => pb::SpdTransport::PaperIsometry,
            } as i32,
        }),
        Component::Euclidean(e) => Kind::Euclidean(pb::Euclidean { dim: grl_manifold::Manifold::dim(e) as u32 }),
        #[allow(unreachable_patterns)]
        c => Kind::Named(pb::NamedManifold { name: c.name().into(), params: c.params() }),
    };
    pb::ManifoldSpec { kind: Some(kind) }
}
