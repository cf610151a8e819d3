//! `envoy`: build BVHs over triangle meshes, trace rays, render pictures, print statistics.
//!
//! With no command it runs the demo on a built-in procedural scene.

mod commands;
mod common;
mod render;

use clap::{Parser, Subcommand};

/// Envoy: bounding volume hierarchies over triangle scenes, and ray queries against them.
///
/// Without a command, runs the demo on a built-in scene: builds the BVH, traces the standard
/// ray sets, prints a table and writes a shaded PNG.
#[derive(Parser)]
#[command(name = "envoy", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Build and trace the built-in procedural scene; print a table, write a PNG.
    Demo(commands::demo::Args),
    /// Print a mesh's triangle and vertex counts, bounds, and degenerate entries.
    Info(commands::info::Args),
    /// Write one of the standard ray sets to a ray file.
    Rays(commands::rays::Args),
    /// Build a BVH over a mesh and trace a ray file; report timings, optionally write hits.
    Trace(commands::trace::Args),
    /// Render a mesh to a PNG image.
    Render(commands::render::Args),
    /// Print the statistics of a mesh's BVH.
    Stats(commands::stats::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        None => commands::demo::run(&commands::demo::Args::default()),
        Some(Command::Demo(a)) => commands::demo::run(&a),
        Some(Command::Info(a)) => commands::info::run(&a),
        Some(Command::Rays(a)) => commands::rays::run(&a),
        Some(Command::Trace(a)) => commands::trace::run(&a),
        Some(Command::Render(a)) => commands::render::run(&a),
        Some(Command::Stats(a)) => commands::stats::run(&a),
    };
    if let Err(e) = result {
        eprintln!("envoy: error: {e:#}");
        std::process::exit(1);
    }
}
