//! The autopilot daemon's disk state: the parameter file (loaded at start, written off the
//! control path by a thread of its own, atomically) and the GCS link's signing state
//! (restored ahead of its last timestamps at start, written atomically when the node asks).

use crate::SitlError;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tern_autopilot::Vehicle;
use tern_link::signing::{SigningKey, SigningSnapshot, SigningState};

pub use tern_node::autopilot::params_text;

/// Signing settings of the GCS link.
#[derive(Debug, Clone)]
pub struct SigningOptions {
    /// The key (never logged).
    pub key: SigningKey,
    /// Our link id in outgoing signatures.
    pub link_id: u8,
    /// Timestamp file (JSON), loaded at start and rewritten atomically every second.
    pub state_file: Option<PathBuf>,
}

/// Timestamps restored after a restart are advanced by this much (signing units, 10 µs):
/// twice the persistence period, so nothing accepted before a crash can be replayed.
pub const SIGNING_RESTORE_MARGIN: u64 = 200_000;

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, flushed to
/// disk, then renamed over the old one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Loads `NAME = value` lines (TOML) into the vehicle; returns how many applied. Values
/// that are unknown or refused are skipped with a warning, as a real autopilot does with a
/// stale parameter file.
pub fn load_params(v: &mut Vehicle, path: &Path) -> Result<usize, SitlError> {
    let text = match tern_sim::files::read_text(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(SitlError::Input(format!("{}: {e}", path.display()))),
    };
    let table: BTreeMap<String, f64> =
        toml::from_str(&text).map_err(|e| SitlError::Input(format!("{}: {e}", path.display())))?;
    let mut applied = 0;
    for (name, value) in table {
        match v.set_param(&name, value as f32) {
            Ok(_) => applied += 1,
            Err(e) => tracing::warn!(%name, %e, "parameter in {} skipped", path.display()),
        }
    }
    Ok(applied)
}

/// Writes every parameter to `path` atomically: a temporary file in the same folder,
/// flushed to disk, then renamed over the old one (a crash leaves the old or the new file,
/// never half of one).
pub fn save_params(v: &Vehicle, path: &Path) -> std::io::Result<()> {
    write_atomically(path, params_text(v).as_bytes())
}

/// The shortest time between two writes of the parameter file.
pub const PARAMS_WRITE_PERIOD: Duration = Duration::from_millis(500);

/// Persists the parameter file off the control path: a thread of its own writes the
/// latest table it was handed (older ones still waiting are dropped), at most once per
/// [`PARAMS_WRITE_PERIOD`], so a PARAM_SET flood costs the event loop a string, not an
/// fsync each. Dropping it writes what is still pending and waits for that write.
pub struct ParamsWriter {
    pending: std::sync::Arc<(std::sync::Mutex<WriterState>, std::sync::Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct WriterState {
    text: Option<String>,
    closing: bool,
    written: u64,
}

impl ParamsWriter {
    /// A writer of `path`.
    pub fn new(path: PathBuf) -> Self {
        let pending = std::sync::Arc::new((
            std::sync::Mutex::new(WriterState::default()),
            std::sync::Condvar::new(),
        ));
        let shared = pending.clone();
        let thread = std::thread::Builder::new()
            .name("params-writer".into())
            .spawn(move || Self::serve(&shared, &path))
            .ok();
        Self { pending, thread }
    }

    fn serve(shared: &(std::sync::Mutex<WriterState>, std::sync::Condvar), path: &Path) {
        let (lock, ready) = shared;
        let mut last_write: Option<Instant> = None;
        loop {
            let text = {
                let Ok(mut st) = lock.lock() else { return };
                while st.text.is_none() && !st.closing {
                    st = match ready.wait(st) {
                        Ok(s) => s,
                        Err(_) => return,
                    };
                }
                // Rate limit: wait out the period since the last write (a close cuts it
                // short), taking whatever newer table arrives meanwhile.
                while let Some(t) = last_write {
                    let left = PARAMS_WRITE_PERIOD.saturating_sub(t.elapsed());
                    if left.is_zero() || st.closing {
                        break;
                    }
                    st = match ready.wait_timeout(st, left) {
                        Ok((s, _)) => s,
                        Err(_) => return,
                    };
                }
                match st.text.take() {
                    Some(t) => t,
                    None => return, // closing with nothing left to write
                }
            };
            match write_atomically(path, text.as_bytes()) {
                Ok(()) => {
                    if let Ok(mut st) = lock.lock() {
                        st.written += 1;
                    }
                }
                Err(e) => tracing::error!(%e, "cannot write {}", path.display()),
            }
            last_write = Some(Instant::now());
        }
    }

    /// Hands over the table to write (replacing one not written yet).
    pub fn submit(&self, text: String) {
        let (lock, ready) = &*self.pending;
        if let Ok(mut st) = lock.lock() {
            st.text = Some(text);
            ready.notify_one();
        }
    }

    /// Writes done so far.
    pub fn written(&self) -> u64 {
        self.pending.0.lock().map_or(0, |st| st.written)
    }
}

impl Drop for ParamsWriter {
    fn drop(&mut self) {
        let (lock, ready) = &*self.pending;
        if let Ok(mut st) = lock.lock() {
            st.closing = true;
            ready.notify_one();
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The GCS link's signing state, restored from its state file where one exists, and
/// that file.
pub fn restore_signing(
    so: Option<&SigningOptions>,
) -> Result<(Option<SigningState>, Option<PathBuf>), SitlError> {
    let Some(so) = so else {
        return Ok((None, None));
    };
    let mut st = SigningState::new(so.key.clone(), so.link_id);
    if let Some(path) = &so.state_file {
        let refused =
            |e: &dyn std::fmt::Display| SitlError::Input(format!("{}: {e}", path.display()));
        match tern_sim::files::read_capped(path, tern_sim::files::MAX_INPUT_BYTES) {
            Ok(b) => {
                let snap =
                    serde_json::from_slice::<SigningSnapshot>(&b).map_err(|e| refused(&e))?;
                st.restore(&snap, SIGNING_RESTORE_MARGIN);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(refused(&e)),
        }
    }
    Ok((Some(st), so.state_file.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_of_tables_is_written_a_few_times_ending_with_the_last() {
        let dir = std::env::temp_dir().join(format!("tern-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("params.toml");
        let w = ParamsWriter::new(path.clone());
        // As fast as the event loop can hand them over: no wait on the disk here.
        for k in 0..5000 {
            w.submit(format!("K = {k}\n"));
        }
        drop(w); // closes: what is pending is written before it returns
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "K = 4999\n");
        let w = ParamsWriter::new(path.clone());
        w.submit("A = 1\n".into());
        w.submit("A = 2\n".into());
        drop(w);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "A = 2\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_writer_waits_out_its_period_between_writes() {
        let dir = std::env::temp_dir().join(format!("tern-params-p-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let w = ParamsWriter::new(dir.join("p.toml"));
        let t0 = Instant::now();
        let mut submitted = 0u32;
        // Submit for 1.2 s (a bounded loop on the test's own clock, checking the writer's
        // count, not waiting on it).
        while t0.elapsed() < Duration::from_millis(1200) {
            w.submit(format!("K = {submitted}\n"));
            submitted += 1;
            std::thread::yield_now();
        }
        let written = w.written();
        assert!(submitted > 1000, "{submitted}");
        // The first write at once, then at most one per period: 1.2 s / 0.5 s -> 3.
        assert!(
            (1..=3).contains(&written),
            "{written} writes of {submitted} tables"
        );
        drop(w);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
