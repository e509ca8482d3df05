//! `specfuse-host`: the thin host. `record` connects to an edge box and writes every frame
//! it receives to files (see README.md).

mod record;
mod render;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "specfuse-host", version, about = "Thin host for the specfuse edge box")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Connect to an edge box and record frames: ENVI cube, mask, depth, flow, previews.
    Record(record::RecordArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Record(args) => record::record(&args).map(|_| ()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("specfuse-host: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
