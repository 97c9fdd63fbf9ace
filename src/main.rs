//! `ckm` command-line interface: simulate, bound, calibrate, localise, score, render and serve.
//!
//! Raw arguments are parsed by clap into validated parameters in one step per command; errors go through
//! `anyhow` here only (the library has typed errors).

mod cli;

use clap::Parser;

/// Whether a panic message is the standard library's report of a write to a closed stdout (`ckm … | head`).
fn is_stdout_broken_pipe(message: &str) -> bool {
    // EPIPE is error 32 on Linux and macOS; its text is "Broken pipe" (Rust does not localise it).
    message.starts_with("failed printing to stdout")
        && (message.contains("(os error 32)") || message.contains("Broken pipe"))
}

/// Exit quietly with status 0 when stdout is closed by the reader (as `head` does), instead of a panic
/// report: `print!` panics on EPIPE because Rust ignores SIGPIPE. Every other panic keeps the default report.
fn exit_quietly_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if is_stdout_broken_pipe(message) {
            std::process::exit(0);
        }
        default(info);
    }));
}

fn main() {
    exit_quietly_on_broken_pipe();
    let cli = cli::Cli::parse();
    if let Err(e) = cli::run(cli) {
        // A table written to stdout with `?` reports the closed pipe as an error: the reader is done, not us.
        let broken_pipe = e.chain().any(|c| {
            c.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        });
        if broken_pipe {
            std::process::exit(0);
        }
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

#[cfg(test)]
mod tests {
    use super::is_stdout_broken_pipe;

    #[test]
    fn only_broken_stdout_is_quiet() {
        assert!(is_stdout_broken_pipe(
            "failed printing to stdout: Broken pipe (os error 32)"
        ));
        assert!(!is_stdout_broken_pipe(
            "failed printing to stdout: No space left on device (os error 28)"
        ));
        assert!(!is_stdout_broken_pipe("index out of bounds"));
    }
}
