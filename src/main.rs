//! `ckm` command-line interface: simulate, bound, calibrate, localise, score, render and serve.
//!
//! Raw arguments are parsed by clap into validated parameters in one step per command; errors go through
//! `anyhow` here only (the library has typed errors).

mod cli;

use clap::Parser;

fn main() {
    let cli = cli::Cli::parse();
    if let Err(e) = cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
