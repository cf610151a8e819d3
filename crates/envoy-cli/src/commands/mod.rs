//! One module per `envoy` command.

pub mod demo;
pub mod info;
pub mod rays;
pub mod render;
pub mod stats;
pub mod trace;

use envoy::{Builder, Layout};

/// Parses a `--builder` value.
pub fn parse_builder(s: &str) -> Result<Builder, String> {
    s.parse::<Builder>().map_err(|e| e.to_string())
}

/// Parses a `--layout` value.
pub fn parse_layout(s: &str) -> Result<Layout, String> {
    s.parse::<Layout>().map_err(|e| e.to_string())
}
