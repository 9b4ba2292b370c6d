//! What both binaries do the same way: logging, stop signals, error exits.

use std::io::{IsTerminal, Write};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

pub use indicatif::ProgressBar;
use indicatif::{ProgressDrawTarget, ProgressStyle};
use tracing_subscriber::EnvFilter;

use crate::metrics::DEFAULT_LOG_FILTER;

/// Console logging to stderr, filtered by `RUST_LOG` (default
/// [`DEFAULT_LOG_FILTER`]); stdout is kept for machine-readable output.
/// While a [`progress_bar`] is drawn, each line is written above it.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_LOG_FILTER)))
        .with_writer(|| BarAwareStderr)
        .with_target(false)
        .init();
}

static BAR: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// Stderr that lifts the progress bar out of the way of each log line (the
/// fmt layer writes one event in one call).
struct BarAwareStderr;

impl Write for BarAwareStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let bar = BAR.lock().unwrap_or_else(|e| e.into_inner()).clone();
        match bar {
            Some(b) if !b.is_finished() => b.suspend(|| std::io::stderr().write_all(buf))?,
            _ => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Writes one line (without its newline) to stderr, above the progress bar if one is drawn.
pub fn write_stderr_line(line: &[u8]) {
    let mut buf = Vec::with_capacity(line.len() + 1);
    buf.extend_from_slice(line);
    buf.push(b'\n');
    let _ = BarAwareStderr.write_all(&buf);
}

/// A progress bar over `total` env steps, drawn on stderr only when stderr
/// is a terminal; elsewhere (pipes, log files, CI) nothing but the log lines.
pub fn progress_bar(total: u64, done: u64) -> Option<ProgressBar> {
    if !std::io::stderr().is_terminal() {
        return None;
    }
    // The bar takes what the line leaves, so nothing wraps on a narrow terminal.
    let style = ProgressStyle::with_template(
        "{percent:>3}% {wide_bar:.cyan/blue} {human_pos}/{human_len} steps, eta {eta} {msg}",
    )
    .expect("a valid template")
    .progress_chars("=> ");
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr_with_hz(4)).with_style(style);
    bar.set_position(done.min(total));
    *BAR.lock().unwrap_or_else(|e| e.into_inner()) = Some(bar.clone());
    Some(bar)
}

/// A flag that SIGINT or SIGTERM sets. Call inside a tokio runtime.
pub fn stop_on_signals() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    tokio::spawn(async move {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        tracing::info!("signal received: stopping");
        s.store(true, Ordering::SeqCst);
    });
    stop
}

/// The process exit for a command's result: errors are printed with their
/// whole cause chain on one line, never as a backtrace.
pub fn exit<E: Into<Box<dyn std::error::Error + Send + Sync>>>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let e: Box<dyn std::error::Error + Send + Sync> = e.into();
            let mut msg = e.to_string();
            let mut source = e.source();
            while let Some(s) = source {
                msg.push_str(": ");
                msg.push_str(&s.to_string());
                source = s.source();
            }
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}
