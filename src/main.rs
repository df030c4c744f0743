//! The `gpcd` command line. It only wires library pieces together; see `gpcd --help`.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    let result = cli::run();
    // A signal being handled decides the exit (its code, its message), whatever the run
    // ended with.
    cli::wait_if_interrupted();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One clear line (with its causes), exit code 2, never a panic for bad input.
            if cli::json_logs() {
                let line = cli::json_line("ERROR", &one_line(&err), serde_json::Value::Null);
                eprintln!("{line}");
            } else {
                eprintln!("error: {}", one_line(&err));
            }
            ExitCode::from(2)
        }
    }
}

/// The error and its causes on one line, `: `-separated. A cause whose text the message
/// already ends with is skipped (library errors such as `Error::Io` print their source in
/// their own text), and line breaks are folded so the output stays one line.
fn one_line(err: &anyhow::Error) -> String {
    let mut msg = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if msg.ends_with(&text) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&text);
    }
    msg.split_whitespace().collect::<Vec<_>>().join(" ")
}
