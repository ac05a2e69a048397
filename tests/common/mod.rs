//! Helpers shared by the teacher's integration tests: in-process teachers on 127.0.0.1:0,
//! the real `teacher` binary as a child process, test certificates, health waits and a
//! throwaway PostgreSQL server.
#![allow(dead_code)]

use policy_advice::teacher::client::{connect, teacher_client, Client, ClientTls};
use policy_advice::teacher::harness::{TeacherLaunch, TeacherPool, TeacherProcess};
use policy_advice::teacher::proto::v1::{AdviseRequest, DescribeRequest};
use policy_advice::teacher::TeacherConfig;
use std::net::SocketAddr;
use std::time::Duration;

/// An in-process teacher serving on a real socket (a [`TeacherPool`] of one).
pub struct Running {
    pub addr: SocketAddr,
    pool: TeacherPool,
}

impl Running {
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Connect a token-less plaintext client.
    pub async fn client(&self) -> Client {
        self.client_with(None).await
    }

    pub async fn client_with(&self, token: Option<&str>) -> Client {
        client_of(&self.url(), token).await
    }

    /// Signal shutdown and wait until the teacher has stopped and closed its ledger.
    pub async fn stop(self) {
        self.pool.stop().await.expect("serve");
    }
}

/// A plaintext client of the teacher at `url`.
pub async fn client_of(url: &str, token: Option<&str>) -> Client {
    teacher_client(connect(url, None).await.expect("connect"), token).expect("client")
}

/// Start `serve` on 127.0.0.1:0.
pub async fn start(config: TeacherConfig) -> Running {
    let pool = TeacherPool::start([config]).await.expect("bind");
    let addr = pool.urls()[0].strip_prefix("http://").unwrap().parse().unwrap();
    Running { addr, pool }
}

/// The fingerprint a teacher reports.
pub async fn fingerprint(c: &mut Client) -> String {
    c.describe(DescribeRequest {}).await.expect("describe").into_inner().fingerprint
}

pub fn ask(student: &str, fingerprint: &str, state: u64) -> AdviseRequest {
    AdviseRequest { student_id: student.into(), fingerprint: fingerprint.into(), state }
}

/// A test PKI: a CA, a server certificate for localhost / 127.0.0.1, a client certificate.
pub struct Pki {
    pub ca: String,
    pub server_cert: String,
    pub server_key: String,
    pub client_cert: String,
    pub client_key: String,
}

impl Pki {
    pub fn new() -> Pki {
        use rcgen::{
            BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose,
        };
        let ca_key = KeyPair::generate().unwrap();
        let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params.distinguished_name.push(DnType::CommonName, "policy-advice test CA");
        ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        let ca = ca_params.self_signed(&ca_key).unwrap();

        let server_key = KeyPair::generate().unwrap();
        let mut sp = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        sp.distinguished_name.push(DnType::CommonName, "teacher");
        sp.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
        let server = sp.signed_by(&server_key, &ca, &ca_key).unwrap();

        let client_key = KeyPair::generate().unwrap();
        let mut cp = CertificateParams::new(Vec::<String>::new()).unwrap();
        cp.distinguished_name.push(DnType::CommonName, "student");
        cp.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        let client = cp.signed_by(&client_key, &ca, &ca_key).unwrap();

        Pki {
            ca: ca.pem(),
            server_cert: server.pem(),
            server_key: server_key.serialize_pem(),
            client_cert: client.pem(),
            client_key: client_key.serialize_pem(),
        }
    }

    pub fn client_tls(&self, with_identity: bool) -> ClientTls {
        ClientTls {
            ca: Some(self.ca.clone().into_bytes()),
            identity: with_identity
                .then(|| (self.client_cert.clone().into_bytes(), self.client_key.clone().into_bytes())),
            domain: Some("localhost".into()),
        }
    }
}

pub fn teacher_exe() -> &'static str {
    env!("CARGO_BIN_EXE_teacher")
}

/// Spawn `teacher serve --listen 127.0.0.1:0 --log warn <args>` and wait for its address.
pub async fn spawn_teacher(args: &[&str], envs: &[(&str, &str)]) -> TeacherProcess {
    let launch = envs.iter().fold(
        TeacherLaunch::new(teacher_exe()).args(["--listen", "127.0.0.1:0"]).args(args).args(["--log", "warn"]),
        |l, (k, v)| l.env(k, v),
    );
    launch.spawn().await.expect("spawn teacher")
}

/// A liveness bound, not a timing assertion: on a loaded 2-core machine an answer takes
/// milliseconds; a starved teacher never answers.
pub const LIVE: Duration = Duration::from_secs(10);

/// Wait (through the health service's Watch stream, no polling) until the teacher reports `want`.
pub async fn wait_health(url: &str, want: tonic_health::pb::health_check_response::ServingStatus) {
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    let mut h = HealthClient::new(connect(url, None).await.unwrap());
    let mut watch =
        h.watch(HealthCheckRequest { service: "advice.v1.Teacher".into() }).await.expect("watch").into_inner();
    tokio::time::timeout(LIVE, async {
        loop {
            let s = watch.message().await.expect("health stream").expect("health update");
            if s.status() == want {
                break;
            }
        }
    })
    .await
    .unwrap_or_else(|_| panic!("health never became {want:?}"));
}

/// A throwaway PostgreSQL server in `dir` (see `policy_advice::teacher::ledger::pg_cluster`), or `None`
/// with a skip line when PostgreSQL is not installed. Under CI (`CI=true`) a missing
/// PostgreSQL fails the test: `.ci/run` installs it.
pub fn postgres(dir: &std::path::Path, test: &str) -> Option<policy_advice::teacher::ledger::pg_cluster::LocalCluster> {
    use policy_advice::teacher::ledger::pg_cluster;
    if pg_cluster::binaries().is_none() {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(!ci, "CI=true but PostgreSQL is not installed (apt-get install postgresql; .ci/run installs it)");
        eprintln!("SKIP {test}: PostgreSQL is not installed (apt-get install postgresql, or set PG_BIN)");
        return None;
    }
    Some(pg_cluster::LocalCluster::start(dir, false).expect("start a local PostgreSQL"))
}
