//! Log set-up shared by the processes: `tracing` events go to stderr (the launcher passes
//! its children's stderr through), at `info` unless `RUST_LOG` says otherwise, coloured only
//! on a terminal.

use std::io::IsTerminal;

/// Installs the process's subscriber; call once, first thing in `main`. A second call (a
/// test that runs two processes' mains) keeps the first subscriber.
pub fn init() {
    let _ = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .try_init();
}
