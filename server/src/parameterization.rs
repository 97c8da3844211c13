//! The action maps (learner vector → manifold action) live in the small crate `grl-actions`
//! so that the Python extension links the same code without the server's runtime; this module
//! re-exports it under its old path. See `grl_actions` for the formulas.

pub use grl_actions::*;
