//! The one harness that starts teachers, for the tests, the demo, figure1, `teacher bench` and
//! the load tools alike: [`TeacherPool`] serves teachers in this process on `127.0.0.1:0`;
//! [`TeacherProcess`] spawns the real `teacher` binary and waits for its `listening on ADDR`
//! line. [`Process`] is any child (a student, say), killed when its handle is dropped, so an
//! aborted run leaves nothing behind.

use super::{serve, ServeError, TeacherConfig};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::TcpListener;
use tokio::process::{Child, Command};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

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
pub struct Process {
    child: Child,
    /// Its pid.
    pub pid: u32,
}

impl Process {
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

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.start_kill();
        let _ = self.child.try_wait();
    }
}

/// A teacher process (see [`TeacherLaunch`]) and the address it listens on.
#[derive(Debug)]
pub struct TeacherProcess {
    /// The process.
    pub process: Process,
    /// `host:port` from its `listening on` line.
    pub addr: String,
}

impl TeacherProcess {
    /// `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// How to start a teacher process: `[wrapper...] exe serve <args>`, environment, where its
/// stderr goes and how long to wait for its `listening on ADDR` line.
#[derive(Clone, Debug)]
pub struct TeacherLaunch {
    exe: PathBuf,
    wrapper: Vec<String>,
    args: Vec<OsString>,
    envs: Vec<(OsString, OsString)>,
    log: Option<PathBuf>,
    timeout: Duration,
}

impl TeacherLaunch {
    /// `exe serve`, stderr discarded, waiting at most 60 s for the address.
    pub fn new(exe: impl Into<PathBuf>) -> TeacherLaunch {
        TeacherLaunch {
            exe: exe.into(),
            wrapper: Vec::new(),
            args: Vec::new(),
            envs: Vec::new(),
            log: None,
            timeout: Duration::from_secs(60),
        }
    }

    /// More arguments after `serve`.
    pub fn args<I, S>(mut self, args: I) -> TeacherLaunch
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    /// One environment variable.
    pub fn env(mut self, key: impl Into<OsString>, value: impl Into<OsString>) -> TeacherLaunch {
        self.envs.push((key.into(), value.into()));
        self
    }

    /// Run the teacher under another program (e.g. `ip netns exec NS`).
    pub fn wrapper(mut self, wrapper: &[String]) -> TeacherLaunch {
        self.wrapper = wrapper.to_vec();
        self
    }

    /// Append the teacher's stderr to `log`.
    pub fn log(mut self, log: impl Into<PathBuf>) -> TeacherLaunch {
        self.log = Some(log.into());
        self
    }

    /// Wait at most `timeout` for the `listening on` line.
    pub fn timeout(mut self, timeout: Duration) -> TeacherLaunch {
        self.timeout = timeout;
        self
    }

    /// Start it and wait for its `listening on ADDR` line.
    pub async fn spawn(&self) -> Result<TeacherProcess, ProcError> {
        let mut cmd = match self.wrapper.split_first() {
            Some((first, rest)) => {
                let mut c = Command::new(first);
                c.args(rest).arg(&self.exe);
                c
            }
            None => Command::new(&self.exe),
        };
        let stderr = match &self.log {
            Some(log) => Stdio::from(log_file(log)?),
            None => Stdio::null(),
        };
        cmd.arg("serve").args(&self.args).envs(self.envs.iter().cloned());
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(stderr);
        let mut child = cmd
            .kill_on_drop(true)
            .spawn()
            .map_err(|source| ProcError::Spawn { program: self.exe.display().to_string(), source })?;
        let pid = child.id().unwrap_or(0);
        let stdout = child.stdout.take().expect("stdout is piped");
        let mut process = Process { child, pid };
        let mut lines = BufReader::new(stdout).lines();
        let shown = self.log.as_ref().map_or_else(|| "not kept".to_string(), |l| l.display().to_string());
        let found = tokio::time::timeout(self.timeout, async {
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
                let status = process.wait().await.ok();
                return Err(ProcError::NotListening { what: format!("exited ({status:?})"), log: shown });
            }
            Err(_) => {
                process.kill().await;
                let what = format!("said nothing for {:?}", self.timeout);
                return Err(ProcError::NotListening { what, log: shown });
            }
        };
        // Keep reading its stdout so that it never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Ok(TeacherProcess { process, addr })
    }
}

/// Teachers served in this process, each on its own `127.0.0.1:0` socket, until [`stop`].
///
/// [`stop`]: TeacherPool::stop
#[derive(Debug, Default)]
pub struct TeacherPool {
    urls: Vec<String>,
    stops: Vec<Option<oneshot::Sender<()>>>,
    tasks: Vec<JoinHandle<Result<(), ServeError>>>,
}

impl TeacherPool {
    /// Start one teacher per configuration.
    pub async fn start(configs: impl IntoIterator<Item = TeacherConfig>) -> std::io::Result<TeacherPool> {
        let mut pool = TeacherPool::default();
        for config in configs {
            pool.add(config).await?;
        }
        Ok(pool)
    }

    /// Start one more teacher; its `http://ADDR`.
    pub async fn add(&mut self, config: TeacherConfig) -> std::io::Result<String> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let (tx, rx) = oneshot::channel::<()>();
        self.tasks.push(tokio::spawn(serve(listener, config, async {
            let _ = rx.await;
        })));
        self.stops.push(Some(tx));
        self.urls.push(url.clone());
        Ok(url)
    }

    /// The teachers' `http://ADDR`s, in the order they were started.
    pub fn urls(&self) -> &[String] {
        &self.urls
    }

    /// Stop every teacher (draining in-flight calls, closing the ledgers) and wait for them;
    /// the first teacher's error, if any failed.
    pub async fn stop(mut self) -> Result<(), ServeError> {
        for tx in self.stops.iter_mut().filter_map(Option::take) {
            let _ = tx.send(());
        }
        let mut first = Ok(());
        for task in self.tasks.drain(..) {
            let result = task.await.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()));
            if first.is_ok() {
                first = result;
            }
        }
        first
    }
}

/// Start `exe <args>` (a student, say) with stdout discarded and stderr appended to `log`.
pub fn spawn_quiet(exe: &Path, args: &[String], log: &Path) -> Result<Process, ProcError> {
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log_file(log)?)
        .kill_on_drop(true)
        .spawn()
        .map_err(|source| ProcError::Spawn { program: exe.display().to_string(), source })?;
    let pid = child.id().unwrap_or(0);
    Ok(Process { child, pid })
}

/// CPU time (user plus system) process `pid` has used so far (`/proc/PID/stat`, in clock ticks
/// of 1/`_SC_CLK_TCK` s, usually 10 ms).
pub fn cpu_time(pid: u32) -> Option<std::time::Duration> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after its end.
    let mut fields = text.get(text.rfind(')')? + 1..)?.split_whitespace();
    // Fields 14 and 15 (utime, stime) are the 12th and 13th after the name.
    let utime: u64 = fields.nth(11)?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (ticks > 0).then(|| std::time::Duration::from_secs_f64((utime + stime) as f64 / ticks as f64))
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

#[cfg(test)]
mod tests {
    #[test]
    fn cpu_time_reads_this_process_and_refuses_a_missing_one() {
        // Burn a little CPU so that at least one clock tick has certainly been counted.
        let mut x = 0u64;
        let start = std::time::Instant::now();
        while start.elapsed() < std::time::Duration::from_millis(30) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let t = super::cpu_time(std::process::id()).expect("this process's /proc/PID/stat");
        assert!(t > std::time::Duration::ZERO, "{t:?}");
        assert_eq!(super::cpu_time(u32::MAX), None);
    }
}
