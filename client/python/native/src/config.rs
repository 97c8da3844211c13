//! The JSON description of an action space that [`crate::ActionMap`] is built from, converted
//! to `grl-actions` types exactly as the server converts a `SessionSpec`'s `action_space`
//! (`grl_server::convert::param_from_proto`, `grl_proto::convert::{manifold_from_proto,
//! point_from_proto}`): the same defaults (origin bases, floor 0 → 1e-6), the same checks
//! (`UnitQuat::try_new`, `SpdMatrix::try_from_row_major`) and the same size limits.
//!
//! ```json
//! [{"manifold": {"kind": "sphere3"},
//!   "parameterization": {"kind": "grl", "base": [1, 0, 0, 0], "local": {"kind": "previous_action"}}},
//!  {"manifold": {"kind": "spd", "dim": 3, "transport": "parallel"},
//!   "parameterization": {"kind": "cholesky", "base": null, "floor": 0}},
//!  {"manifold": {"kind": "euclidean", "dim": 2}, "parameterization": {"kind": "passthrough"}}]
//! ```
//! Points are flat lists in numpy order: `(w, x, y, z)`, SPD matrices row-major.

use grl_actions::{ComponentParam, DEFAULT_SPD_FLOOR, LocalBase, origin};
use grl_manifold::{Component, ComponentPoint, Euclidean, Product, Spd, SpdMatrix, SpdTransport, Sphere3, UnitQuat};
use nalgebra::DVector;
use serde::Deserialize;

/// Largest SPD(d), as the server's wire conversion allows.
pub const MAX_SPD_DIM: usize = 32;
/// Largest Rⁿ, likewise.
pub const MAX_EUCLIDEAN_DIM: usize = 4096;
/// Most components of an action space, likewise.
pub const MAX_COMPONENTS: usize = 64;
/// Longest configuration text accepted.
pub const MAX_CONFIG_BYTES: usize = 1 << 20;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ComponentConfig {
    manifold: ManifoldConfig,
    parameterization: ParamConfig,
}

#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum ManifoldConfig {
    Sphere3,
    Spd {
        dim: usize,
        #[serde(default)]
        transport: SpdTransport,
    },
    Euclidean {
        dim: usize,
    },
}

#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum ParamConfig {
    Grl {
        #[serde(default)]
        base: Option<Vec<f64>>,
        #[serde(default)]
        local: LocalConfig,
    },
    Gpp {
        #[serde(default)]
        base: Option<Vec<f64>>,
    },
    Cholesky {
        #[serde(default)]
        base: Option<Vec<f64>>,
        #[serde(default)]
        floor: f64,
    },
    Mandel {
        #[serde(default)]
        base: Option<Vec<f64>>,
        #[serde(default)]
        floor: f64,
    },
    Passthrough,
}

#[derive(Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum LocalConfig {
    #[default]
    Fixed,
    PreviousAction {
        #[serde(default)]
        initial: Option<Vec<f64>>,
    },
    State {
        state_index: usize,
    },
}

/// SPD(d) with the named transport (`parallel` or `paper_isometry`), d in 1..=32.
pub fn spd_component(d: usize, transport: &str) -> Result<Component, String> {
    if d == 0 || d > MAX_SPD_DIM {
        return Err(format!("SPD dimension must be in 1..={MAX_SPD_DIM}, got {d}"));
    }
    let t = match transport {
        "parallel" => SpdTransport::Parallel,
        "paper_isometry" => SpdTransport::PaperIsometry,
        other => return Err(format!("unknown SPD transport '{other}'; expected parallel or paper_isometry")),
    };
    Ok(Component::Spd(Spd::with_transport(d, t)))
}

/// Rⁿ, n in 1..=4096.
pub fn euclidean_component(n: usize) -> Result<Component, String> {
    if n == 0 || n > MAX_EUCLIDEAN_DIM {
        return Err(format!("Euclidean dimension must be in 1..={MAX_EUCLIDEAN_DIM}, got {n}"));
    }
    Ok(Component::Euclidean(Euclidean::new(n)))
}

/// A point of `c` from flat values, checked as the server's `point_from_proto` checks a wire
/// point: quaternions within the unit tolerance (re-normalised), SPD matrices square, finite,
/// symmetric and positive definite (symmetrised), vectors finite; sizes must match `c`.
pub fn point_of(c: &Component, values: &[f64]) -> Result<ComponentPoint, String> {
    let p = match c {
        Component::Sphere3(_) => UnitQuat::try_from_slice(values).map(ComponentPoint::Quat),
        Component::Spd(s) => SpdMatrix::try_from_row_major(s.d(), values).map(ComponentPoint::Spd),
        Component::Euclidean(_) => {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(format!("value #{i} is not finite"));
            }
            Ok(ComponentPoint::Vector(DVector::from_column_slice(values)))
        }
    }
    .map_err(|e| e.to_string())?;
    c.check_point(&p).map_err(|e| e.to_string())?;
    Ok(p)
}

fn floor_or_default(floor: f64) -> Result<f64, String> {
    if floor == 0.0 {
        Ok(DEFAULT_SPD_FLOOR)
    } else if floor.is_finite() && floor > 0.0 {
        Ok(floor)
    } else {
        Err(format!("floor must be positive and finite, got {floor}"))
    }
}

fn spd_base(c: &Component, base: Option<&[f64]>) -> Result<SpdMatrix, String> {
    let Component::Spd(s) = c else {
        return Err(format!("an SPD base needs an SPD component, not a {}", c.point_kind()));
    };
    match base {
        None => Ok(SpdMatrix::identity(s.d())),
        Some(v) => SpdMatrix::try_from_row_major(s.d(), v).map_err(|e| e.to_string()),
    }
}

fn param(c: &Component, p: ParamConfig) -> Result<ComponentParam, String> {
    let point = |v: Option<Vec<f64>>, what: &str| -> Result<ComponentPoint, String> {
        match v {
            None => Ok(origin(c)),
            Some(v) => point_of(c, &v).map_err(|e| format!("{what}: {e}")),
        }
    };
    Ok(match p {
        ParamConfig::Grl { base, local } => {
            if matches!(c, Component::Euclidean(_)) {
                return Ok(ComponentParam::Passthrough);
            }
            let base = point(base, "grl.base")?;
            let local = match local {
                LocalConfig::Fixed => LocalBase::Fixed,
                LocalConfig::PreviousAction { initial } => LocalBase::PreviousAction {
                    initial: initial.map(|v| point(Some(v), "grl.local.previous_action.initial")).transpose()?,
                },
                LocalConfig::State { state_index } => {
                    if state_index >= MAX_COMPONENTS {
                        return Err(format!(
                            "grl.local.state.state_index must be < {MAX_COMPONENTS}, got {state_index}"
                        ));
                    }
                    LocalBase::State { state_index }
                }
            };
            ComponentParam::Grl { base, local }
        }
        ParamConfig::Gpp { base } => ComponentParam::Gpp {
            base: match base {
                None => UnitQuat::identity(),
                Some(v) => UnitQuat::try_from_slice(&v).map_err(|e| format!("gpp.base: {e}"))?,
            },
        },
        ParamConfig::Cholesky { base, floor } => ComponentParam::Cholesky {
            base: spd_base(c, base.as_deref()).map_err(|e| format!("cholesky.base: {e}"))?,
            floor: floor_or_default(floor).map_err(|e| format!("cholesky.floor: {e}"))?,
        },
        ParamConfig::Mandel { base, floor } => ComponentParam::Mandel {
            base: spd_base(c, base.as_deref()).map_err(|e| format!("mandel.base: {e}"))?,
            floor: floor_or_default(floor).map_err(|e| format!("mandel.floor: {e}"))?,
        },
        ParamConfig::Passthrough => ComponentParam::Passthrough,
    })
}

/// The action space and its parameterizations from the JSON configuration.
pub fn parse(text: &str) -> Result<(Product, Vec<ComponentParam>), String> {
    if text.len() > MAX_CONFIG_BYTES {
        return Err(format!("the configuration has {} bytes, more than {MAX_CONFIG_BYTES}", text.len()));
    }
    let comps: Vec<ComponentConfig> =
        serde_json::from_str(text).map_err(|e| format!("action map configuration: {e}"))?;
    if comps.is_empty() || comps.len() > MAX_COMPONENTS {
        return Err(format!("an action space has 1..={MAX_COMPONENTS} components, got {}", comps.len()));
    }
    let mut space = Vec::with_capacity(comps.len());
    let mut params = Vec::with_capacity(comps.len());
    for (i, cc) in comps.into_iter().enumerate() {
        let c = match cc.manifold {
            ManifoldConfig::Sphere3 => Ok(Component::Sphere3(Sphere3)),
            ManifoldConfig::Spd { dim, transport } => {
                let name = if transport == SpdTransport::Parallel { "parallel" } else { "paper_isometry" };
                spd_component(dim, name)
            }
            ManifoldConfig::Euclidean { dim } => euclidean_component(dim),
        }
        .map_err(|e| format!("component {i}: {e}"))?;
        params.push(param(&c, cc.parameterization).map_err(|e| format!("component {i}: {e}"))?);
        space.push(c);
    }
    Ok((Product::new(space), params))
}
