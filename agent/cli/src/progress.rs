//! What `cp3er train` shows while it runs: plain numbers with units (frames against the budget,
//! frames/s, returns with one decimal, the ETA to the budget). On a terminal (stderr a TTY)
//! an `indicatif` bar with the log's lines printed above it; otherwise a log line every 30 s.
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Where a run is against its frame budget.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Status {
    pub frame: u64,
    pub budget: u64,
    /// Frames per second of wall time so far (a resumed run's earlier time included).
    pub fps: f64,
    /// The return of the last training episode, if one has ended.
    pub train_return: Option<f64>,
    /// The last evaluation's mean return, if one has run.
    pub eval_return: Option<f64>,
}

impl Status {
    /// The seconds to the frame budget at the current rate; None before there is a rate.
    pub fn eta_s(&self) -> Option<f64> {
        let left = self.budget.saturating_sub(self.frame) as f64;
        (self.fps.is_finite() && self.fps > 0.0).then(|| left / self.fps)
    }

    /// `127 frames/s, train return 10.5, eval return -, ETA 12m30s`.
    pub fn rates(&self) -> String {
        format!(
            "{:.0} frames/s, train return {}, eval return {}, ETA {}",
            self.fps,
            one_decimal(self.train_return),
            one_decimal(self.eval_return),
            eta(self.eta_s())
        )
    }

    /// `127 frames/s, ETA 12m37s, train 10.5, eval -`: the bar's message (short, so that the
    /// bar fits an 80-column terminal).
    pub fn bar_message(&self) -> String {
        format!(
            "{:.0} frames/s, ETA {}, train {}, eval {}",
            self.fps,
            eta(self.eta_s()),
            one_decimal(self.train_return),
            one_decimal(self.eval_return)
        )
    }

    /// `frame 3804/100000, 127 frames/s, ...`: the log's progress line.
    pub fn line(&self) -> String {
        format!("frame {}/{}, {}", self.frame, self.budget, self.rates())
    }
}

/// A return with one decimal, `-` when there is none yet.
fn one_decimal(r: Option<f64>) -> String {
    r.map(|r| format!("{r:.1}")).unwrap_or_else(|| "-".into())
}

/// A duration to the nearest second under an hour (`45s`, `12m30s`), to the nearest minute
/// from an hour (`2h05m`); `-` when unknown.
pub(crate) fn eta(secs: Option<f64>) -> String {
    let Some(secs) = secs.filter(|s| s.is_finite() && *s >= 0.0) else {
        return "-".into();
    };
    let s = secs.round() as u64;
    if s < 60 {
        format!("{s}s")
    } else if s < 3600 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        let m = (s + 30) / 60;
        format!("{}h{:02}m", m / 60, m % 60)
    }
}

/// The log's subscriber: `filter`ed lines without targets, written by `writer`, coloured only
/// on a terminal (`tty`), so that a log read from a file or pipe has no escape codes.
pub(crate) fn log_subscriber<W>(
    filter: tracing_subscriber::EnvFilter,
    tty: bool,
    writer: W,
) -> impl tracing::Subscriber + Send + Sync
where
    W: for<'a> tracing_subscriber::fmt::MakeWriter<'a> + Send + Sync + 'static,
{
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(writer)
        .with_target(false)
        .with_ansi(tty)
        .finish()
}

/// The bar that log lines are printed above while one is shown, with its `Progress`'s id.
static SHOWN: Mutex<Option<(u64, ProgressBar)>> = Mutex::new(None);
static NEXT_ID: AtomicU64 = AtomicU64::new(0);

fn shown() -> std::sync::MutexGuard<'static, Option<(u64, ProgressBar)>> {
    SHOWN.lock().unwrap_or_else(|e| e.into_inner())
}

/// The log's writer (`tracing_subscriber::fmt().with_writer(LogWriter)`): stderr, each line
/// printed above the progress bar while one is shown.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct LogWriter;

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogWriter {
    type Writer = LogLine;
    fn make_writer(&'a self) -> LogLine {
        LogLine(Vec::new())
    }
}

/// One log event's bytes, written out when dropped (tracing writes an event, then drops it).
pub(crate) struct LogLine(Vec<u8>);

impl Write for LogLine {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogLine {
    fn drop(&mut self) {
        let write = || {
            let _ = std::io::stderr().lock().write_all(&self.0);
        };
        let bar = shown().as_ref().map(|(_, bar)| bar.clone());
        match bar {
            Some(bar) => bar.suspend(write),
            None => write(),
        }
    }
}

/// The run's progress: the bar on a terminal, the log's progress lines otherwise.
pub(crate) struct Progress {
    bar: Option<ProgressBar>,
    /// Tells this run's bar from another's in `SHOWN`.
    id: u64,
    budget: u64,
    last_log: Instant,
}

impl Progress {
    /// Progress of a run at `frame` of `budget`: a bar when stderr is a terminal.
    pub fn new(budget: u64, frame: u64) -> Progress {
        Progress::with_bar(std::io::stderr().is_terminal(), budget, frame)
    }

    /// A bar (shown, log lines above it) when `tty`, plain log lines when not.
    pub fn with_bar(tty: bool, budget: u64, frame: u64) -> Progress {
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        let bar = tty.then(|| {
            let bar = ProgressBar::new(budget);
            bar.set_style(
                ProgressStyle::with_template("{bar:20} {pos}/{len} frames, {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            bar.set_position(frame);
            *shown() = Some((id, bar.clone()));
            bar
        });
        Progress {
            bar,
            id,
            budget,
            last_log: Instant::now(),
        }
    }

    /// Says that every server is down: on the bar, and in the log at first and every 10 s.
    pub fn all_down(&mut self, first: bool, server_timeout: Duration) {
        if let Some(bar) = &self.bar {
            bar.set_message("waiting for env servers");
        }
        if first || self.last_log.elapsed() > Duration::from_secs(10) {
            tracing::warn!("all env servers are down; waiting (gives up after {server_timeout:?})");
            self.last_log = Instant::now();
        }
    }

    /// The progress at `frame`: the bar's position and message, or (without a bar) a log line
    /// every 30 s.
    pub fn report(&mut self, frame: u64, fps: f64, train: Option<f64>, eval: Option<f64>) {
        let s = Status {
            frame,
            budget: self.budget,
            fps,
            train_return: train,
            eval_return: eval,
        };
        match &self.bar {
            Some(bar) => {
                bar.set_position(frame);
                bar.set_message(s.bar_message());
            }
            None if self.last_log.elapsed() > Duration::from_secs(30) => {
                tracing::info!("progress: {}", s.line());
                self.last_log = Instant::now();
            }
            None => {}
        }
    }

    /// Clears the bar; later log lines go straight to stderr.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            {
                let mut shown = shown();
                if shown.as_ref().is_some_and(|(id, _)| *id == self.id) {
                    *shown = None;
                }
            }
            bar.finish_and_clear();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn status(frame: u64, fps: f64, train: Option<f64>, eval: Option<f64>) -> Status {
        Status {
            frame,
            budget: 100_000,
            fps,
            train_return: train,
            eval_return: eval,
        }
    }

    #[test]
    fn progress_lines_are_plain_numbers_with_units() {
        // The line that read `progress frame=3804 fps="127" train_return=Some(10.523061444466293)
        // eval_return=None`: 96196 frames left at 127 frames/s are 757.5 s.
        let s = status(3804, 127.0, Some(10.523061444466293), None);
        assert_eq!(
            s.line(),
            "frame 3804/100000, 127 frames/s, train return 10.5, eval return -, ETA 12m37s"
        );
        assert_eq!(
            s.rates(),
            "127 frames/s, train return 10.5, eval return -, ETA 12m37s"
        );
        assert_eq!(
            s.bar_message(),
            "127 frames/s, ETA 12m37s, train 10.5, eval -"
        );
        let s = status(50_000, 13.86, Some(-12.345), Some(612.96));
        assert_eq!(
            s.line(),
            "frame 50000/100000, 14 frames/s, train return -12.3, eval return 613.0, ETA 1h00m"
        );
        // No rate yet: no ETA; at the budget: none left.
        assert_eq!(
            status(0, 0.0, None, None).line(),
            "frame 0/100000, 0 frames/s, train return -, eval return -, ETA -"
        );
        assert_eq!(status(100_004, 50.0, None, None).eta_s(), Some(0.0));
    }

    #[test]
    fn etas_round_to_the_second_then_to_the_minute_from_an_hour() {
        for (secs, want) in [
            (0.4, "0s"),
            (44.5, "45s"),
            (59.4, "59s"),
            (59.5, "1m00s"),
            (750.0, "12m30s"),
            (3599.4, "59m59s"),
            (3599.6, "1h00m"),
            (7469.0, "2h04m"),
            (7470.0, "2h05m"),
            (90_000.0, "25h00m"),
        ] {
            assert_eq!(eta(Some(secs)), want, "{secs} s");
        }
        for secs in [None, Some(f64::INFINITY), Some(f64::NAN), Some(-1.0)] {
            assert_eq!(eta(secs), "-");
        }
    }

    /// A `Write` into a shared buffer (what the log's subscriber writes in the test).
    struct Sink(Arc<Mutex<Vec<u8>>>);

    impl Write for Sink {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn without_a_terminal_progress_is_plain_log_lines_every_30_s() {
        let buf = Arc::new(Mutex::new(Vec::new()));
        let sink = buf.clone();
        let subscriber = log_subscriber(
            tracing_subscriber::EnvFilter::new("info"),
            false,
            move || Sink(sink.clone()),
        );
        tracing::subscriber::with_default(subscriber, || {
            let mut p = Progress::with_bar(false, 100_000, 0);
            assert!(p.bar.is_none());
            p.report(1000, 100.0, None, None); // within 30 s of the start: no line
            p.last_log = Instant::now()
                .checked_sub(Duration::from_secs(31))
                .expect("a clock past 31 s");
            p.report(3804, 127.0, Some(10.523061444466293), None);
            p.report(3900, 127.0, Some(10.523061444466293), None); // the next is 30 s away
            p.finish();
        });
        let out = String::from_utf8(buf.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines.len(), 1, "{out:?}");
        assert!(
            lines[0].ends_with(
                " INFO progress: frame 3804/100000, 127 frames/s, train return 10.5, \
                 eval return -, ETA 12m37s"
            ),
            "{out:?}"
        );
        assert!(!out.contains('\x1b') && !out.contains('\r'), "{out:?}");
    }

    #[test]
    fn on_a_terminal_log_lines_go_above_the_bar_until_it_is_cleared() {
        let ours = |id: u64| shown().as_ref().is_some_and(|(i, _)| *i == id);
        let p = Progress::with_bar(true, 1000, 10);
        let (bar, id) = (p.bar.clone().expect("a bar on a terminal"), p.id);
        assert_eq!((bar.position(), bar.length()), (10, Some(1000)));
        assert!(ours(id), "log lines would not go above the bar");
        drop(p);
        assert!(!ours(id) && bar.is_finished());
    }
}
