//! Tests of `grl-manifold`: the generic law suite, independent reference values, vectorisations and errors.
//!
//! One test binary for the crate (every binary links the whole dependency tree); each module
//! is one topic:
//! - `geometry`
//! - `lie_maps`
//! - `manifold_laws`
//! - `reference_values`
//! - `sphere_n`
//! - `tm5_pose`
//! - `vectorize_and_errors`

mod geometry;
mod lie_maps;
mod manifold_laws;
mod reference_values;
mod sphere_n;
mod tm5_pose;
mod vectorize_and_errors;
