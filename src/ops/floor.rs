//! The floors `teacher bench` measures a teacher against, in the same run: a bare tonic server
//! with the teacher's proto answering `Advise` with a constant reply, and a bare TCP echo of a
//! 32-byte message. Sequential round trips over one connection each, interleaved in rounds so
//! that a change of machine load hits all three alike, once unpinned and once pinned (every
//! thread of the client, the floors and the teacher on one CPU). The floors run in a process of
//! their own (`teacher bench-floors`, [`serve`]), as the teacher does, so that a pinned call
//! switches processes alike on all three. The teacher's latency is then a ratio to what tonic
//! and TCP themselves cost on this machine, not a machine-dependent figure.

use crate::ops::bench::{BenchError, Latency};
use crate::teacher::client::{connect, teacher_client, Client};
use crate::teacher::proto::v1::teacher_server::{Teacher, TeacherServer};
use crate::teacher::proto::v1::{
    AdviseBatchRequest, AdviseBatchResponse, AdviseRequest, AdviseResponse, AdviseResult, BudgetRequest,
    BudgetResponse, DescribeRequest, DescribeResponse,
};
use std::fmt;
use std::pin::Pin;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tonic::{Request, Response, Status, Streaming};

/// Bytes of one TCP echo message (about an `Advise` request's size on the wire).
const ECHO_BYTES: usize = 32;

/// How much to measure.
#[derive(Clone, Copy, Debug)]
pub struct FloorOptions {
    /// Round trips per target per round.
    pub samples: usize,
    /// Rounds; each round measures the teacher, the tonic echo and the TCP echo in turn.
    pub rounds: usize,
    /// Worker threads of the floors' server runtime (give the teacher's `--worker-threads`).
    pub server_threads: usize,
}

/// One setting's latencies.
#[derive(Clone, Debug)]
pub struct Floors {
    /// Whether every thread ran on one CPU.
    pub pinned: bool,
    /// The teacher's uncharged unary `Advise`.
    pub teacher: Latency,
    /// The bare tonic server's `Advise`.
    pub tonic_echo: Latency,
    /// The bare TCP echo.
    pub tcp_echo: Latency,
}

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> BenchError {
    move |source| BenchError::Io { what, source }
}

/// The bare tonic server: `Advise` answers a constant reply, everything else is unimplemented.
struct Echo;

#[tonic::async_trait]
impl Teacher for Echo {
    async fn describe(&self, _: Request<DescribeRequest>) -> Result<Response<DescribeResponse>, Status> {
        Err(Status::unimplemented("echo"))
    }

    async fn advise(&self, request: Request<AdviseRequest>) -> Result<Response<AdviseResponse>, Status> {
        let state = request.into_inner().state;
        Ok(Response::new(AdviseResponse { state, action: 1, budget_left: 41, charged: false }))
    }

    async fn advise_batch(&self, _: Request<AdviseBatchRequest>) -> Result<Response<AdviseBatchResponse>, Status> {
        Err(Status::unimplemented("echo"))
    }

    type AdviseStreamStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<AdviseResult, Status>> + Send>>;

    async fn advise_stream(
        &self,
        _: Request<Streaming<AdviseRequest>>,
    ) -> Result<Response<Self::AdviseStreamStream>, Status> {
        Err(Status::unimplemented("echo"))
    }

    async fn budget(&self, _: Request<BudgetRequest>) -> Result<Response<BudgetResponse>, Status> {
        Err(Status::unimplemented("echo"))
    }
}

async fn tcp_echo(listener: TcpListener) {
    while let Ok((mut stream, _)) = listener.accept().await {
        tokio::spawn(async move {
            let _ = stream.set_nodelay(true);
            let mut buf = [0u8; ECHO_BYTES];
            while stream.read_exact(&mut buf).await.is_ok() {
                if stream.write_all(&buf).await.is_err() {
                    break;
                }
            }
        });
    }
}

/// The floor servers on a runtime of their own (dropped, and so stopped, with this value).
struct Servers {
    runtime: tokio::runtime::Runtime,
    tonic: String,
    tcp: std::net::SocketAddr,
}

/// The line [`serve`] prints once both floors listen: `floors <tonic url> <tcp addr>`.
const READY: &str = "floors";

/// `teacher bench-floors`: serve both floors on `threads` worker threads, print
/// `floors <tonic url> <tcp addr>` on stdout, and stop when stdin closes.
pub fn serve(threads: usize) -> Result<(), BenchError> {
    use std::io::{BufRead, Write};
    let servers = Servers::start(threads)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{READY} {} {}", servers.tonic, servers.tcp)
        .and_then(|()| out.flush())
        .map_err(io("announcing the floors"))?;
    // Returns at end of file (the bench closed its end, or went away).
    let _ = std::io::stdin().lock().lines().count();
    servers.runtime.shutdown_background();
    Ok(())
}

/// The floors served by a child process (`exe bench-floors`), stopped when dropped.
struct FloorProcess {
    child: std::process::Child,
    tonic: String,
    tcp: std::net::SocketAddr,
}

impl FloorProcess {
    fn start(exe: &std::path::Path, threads: usize) -> Result<FloorProcess, BenchError> {
        use std::io::BufRead;
        use std::process::{Command, Stdio};
        let mut child = Command::new(exe)
            .args(["bench-floors", "--server-threads", &threads.max(1).to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(io("starting the floors' process"))?;
        let mut line = String::new();
        let stdout = child.stdout.take().expect("piped");
        let read = std::io::BufReader::new(stdout).read_line(&mut line);
        let announced = read.ok().and_then(|_| {
            let mut words = line.split_whitespace();
            (words.next() == Some(READY)).then_some(())?;
            let tonic = words.next()?.to_string();
            let tcp = words.next()?.parse().ok()?;
            Some((tonic, tcp))
        });
        let Some((tonic, tcp)) = announced else {
            let _ = child.kill();
            let _ = child.wait();
            return Err(BenchError::Unsuitable(format!(
                "{} bench-floors did not announce its floors (it printed {:?})",
                exe.display(),
                crate::text::truncate(line.trim(), 200)
            )));
        };
        Ok(FloorProcess { child, tonic, tcp })
    }
}

impl Drop for FloorProcess {
    fn drop(&mut self) {
        // Closing stdin stops it; a kill makes sure.
        drop(self.child.stdin.take());
        if !matches!(self.child.try_wait(), Ok(Some(_))) {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

impl Servers {
    fn start(threads: usize) -> Result<Servers, BenchError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads.max(1))
            .thread_name("bench-floor")
            .enable_all()
            .build()
            .map_err(io("starting the floors' runtime"))?;
        let (tonic, tcp) = runtime.block_on(async {
            let grpc = TcpListener::bind("127.0.0.1:0").await.map_err(io("binding the tonic echo"))?;
            let tcp = TcpListener::bind("127.0.0.1:0").await.map_err(io("binding the TCP echo"))?;
            let (grpc_addr, tcp_addr) = (
                grpc.local_addr().map_err(io("the tonic echo's address"))?,
                tcp.local_addr().map_err(io("the TCP echo's address"))?,
            );
            tokio::spawn(
                tonic::transport::Server::builder()
                    .add_service(TeacherServer::new(Echo))
                    .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(grpc)),
            );
            tokio::spawn(tcp_echo(tcp));
            Ok::<_, BenchError>((format!("http://{grpc_addr}"), tcp_addr))
        })?;
        Ok(Servers { runtime, tonic, tcp })
    }
}

/// Which CPUs the threads of a process may run on.
struct CpuMask(libc::cpu_set_t);

impl CpuMask {
    /// The calling thread's mask (the one every thread had before any pinning).
    fn current() -> Result<CpuMask, BenchError> {
        // SAFETY: cpu_set_t is plain old data; all zeros is the empty set.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        // SAFETY: the pointer and size describe `set`, which lives for the call.
        let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
        if rc != 0 {
            return Err(BenchError::Io { what: "reading the CPU affinity", source: std::io::Error::last_os_error() });
        }
        Ok(CpuMask(set))
    }

    /// The lowest CPU of this mask alone.
    fn first(&self) -> CpuMask {
        // SAFETY: as in `current`.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        let limit = 8 * std::mem::size_of::<libc::cpu_set_t>();
        // SAFETY: every index is below the set's capacity in bits.
        if let Some(cpu) = (0..limit).find(|&c| unsafe { libc::CPU_ISSET(c, &self.0) }) {
            // SAFETY: `cpu` is below the capacity.
            unsafe { libc::CPU_SET(cpu, &mut set) };
        }
        CpuMask(set)
    }

    /// Apply this mask to every thread of process `pid` (threads it starts later inherit it).
    fn apply(&self, pid: u32) -> Result<(), BenchError> {
        let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).map_err(io("listing a process's threads"))?;
        for task in tasks {
            let task = task.map_err(io("listing a process's threads"))?;
            let Ok(tid) = task.file_name().to_string_lossy().parse::<libc::pid_t>() else { continue };
            // SAFETY: the pointer and size describe `self.0`, which lives for the call.
            let rc = unsafe { libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &self.0) };
            // A thread that ended since the listing is no error.
            let e = std::io::Error::last_os_error();
            if rc != 0 && e.raw_os_error() != Some(libc::ESRCH) {
                return Err(BenchError::Io { what: "setting the CPU affinity", source: e });
            }
        }
        Ok(())
    }
}

/// Time `n` sequential uncharged `Advise` calls.
async fn advise(
    client: &mut Client,
    student: &str,
    fp: &str,
    states: u64,
    n: usize,
    out: &mut Vec<Duration>,
) -> Result<(), BenchError> {
    for i in 0..n as u64 {
        let req = AdviseRequest { student_id: student.to_string(), fingerprint: fp.to_string(), state: i % states };
        let t = Instant::now();
        client.advise(req).await.map_err(|status| BenchError::Rpc { what: "Advise", status })?;
        out.push(t.elapsed());
    }
    Ok(())
}

/// Time `n` TCP echo round trips.
async fn echo(stream: &mut TcpStream, n: usize, out: &mut Vec<Duration>) -> Result<(), BenchError> {
    let mut buf = [7u8; ECHO_BYTES];
    for _ in 0..n {
        let t = Instant::now();
        stream.write_all(&buf).await.map_err(io("TCP echo"))?;
        stream.read_exact(&mut buf).await.map_err(io("TCP echo"))?;
        out.push(t.elapsed());
    }
    Ok(())
}

/// Measure the teacher at `teacher` (a token-less one) against the floors, served by `exe
/// bench-floors` (the `teacher` binary), unpinned and, when the teacher's process id is known
/// (`teacher_pid`), pinned. The calling thread is the client (on a current-thread runtime of
/// its own, as a student's network loop); call it outside any runtime.
pub fn measure(
    exe: &std::path::Path,
    teacher: &str,
    teacher_pid: Option<u32>,
    opts: &FloorOptions,
) -> Result<Vec<Floors>, BenchError> {
    let floors = FloorProcess::start(exe, opts.server_threads)?;
    let client = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(io("starting the client's runtime"))?;
    client.block_on(measure_with(&floors, teacher, teacher_pid, opts))
}

async fn measure_with(
    floors: &FloorProcess,
    teacher: &str,
    teacher_pid: Option<u32>,
    opts: &FloorOptions,
) -> Result<Vec<Floors>, BenchError> {
    let mut client = teacher_client(connect(teacher, None).await?, None)?;
    let d = client
        .describe(DescribeRequest {})
        .await
        .map_err(|status| BenchError::Rpc { what: "Describe", status })?
        .into_inner();
    let states = d.states.min(d.default_budget).max(1);
    let student = format!("floor-{}", std::process::id());
    client
        .advise_batch(AdviseBatchRequest {
            student_id: student.clone(),
            fingerprint: d.fingerprint.clone(),
            states: (0..states).collect(),
        })
        .await
        .map_err(|status| BenchError::Rpc { what: "AdviseBatch (warm-up)", status })?;
    let mut echo_client = teacher_client(connect(&floors.tonic, None).await?, None)?;
    let mut tcp = TcpStream::connect(floors.tcp).await.map_err(io("connecting to the TCP echo"))?;
    tcp.set_nodelay(true).map_err(io("TCP_NODELAY"))?;

    let everywhere = CpuMask::current()?;
    let one = everywhere.first();
    let me = std::process::id();
    let floors_pid = floors.child.id();
    let mut out = Vec::new();
    for pinned in [false, true] {
        if pinned {
            let Some(pid) = teacher_pid else { break };
            for p in [me, floors_pid, pid] {
                one.apply(p)?;
            }
        }
        let (mut t, mut g, mut e) = (Vec::new(), Vec::new(), Vec::new());
        // One untimed round first: connections warm, threads settled on their CPUs.
        let warm = opts.samples.min(200);
        advise(&mut client, &student, &d.fingerprint, states, warm, &mut Vec::new()).await?;
        advise(&mut echo_client, &student, &d.fingerprint, states, warm, &mut Vec::new()).await?;
        echo(&mut tcp, warm, &mut Vec::new()).await?;
        for _ in 0..opts.rounds.max(1) {
            advise(&mut client, &student, &d.fingerprint, states, opts.samples, &mut t).await?;
            advise(&mut echo_client, &student, &d.fingerprint, states, opts.samples, &mut g).await?;
            echo(&mut tcp, opts.samples, &mut e).await?;
        }
        if pinned {
            for p in [Some(me), Some(floors_pid), teacher_pid].into_iter().flatten() {
                everywhere.apply(p)?;
            }
        }
        out.push(Floors {
            pinned,
            teacher: Latency::of(&mut t),
            tonic_echo: Latency::of(&mut g),
            tcp_echo: Latency::of(&mut e),
        });
    }
    Ok(out)
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

impl fmt::Display for Floors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let ratio = |a: Duration, b: Duration| a.as_secs_f64() / b.as_secs_f64().max(1e-12);
        writeln!(
            f,
            "  {}: teacher p50 {:.1} us, bare tonic echo {:.1} us, bare TCP echo {:.1} us; teacher/tonic {:.2}x, tonic/TCP {:.2}x (n={} each)",
            if self.pinned { "pinned to one CPU" } else { "unpinned" },
            us(self.teacher.p50),
            us(self.tonic_echo.p50),
            us(self.tcp_echo.p50),
            ratio(self.teacher.p50, self.tonic_echo.p50),
            ratio(self.tonic_echo.p50, self.tcp_echo.p50),
            self.teacher.n
        )
    }
}
