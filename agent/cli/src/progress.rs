//! What `cp3er train` shows while it runs: an `indicatif` bar when stderr is a terminal, a
//! progress line in the log every 30 s when it is not.
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// The run's progress: the bar on a terminal, the log's progress lines otherwise.
pub(crate) struct Progress {
    bar: ProgressBar,
    tty: bool,
    last_log: Instant,
}

impl Progress {
    /// Progress of a run at `frame` of `budget`: a bar when stderr is a terminal.
    pub fn new(budget: u64, frame: u64) -> Progress {
        let tty = std::io::stderr().is_terminal();
        let bar = if tty {
            ProgressBar::new(budget)
        } else {
            ProgressBar::hidden()
        };
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} frames {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_position(frame);
        Progress {
            bar,
            tty,
            last_log: Instant::now(),
        }
    }

    /// Says that every server is down: on the bar, and in the log at first and every 10 s.
    pub fn all_down(&mut self, first: bool, server_timeout: Duration) {
        self.bar.set_message("waiting for env servers");
        if first || self.last_log.elapsed() > Duration::from_secs(10) {
            tracing::warn!("all env servers are down; waiting (gives up after {server_timeout:?})");
            self.last_log = Instant::now();
        }
    }

    /// The progress at `frame`: the bar's position and message, and (without a terminal) a
    /// log line every 30 s.
    pub fn report(&mut self, frame: u64, fps: f64, train: Option<f64>, eval: Option<f64>) {
        self.bar.set_position(frame);
        self.bar.set_message(format!(
            "{fps:.0} fps | train return {} | eval return {}",
            train.map(|r| format!("{r:.1}")).unwrap_or("-".into()),
            eval.map(|r| format!("{r:.1}")).unwrap_or("-".into())
        ));
        if !self.tty && self.last_log.elapsed() > Duration::from_secs(30) {
            tracing::info!(frame, fps = format!("{fps:.0}"), train_return = ?train, eval_return = ?eval, "progress");
            self.last_log = Instant::now();
        }
    }

    /// Clears the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
