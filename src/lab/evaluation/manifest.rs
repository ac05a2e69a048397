//! The manifest every evaluation run writes beside its results (`manifest.json`): the git
//! revision (`git rev-parse HEAD`, or `"unknown"`), the command line, the full configuration,
//! the seeds (the experiment's and every trial's), start and end time (UTC, RFC 3339) and the
//! wall time in seconds.

use super::{write_file, EvalError};
use serde_json::{json, Value};
use std::path::Path;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// A run in progress: started now, finished by [`Manifest::finish`].
#[derive(Debug)]
pub struct Manifest {
    command: String,
    started: SystemTime,
    clock: Instant,
}

/// The git revision of the working directory, or `"unknown"` when git or the repository is absent.
pub fn git_revision() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

/// `t` as an RFC 3339 UTC timestamp with seconds (civil-from-days, no time-zone database needed).
pub fn rfc3339(t: SystemTime) -> String {
    let secs = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's days_from_civil inverse.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

impl Manifest {
    /// Start timing a run of `command` (the whole command line, as typed).
    pub fn start(command: impl Into<String>) -> Self {
        Manifest { command: command.into(), started: SystemTime::now(), clock: Instant::now() }
    }

    /// The command line of this process, for [`Manifest::start`].
    pub fn command_line() -> String {
        std::env::args().collect::<Vec<_>>().join(" ")
    }

    /// Write the manifest to `path` with the run's `config` and `seeds`; returns its JSON.
    pub fn finish(&self, path: &Path, config: Value, seeds: Value) -> Result<Value, EvalError> {
        let doc = json!({
            "git_revision": git_revision(),
            "command": self.command,
            "config": config,
            "seeds": seeds,
            "start": rfc3339(self.started),
            "end": rfc3339(SystemTime::now()),
            "wall_seconds": self.clock.elapsed().as_secs_f64(),
            "crate_version": env!("CARGO_PKG_VERSION"),
        });
        write_file(path, &(serde_json::to_string_pretty(&doc).expect("JSON values serialise") + "\n"))?;
        Ok(doc)
    }
}

/// The seeds of an experiment with `trials` trials from `seed`: the seed and every trial's.
pub fn trial_seeds(seed: u64, trials: usize) -> Value {
    json!({
        "seed": seed,
        "trial_seeds": (0..trials as u64).map(|t| crate::task::seeding::trial_seed(seed, t)).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000)), "2023-11-14T22:13:20Z");
        assert_eq!(rfc3339(UNIX_EPOCH + std::time::Duration::from_secs(951_782_400)), "2000-02-29T00:00:00Z");
    }
}
