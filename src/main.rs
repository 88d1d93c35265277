use std::io::{IsTerminal, Write};

/// Writes to stdout like `print!`, but a closed stdout (`fusionloc … | head`)
/// ends the process quietly instead of panicking.
macro_rules! out {
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*), false) };
}

/// `println!` with the same closed-stdout handling as [`out!`].
macro_rules! outln {
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*), true) };
}

mod cli;

use clap::Parser;

/// The body of [`out!`] and [`outln!`]: on a broken pipe, exits with status
/// 0 (the reader has all it wanted); other write errors are reported.
pub(crate) fn write_stdout(args: std::fmt::Arguments<'_>, newline: bool) {
    let mut o = std::io::stdout().lock();
    let r = o
        .write_fmt(args)
        .and_then(|()| if newline { o.write_all(b"\n") } else { Ok(()) })
        .and_then(|()| o.flush());
    match r {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
        Err(e) => {
            eprintln!("fusionloc: cannot write to stdout: {e}");
            std::process::exit(1);
        }
    }
}

/// Colour only on a terminal, and never with `NO_COLOR` set (no-color.org).
fn log_colour() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

fn main() -> anyhow::Result<()> {
    let cli = cli::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(cli::log_filter(
            &cli.log,
        )))
        .with_ansi(log_colour())
        .with_writer(std::io::stderr)
        .init();
    cli::run(cli)
}
