//! The `replay-data-gen` command line: `scan` simulates frames to a folder, `replay`
//! publishes them over zenoh at sensor rate, `bench` times ray casting. See `--help`.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    match cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::from(2)
        }
    }
}
