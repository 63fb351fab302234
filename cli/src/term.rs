//! The terminal, shared by log lines and at most one progress bar. While a bar is shown, every
//! log line is written with the bar suspended (cleared, the line written, the bar redrawn), so
//! the lines scroll above one live bar and no stale copy of it is left behind. Colour and the
//! bar only appear on a terminal: piped or redirected output is plain text.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressState, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::Duration;

/// The bar log lines must not run through, if one is shown.
static ACTIVE: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// Whether log lines may carry ANSI colour: stderr is a terminal and `NO_COLOR` is unset
/// (<https://no-color.org>).
pub fn colour() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// The writer of every log line (`tracing_subscriber`'s `MakeWriter`).
pub fn log_writer() -> LogWriter {
    LogWriter
}

/// Writes one formatted log event to stderr, above the active bar.
#[derive(Debug)]
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let bar = ACTIVE
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone();
        match bar {
            Some(b) if !b.is_hidden() => b.suspend(|| std::io::stderr().write_all(buf))?,
            _ => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// A progress bar on stderr that log lines go around; hidden when stderr is not a terminal.
/// Dropping it clears it and hands the terminal back to plain lines.
#[derive(Debug)]
pub struct Bar {
    bar: ProgressBar,
}

impl Bar {
    /// `{prefix}` says what is measured (e.g. "BC epoch 2/8"), `{msg}` the latest figures.
    pub fn new() -> Bar {
        let bar = ProgressBar::with_draw_target(Some(1), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} {prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}, ETA {stage_eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .with_key(
                "stage_eta",
                |s: &ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = w.write_str(&stage_eta(s.elapsed(), s.pos(), s.len()));
                },
            )
            .progress_chars("=> "),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(250));
        *ACTIVE
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(bar.clone());
        Bar { bar }
    }

    /// The underlying bar (cheap to clone; every clone draws the same bar).
    pub fn handle(&self) -> &ProgressBar {
        &self.bar
    }

    /// Measures stage `name` of `len` steps; a new name or length starts it afresh
    /// (position 0, a fresh rate for the ETA).
    pub fn stage(&self, name: &str, len: u64) {
        restage(&self.bar, name, len);
    }
}

/// The time left at the stage's average pace so far: steps arrive in bursts (an iteration
/// every half minute, a BC epoch's validation pass between minibatches), which a recent-rate
/// estimate misreads as a stall.
fn stage_eta(elapsed: Duration, done: u64, total: Option<u64>) -> String {
    match total {
        Some(total) if done > 0 && total >= done => {
            let secs = elapsed.as_secs_f64() * (total - done) as f64 / done as f64;
            let secs = secs.round() as u64;
            if secs >= 3600 {
                format!("{}h{:02}m", secs / 3600, secs % 3600 / 60)
            } else if secs >= 60 {
                format!("{}m{:02}s", secs / 60, secs % 60)
            } else {
                format!("{secs}s")
            }
        }
        _ => "…".into(),
    }
}

/// Puts `bar` on stage `name` of `len` steps unless it already shows it, so the ETA is always
/// the stage's own.
pub fn restage(bar: &ProgressBar, name: &str, len: u64) {
    let len = len.max(1);
    if bar.prefix() != name || bar.length() != Some(len) {
        bar.reset();
        bar.set_length(len);
        bar.set_prefix(name.to_string());
    }
}

impl Drop for Bar {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
        let mut active = ACTIVE
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        *active = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_eta_is_the_remaining_steps_at_the_average_pace() {
        let d = Duration::from_secs;
        assert_eq!(stage_eta(d(180), 7, Some(20)), "5m34s");
        assert_eq!(stage_eta(d(10), 10, Some(20)), "10s");
        assert_eq!(stage_eta(d(3600), 1, Some(3)), "2h00m");
        assert_eq!(stage_eta(d(5), 0, Some(3)), "…");
        assert_eq!(stage_eta(d(5), 2, None), "…");
    }
}
