//! `host-trainer`: train the AdvEx-RL agents (see the crate docs and `docs/usage.md`).

use std::process::ExitCode;

use clap::Parser;

mod cli;

fn main() -> ExitCode {
    host_trainer::keep_freed_memory();
    // candle reads the thread count from the environment on every matmul when unset (a
    // /proc/cpuinfo parse each time, candle probe); one thread is also the fastest here.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: first thing in main, before any other thread exists.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    }
    match cli::run(cli::Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
