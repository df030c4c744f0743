//! The `gpcd` command line. It only wires library pieces together; see `gpcd --help`.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    match cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One clear line (with its causes), exit code 2, never a panic for bad input.
            eprintln!("error: {err:#}");
            ExitCode::from(2)
        }
    }
}
