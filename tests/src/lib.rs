//! Helpers for the end-to-end tests (finding and starting the `grl-server` binary).
