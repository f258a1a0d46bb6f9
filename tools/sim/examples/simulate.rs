//! `cargo run -p piggyback-sim --example simulate -- <simulate flags>`: the same as
//! `piggyback simulate`, for use before the daemon wires it.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: piggyback_sim::cli::SimulateArgs,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cli = Cli::parse();
    piggyback_sim::cli::run(&cli.args)?;
    Ok(())
}
