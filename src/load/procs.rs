//! Child processes of the load and fault tools: the real `teacher` and `student` binaries,
//! started with their output going to log files, waited for on events (a teacher's
//! `listening on ADDR` line, a process's exit), and stopped by pid (SIGTERM or SIGKILL). Every
//! child is killed when its handle is dropped, so an aborted run leaves nothing behind.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

/// Errors of starting or stopping a child.
#[derive(Debug, thiserror::Error)]
pub enum ProcError {
    /// The program could not be started.
    #[error("starting {program}: {source}")]
    Spawn {
        /// The program.
        program: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The teacher exited, or said nothing, before listening.
    #[error("teacher {what} before listening (its log: {log})")]
    NotListening {
        /// What happened.
        what: String,
        /// Its stderr log file.
        log: String,
    },
    /// A log file could not be opened.
    #[error("log file {path}: {source}")]
    Log {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Where the `teacher`, `student` and `experiment` binaries are: next to the running program
/// (`target/release/`), unless a folder is given.
pub fn sibling_exe(dir: Option<&Path>, name: &str) -> PathBuf {
    let dir = match dir {
        Some(d) => d.to_path_buf(),
        None => std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    dir.join(name)
}

fn log_file(path: &Path) -> Result<std::fs::File, ProcError> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|source| ProcError::Log { path: path.display().to_string(), source })
}

/// A running child process, killed (SIGKILL) when dropped.
#[derive(Debug)]
pub struct Proc {
    child: Child,
    /// Its pid.
    pub pid: u32,
}

impl Proc {
    /// Send `signal` (e.g. `libc::SIGTERM`) to the child, if it is still running.
    pub fn signal(&mut self, signal: i32) {
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: kill(2) on the pid of our own child, which has not been reaped (try_wait
            // just said it is running), so the pid cannot belong to another process.
            unsafe { libc::kill(self.pid as libc::pid_t, signal) };
        }
    }

    /// SIGKILL the child and reap it.
    pub async fn kill(&mut self) {
        let _ = self.child.start_kill();
        let _ = self.child.wait().await;
    }

    /// SIGTERM the child and wait for it to exit (SIGKILL after `grace`); true if it exited
    /// successfully by itself.
    pub async fn terminate(&mut self, grace: Duration) -> bool {
        self.signal(libc::SIGTERM);
        match tokio::time::timeout(grace, self.child.wait()).await {
            Ok(Ok(status)) => status.success(),
            _ => {
                self.kill().await;
                false
            }
        }
    }

    /// Wait for the child to exit; its exit status.
    pub async fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        self.child.wait().await
    }

    /// The exit status if the child has exited.
    pub fn try_wait(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.start_kill();
        let _ = self.child.try_wait();
    }
}

/// A teacher process and the address it listens on.
#[derive(Debug)]
pub struct TeacherProc {
    /// The process.
    pub proc: Proc,
    /// `host:port` from its `listening on` line.
    pub addr: String,
}

impl TeacherProc {
    /// `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// Start `exe serve <args>` with stderr appended to `log`, and wait (at most `timeout`) for its
/// `listening on ADDR` line. `wrapper` runs it under another program (e.g. `ip netns exec NS`).
pub async fn spawn_teacher(
    wrapper: &[String],
    exe: &Path,
    args: &[String],
    log: &Path,
    timeout: Duration,
) -> Result<TeacherProc, ProcError> {
    let mut cmd = match wrapper.split_first() {
        Some((first, rest)) => {
            let mut c = Command::new(first);
            c.args(rest).arg(exe);
            c
        }
        None => Command::new(exe),
    };
    cmd.arg("serve").args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(log_file(log)?);
    let mut child = cmd
        .kill_on_drop(true)
        .spawn()
        .map_err(|source| ProcError::Spawn { program: exe.display().to_string(), source })?;
    let pid = child.id().unwrap_or(0);
    let stdout = child.stdout.take().expect("stdout is piped");
    let mut proc = Proc { child, pid };
    let mut lines = BufReader::new(stdout).lines();
    let shown = log.display().to_string();
    let found = tokio::time::timeout(timeout, async {
        while let Ok(Some(line)) = lines.next_line().await {
            if let Some(a) = line.strip_prefix("listening on ") {
                return Some(a.trim().to_string());
            }
        }
        None
    })
    .await;
    let addr = match found {
        Ok(Some(a)) => a,
        Ok(None) => {
            let status = proc.wait().await.ok();
            return Err(ProcError::NotListening { what: format!("exited ({status:?})"), log: shown });
        }
        Err(_) => {
            proc.kill().await;
            return Err(ProcError::NotListening { what: format!("said nothing for {timeout:?}"), log: shown });
        }
    };
    // Keep reading its stdout so that it never blocks on a full pipe.
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    Ok(TeacherProc { proc, addr })
}

/// Start `exe <args>` (a student, say) with stdout discarded and stderr appended to `log`.
pub fn spawn_quiet(exe: &Path, args: &[String], log: &Path) -> Result<Proc, ProcError> {
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log_file(log)?)
        .kill_on_drop(true)
        .spawn()
        .map_err(|source| ProcError::Spawn { program: exe.display().to_string(), source })?;
    let pid = child.id().unwrap_or(0);
    Ok(Proc { child, pid })
}

/// Resident set size and its peak (`VmRSS`, `VmHWM` in /proc/PID/status), in bytes.
pub fn rss(pid: u32) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(name))?;
        let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}
