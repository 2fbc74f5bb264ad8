//! Progress of a long run on stderr (stdout stays the result alone): a bar on a terminal;
//! where stderr is not one (a Slurm or Kubernetes log, CI) one summary line at most every
//! [`LOG_EVERY_S`] seconds, `name: done/total unit, rate/s (or s each), N s left`; nothing with
//! `--quiet`, or for a run of one item.

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Instant;

/// The least time between two summary lines in a log, s (`TERN_PROGRESS_EVERY_S` sets
/// another, for a test that cannot wait for a long run).
pub const LOG_EVERY_S: f64 = 30.0;

/// The summary lines of a run that is not watched on a terminal, without a clock: the
/// caller says how long the run has been going.
#[derive(Debug, Clone, PartialEq)]
pub struct LogLines {
    name: String,
    unit: String,
    total: u64,
    done: u64,
    last_s: f64,
    every_s: f64,
}

impl LogLines {
    /// Lines for `total` items of `unit` named `name`, one at most every `every_s` s.
    pub fn new(name: &str, unit: &str, total: u64, every_s: f64) -> Self {
        Self {
            name: name.to_string(),
            unit: unit.to_string(),
            total,
            done: 0,
            last_s: 0.0,
            every_s,
        }
    }

    /// One more item done, `elapsed_s` into the run: the line to print, if one is due.
    pub fn tick(&mut self, elapsed_s: f64) -> Option<String> {
        self.done += 1;
        if elapsed_s - self.last_s < self.every_s || self.done >= self.total {
            return None;
        }
        self.last_s = elapsed_s;
        let rate = self.done as f64 / elapsed_s.max(1e-9);
        let left_s = (self.total - self.done) as f64 / rate.max(1e-9);
        let pace = if rate >= 1.0 {
            format!("{rate:.1}/s")
        } else {
            format!("{:.0} s each", 1.0 / rate.max(1e-9))
        };
        Some(format!(
            "{}: {}/{} {}, {pace}, {:.0} s left",
            self.name, self.done, self.total, self.unit, left_s
        ))
    }
}

/// A run's progress display.
pub struct Progress {
    bar: Option<ProgressBar>,
    log: Option<(Mutex<LogLines>, Instant)>,
}

impl Progress {
    /// Progress of `len` items of `unit` named `name`: a bar on a terminal, log lines
    /// elsewhere, nothing when `quiet` or for one item.
    pub fn new(len: u64, name: &str, unit: &str, quiet: bool) -> Self {
        if quiet || len <= 1 {
            return Self {
                bar: None,
                log: None,
            };
        }
        if std::io::stderr().is_terminal() {
            let b = ProgressBar::new(len);
            b.set_style(
                ProgressStyle::with_template(&format!(
                    "{{spinner}} {{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit}, eta {{eta}}"
                ))
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b.set_message(name.to_string());
            return Self {
                bar: Some(b),
                log: None,
            };
        }
        let every_s = std::env::var("TERN_PROGRESS_EVERY_S")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|v| v.is_finite() && *v >= 0.0)
            .unwrap_or(LOG_EVERY_S);
        Self {
            bar: None,
            log: Some((
                Mutex::new(LogLines::new(name, unit, len, every_s)),
                Instant::now(),
            )),
        }
    }

    /// One more item done (from any thread).
    pub fn inc(&self) {
        if let Some(b) = &self.bar {
            b.inc(1);
        }
        if let Some((lines, start)) = &self.log {
            let line = lines
                .lock()
                .ok()
                .and_then(|mut l| l.tick(start.elapsed().as_secs_f64()));
            if let Some(line) = line {
                eprintln!("{line}");
            }
        }
    }

    /// Clears the bar.
    pub fn finish(self) {
        if let Some(b) = self.bar {
            b.finish_and_clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One line at most every 30 s of the run, with the counts, the rate and the time left
    /// that they give; none for the last item (the result follows).
    #[test]
    fn a_line_at_most_every_30_s_with_rate_and_time_left() {
        let mut l = LogLines::new("compare", "flights", 100, 30.0);
        let mut lines = Vec::new();
        for k in 1..=100u64 {
            // One flight every 0.5 s: 2 flights/s, 50 s in all.
            if let Some(line) = l.tick(k as f64 * 0.5) {
                lines.push(line);
            }
        }
        assert_eq!(lines, ["compare: 60/100 flights, 2.0/s, 20 s left"]);
        let mut l = LogLines::new("paper-1", "seeds", 10, 30.0);
        let printed: Vec<_> = (1..=10u64)
            .filter_map(|k| l.tick(k as f64 * 40.0))
            .collect();
        assert_eq!(
            printed.len(),
            9,
            "every item 40 s apart: a line each but the last"
        );
        assert_eq!(printed[0], "paper-1: 1/10 seeds, 40 s each, 360 s left");
    }
}
