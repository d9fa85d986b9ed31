//! Harness for the end-to-end tests: real `tandem` and `tandem-worker`
//! processes on loopback, a tiny training problem, status polling over
//! the real protocol, and a moto S3 server when a test needs one.
//!
//! The binaries are the ones `cargo test --workspace` builds beside the
//! test executable (the coordinator's and the worker's own integration
//! tests make cargo build them).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tandem::Config;
use tandem_proto::pb;

pub const TOKEN: &str = "e2e-test-token";

/// One scenario at a time: they measure lease expiry in wall time, and two
/// at once on a 2-core machine would blur every timeout.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is missing: run the tests with `cargo test --workspace` (it builds the binaries)",
        p.display()
    );
    p
}

pub fn tandem_bin() -> PathBuf {
    bin("tandem")
}

pub fn worker_bin() -> PathBuf {
    let p = bin("tandem-worker");
    // The fault scenarios need the worker's test hooks (TANDEM_CHAOS,
    // TANDEM_TEST_TASK_DELAY_MS), which only a test build of it has: a
    // binary left by a plain `cargo build` would ignore them silently.
    static HOOKS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let hooks = *HOOKS.get_or_init(|| {
        Command::new(&p)
            .args(["--chaos", "none", "--version"])
            .output()
            .is_ok_and(|o| o.status.success())
    });
    assert!(
        hooks,
        "{} has no test hooks (the `test-hooks` feature; a plain `cargo build` leaves them out): \
         run the tests with `cargo test --workspace`, which builds it with them",
        p.display()
    );
    p
}

/// `tandem ARGS`, waited for.
pub fn tandem(args: &[&str]) -> std::process::Output {
    std::process::Command::new(tandem_bin())
        .args(args)
        .output()
        .expect("run tandem")
}

/// The stdout of a run that must have succeeded (else both streams in the panic).
pub fn ok(o: &std::process::Output) -> String {
    assert!(
        o.status.success(),
        "failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The policy digest a `tandem train` or `policy show` printed (`digest <hex>`).
pub fn digest(stdout: &str) -> String {
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("digest "))
        .expect("a digest line")
        .trim()
        .to_string()
}

/// The quick preset shrunk to seconds: 3 steps, a 3-roll set, 16 cells of
/// 120 points. Its tasks take microseconds, so the workers the harness
/// starts are paced ([`TASK_DELAY_MS`]) to keep steps long enough for the
/// fault scenarios to act mid-step.
pub fn tiny_config(seed: u64) -> Config {
    let mut c = tiny_preset(seed);
    c.uav.roll_set_deg = vec![-15.0, 0.0, 15.0];
    c.partition.points_per_cell = 120;
    // The transient start's rolls must be in the smaller roll set.
    c.evaluation.transient_z0[3] = 0.0;
    c.evaluation.transient_z0[7] = 0.0;
    c.validate().expect("tiny config is valid");
    c
}

/// The tests' one small problem, the `tiny` preset (3 steps, 16 cells of
/// 150 points, 10 roll trajectories, quick's models), with `seed`.
pub fn tiny_preset(seed: u64) -> Config {
    let mut c = Config::preset("tiny").expect("tiny preset");
    c.seed = seed;
    c
}

/// [`tiny_preset`] written to `dir/NAME`; its path.
pub fn write_tiny_preset(dir: &Path, name: &str, seed: u64) -> String {
    let p = dir.join(name);
    std::fs::write(&p, tiny_preset(seed).to_toml()).expect("write config");
    p.to_string_lossy().into_owned()
}

/// `tiny_config` with a small uncoordinated grid (25 x 25 positions, 8
/// headings, 3 rolls, the quick speeds) split into many chunks, sized so a
/// step lasts long enough for the fault tests to act mid-step.
pub fn tiny_uncoordinated_config(seed: u64) -> Config {
    let mut c = tiny_config(seed);
    c.uncoordinated.position_max = 60.0;
    c.uncoordinated.position_step = 5.0;
    c.uncoordinated.heading_step_deg = 45.0;
    c.uncoordinated.speed_step = 1.0;
    c.uncoordinated.samples = 300;
    c.uncoordinated.horizon = Some(3);
    c.uncoordinated.chunk_states = 2000;
    c.validate().expect("tiny uncoordinated config is valid");
    c
}

/// The uncoordinated policy digest of the library's in-process `solve`.
pub fn reference_uncoordinated_digest(cfg: &Config) -> String {
    let lib = tandem::RollLibrary::for_config(cfg).expect("roll library");
    let ctx = tandem::uncoordinated::UncoordinatedContext::new(cfg, &lib).expect("context");
    tandem::uncoordinated::solve(&ctx, &|_| {})
        .expect("solve")
        .digest()
}

pub fn write_config(dir: &Path, cfg: &Config) -> PathBuf {
    let p = dir.join("tiny.toml");
    std::fs::write(&p, cfg.to_toml()).expect("write config");
    p
}

/// The digest the library's single-process backward pass gives.
pub fn reference_digest(cfg: &Config) -> String {
    let lib = tandem::RollLibrary::for_config(cfg).expect("roll library");
    let ctx = tandem::rmc::training::TrainingContext::new(cfg, &lib).expect("context");
    ctx.backward_pass(&|_| {}, &mut |_, _| {})
        .expect("backward pass")
        .digest()
}

/// A CA and a server certificate it signs for 127.0.0.1 and localhost
/// (webpki refuses a CA as leaf), made with the system `openssl`:
/// (certificate, key, CA) paths under `dir`.
pub fn tls_files(dir: &Path) -> (String, String, String) {
    let p = |n: &str| dir.join(n).to_string_lossy().into_owned();
    std::fs::write(p("ext.cnf"), "subjectAltName=IP:127.0.0.1,DNS:localhost\n").unwrap();
    // A CA, and a server certificate it signs (webpki refuses a CA as leaf).
    let steps: [Vec<String>; 3] = [
        [
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=tandem-test-ca",
            "-keyout",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([p("ca.key"), "-out".into(), p("ca.pem")])
        .collect(),
        [
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            "/CN=127.0.0.1",
            "-keyout",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([p("key.pem"), "-out".into(), p("req.csr")])
        .collect(),
        ["x509", "-req", "-days", "1", "-CAcreateserial", "-in"]
            .iter()
            .map(|s| s.to_string())
            .chain([
                p("req.csr"),
                "-CA".into(),
                p("ca.pem"),
                "-CAkey".into(),
                p("ca.key"),
            ])
            .chain(["-out".into(), p("cert.pem"), "-extfile".into(), p("ext.cnf")])
            .collect(),
    ];
    for args in steps {
        let made = std::process::Command::new("openssl")
            .args(&args)
            .output()
            .expect("run openssl");
        assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    }
    (p("cert.pem"), p("key.pem"), p("ca.pem"))
}

/// Fast timing so faults resolve in a second or two.
pub const FAST: &[&str] = &[
    "--heartbeat-ms",
    "100",
    "--worker-timeout-ms",
    "1500",
    "--lease-ttl-ms",
    "1500",
    "--checkpoint-ms",
    "100",
    "--lease-tasks",
    "8",
];

/// What a started train command did.
pub enum Started {
    Listening(Coordinator),
    /// The job was complete: reported with its digest, nothing served.
    Complete {
        digest: String,
    },
}

pub struct Coordinator {
    child: Child,
    pub url: String,
    pub port: u16,
    log: Arc<Mutex<String>>,
    stdout: Option<std::process::ChildStdout>,
}

impl Coordinator {
    /// `tandem train --workers 0` with `args`, on `listen` (port 0: any).
    /// A process that exits before announcing its address is reported and
    /// started once more (seen once under heavy load, with no output; the
    /// report keeps it visible).
    pub fn start(args: &[&str], listen: &str, env: &[(&str, &str)]) -> Coordinator {
        match Self::start_or_complete(args, listen, env) {
            Started::Listening(c) => c,
            Started::Complete { digest } => panic!("the job was already complete (digest {digest})"),
        }
    }

    /// As `start`, but a job that is already complete (the train command
    /// then reports its digest and exits without listening) is a result,
    /// not a failure: a resume after a kill that landed too late.
    pub fn start_or_complete(args: &[&str], listen: &str, env: &[(&str, &str)]) -> Started {
        match Self::try_start(args, listen, env) {
            Ok(c) => c,
            Err(first) => {
                eprintln!("coordinator start failed, retrying once: {first}");
                Self::try_start(args, listen, env).unwrap_or_else(|e| panic!("{e}"))
            }
        }
    }

    fn try_start(args: &[&str], listen: &str, env: &[(&str, &str)]) -> Result<Started, String> {
        let mut cmd = Command::new(tandem_bin());
        cmd.arg("train")
            .args(["--workers", "0", "--listen", listen, "--log-lines"])
            .args(FAST)
            .args(args)
            .env("TANDEM_TOKEN", TOKEN)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("start tandem train");
        let stderr = child.stderr.take().expect("stderr");
        let log = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        {
            let log = Arc::clone(&log);
            std::thread::spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    if let Some(rest) = line.split("coordinator listening on ").nth(1) {
                        let url = rest.split_whitespace().next().unwrap_or("").to_string();
                        let _ = tx.send(url);
                    }
                    let mut l = log.lock().unwrap();
                    l.push_str(&line);
                    l.push('\n');
                }
            });
        }
        let url = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(u) => u,
            Err(e) => {
                let _ = child.kill();
                let status = child.wait();
                let mut out = String::new();
                if let Some(mut o) = child.stdout.take() {
                    use std::io::Read;
                    let _ = o.read_to_string(&mut out);
                }
                let complete = out
                    .lines()
                    .find(|l| l.contains(" is complete "))
                    .and_then(|l| l.split("policy digest ").nth(1));
                if let (Some(d), Ok(st)) = (complete, &status) {
                    if st.success() {
                        return Ok(Started::Complete {
                            digest: d.trim().to_string(),
                        });
                    }
                }
                return Err(format!(
                    "coordinator did not start ({e:?}, exit {status:?}):\n{}",
                    log.lock().unwrap()
                ));
            }
        };
        let port = url.rsplit(':').next().and_then(|p| p.parse().ok()).expect("port");
        let stdout = child.stdout.take();
        Ok(Started::Listening(Coordinator {
            child,
            url,
            port,
            log,
            stdout,
        }))
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    pub fn status(&self) -> Option<pb::StatusReply> {
        status(&self.url)
    }

    /// Polls until `pred(status)` holds.
    pub fn wait_for(&self, what: &str, timeout: Duration, pred: impl Fn(&pb::StatusReply) -> bool) {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(s) = self.status() {
                if pred(&s) {
                    return;
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!(
            "timed out waiting for {what}; last status {:?}\nlog:\n{}",
            self.status(),
            self.log()
        );
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Sends `sig` (e.g. `TERM`) to the coordinator process.
    pub fn signal(&self, sig: &str) {
        send_signal(&self.child, sig);
    }

    /// Waits for the job to end; returns the exit status and the digest.
    pub fn finish(mut self, timeout: Duration) -> (ExitStatus, Option<String>, String) {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                panic!("coordinator did not finish in {timeout:?}; log:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let mut out = String::new();
        if let Some(mut s) = self.stdout.take() {
            use std::io::Read;
            let _ = s.read_to_string(&mut out);
        }
        // Let the log reader drain.
        std::thread::sleep(Duration::from_millis(100));
        let digest = out
            .lines()
            .find_map(|l| l.strip_prefix("digest "))
            .map(String::from);
        (status, digest, self.log())
    }
}

impl Drop for Coordinator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `kill -SIG` of a child process (`TERM`, `STOP`, ...).
fn send_signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(ok.success(), "kill -{sig} failed");
}

/// A `tandem-worker` process; killed when dropped.
pub struct WorkerProc {
    pub child: Child,
}

/// Milliseconds every task of a harness worker also sleeps: the tiny job
/// then takes about 10 s on one worker, a step about 1 s on two, so a kill,
/// a freeze or a lease expiry lands mid-step on any machine (the job's own
/// compute finishes in well under a second).
pub const TASK_DELAY_MS: &str = "10";

impl WorkerProc {
    pub fn start(url: &str, env: &[(&str, &str)], extra: &[&str]) -> WorkerProc {
        let mut cmd = Command::new(worker_bin());
        cmd.args([
            "--coordinator",
            url,
            "--threads",
            "1",
            "--max-tasks",
            "8",
            "--give-up-after",
            "60",
        ])
        .args(extra)
        .env("TANDEM_TOKEN", TOKEN)
        .env("TANDEM_TEST_TASK_DELAY_MS", TASK_DELAY_MS)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        WorkerProc {
            child: cmd.spawn().expect("start tandem-worker"),
        }
    }

    pub fn signal(&self, sig: &str) {
        send_signal(&self.child, sig);
    }

    /// Waits for exit; returns (status, stderr).
    pub fn wait(mut self, timeout: Duration) -> (ExitStatus, String) {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                let mut err = String::new();
                if let Some(mut e) = self.child.stderr.take() {
                    use std::io::Read;
                    let _ = e.read_to_string(&mut err);
                }
                return (s, err);
            }
            assert!(t0.elapsed() < timeout, "worker did not exit in {timeout:?}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for WorkerProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime")
}

/// The client [`client`] returns.
pub use tandem_proto::Client;

/// Asks for up to `max_tasks` tasks until a lease is granted (the
/// coordinator answers "wait" while it opens the job or between steps).
pub async fn lease_granted(cl: &mut Client, worker_id: u64, max_tasks: u32) -> pb::Lease {
    loop {
        let r = cl
            .lease(pb::LeaseRequest { worker_id, max_tasks })
            .await
            .expect("lease")
            .into_inner();
        match r.outcome {
            Some(pb::lease_reply::Outcome::Lease(l)) => return l,
            _ => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
}

/// A raw protocol client with the given token (the workers' own setup).
pub async fn client(url: &str, token: &str) -> Client {
    tandem_proto::connect(url, None, token).await.expect("connect")
}

/// One status poll; `None` if the coordinator does not answer. Not via
/// `connect`: a poll uses a short connect timeout, so waiting on a killed
/// or restarting coordinator does not stall.
pub fn status(url: &str) -> Option<pb::StatusReply> {
    runtime().block_on(async {
        let ch = tonic::transport::Endpoint::from_shared(url.to_string())
            .ok()?
            .connect_timeout(Duration::from_millis(500))
            .connect()
            .await
            .ok()?;
        let mut c = pb::coordinator_client::CoordinatorClient::with_interceptor(
            ch,
            tandem_proto::AddToken::new(TOKEN).ok()?,
        );
        c.status(pb::StatusRequest {}).await.ok().map(|r| r.into_inner())
    })
}

/// A moto S3 server on a free loopback port, with a fresh bucket.
pub struct S3Server {
    child: Child,
    pub endpoint: String,
}

impl S3Server {
    /// Starts moto's S3 server on one thread (`tests/moto_serial.py`: a
    /// conditional put is then atomic, as on S3), installing `moto[server]`
    /// into `target/ci-venv` first if no Python here has it.
    pub fn start() -> S3Server {
        let python = moto_python();
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/moto_serial.py");
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").expect("free port");
            l.local_addr().expect("addr").port()
        };
        let child = Command::new(&python)
            .args([script, "127.0.0.1", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {script} with {} ({e})", python.display()));
        let endpoint = format!("http://127.0.0.1:{port}");
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "moto S3 server did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        S3Server { child, endpoint }
    }

    /// The environment a process needs to use this server.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_ACCESS_KEY_ID", "test".into()),
            ("AWS_SECRET_ACCESS_KEY", "test".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }

    /// Creates a bucket through moto's REST API (a plain HTTP PUT).
    pub fn create_bucket(&self, name: &str) {
        use std::io::{Read, Write};
        let addr = self.endpoint.trim_start_matches("http://");
        let mut s = std::net::TcpStream::connect(addr).expect("connect moto");
        write!(
            s,
            "PUT /{name} HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        .expect("write");
        let mut resp = String::new();
        let _ = s.read_to_string(&mut resp);
        // HTTP/1.0 from a one-thread server (tests/moto_serial.py).
        assert!(
            resp.starts_with("HTTP/1.1 200") || resp.starts_with("HTTP/1.0 200"),
            "create bucket: {resp}"
        );
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The pin `.ci/run` installs too.
const MOTO: &str = "moto[server]==5.2.5";

/// A Python interpreter that imports moto: `target/ci-venv`'s (where
/// `.ci/run` installs it), else `python3`'s, else the venv after
/// installing moto into it.
fn moto_python() -> PathBuf {
    let has_moto = |py: &Path| {
        Command::new(py)
            .args(["-c", "import moto.moto_server.werkzeug_app, werkzeug"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false)
    };
    let target = tandem_bin()
        .parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf();
    let venv = target.join("ci-venv");
    let py = venv.join("bin").join("python");
    if has_moto(&py) {
        return py;
    }
    if has_moto(Path::new("python3")) {
        return PathBuf::from("python3");
    }
    let run = |cmd: &mut Command| cmd.status().map(|s| s.success()).unwrap_or(false);
    let made = (py.exists() || run(Command::new("python3").args(["-m", "venv"]).arg(&venv)))
        && run(Command::new(&py).args(["-m", "pip", "install", "-q", MOTO]));
    assert!(
        made && has_moto(&py),
        "cannot install {MOTO} into {} (needs python3 with venv and PyPI)",
        venv.display()
    );
    py
}

/// Generous bound on any one scenario step (a slow CI machine).
pub const LONG: Duration = Duration::from_secs(600);

/// A scenario's inputs: a config file in a temporary directory, a file
/// store beside it, and the digest the single-process library gives.
pub struct Setup {
    _dir: tempfile::TempDir,
    pub config: String,
    pub store: String,
    pub reference: String,
}

impl Setup {
    /// Writes `cfg`; the reference is computed from the file read back, as
    /// the coordinator reads it.
    pub fn new(cfg: &Config, reference: impl Fn(&Config) -> String) -> Setup {
        let dir = tempfile::tempdir().expect("temporary directory");
        let path = write_config(dir.path(), cfg);
        let cfg = Config::from_file(&path).expect("the written config reads back");
        Setup {
            reference: reference(&cfg),
            config: path.to_string_lossy().into_owned(),
            store: dir.path().join("store").to_string_lossy().into_owned(),
            _dir: dir,
        }
    }
}

/// The newest manifest of `job` in the file store at `store` (names sort
/// by version), as JSON; `None` if the job has none yet.
pub fn latest_manifest(store: &str, job: &str) -> Option<serde_json::Value> {
    let dir = std::path::Path::new(store)
        .join("jobs")
        .join(job)
        .join("manifest");
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    names.sort();
    let text = std::fs::read_to_string(names.last()?).ok()?;
    serde_json::from_str(&text).ok()
}

/// Whether the newest manifest of `job` holds checkpointed tasks of a
/// step after at least one committed step.
pub fn has_mid_step_checkpoint(store: &str, job: &str) -> bool {
    latest_manifest(store, job).is_some_and(|m| {
        m.get("in_progress").is_some() && m["steps"].as_object().is_some_and(|s| !s.is_empty())
    })
}

/// The coordinator SIGKILLed mid-step with 2 workers, then `--resume`d on
/// the same port (the workers reconnect by themselves): the job must
/// finish with the reference digest and resume from its checkpoints.
/// `args(job)` are the train arguments; `mid_step` says when to kill.
///
/// The kill must land after a checkpoint of the step in progress and
/// before the step commits; on a loaded machine either edge can be missed,
/// so the scenario is repeated (a new job each time) until one kill lands
/// mid-step. Every attempt must still resume to the reference digest.
pub fn coordinator_crash_resumes(
    s: &Setup,
    args: impl Fn(&str) -> Vec<String>,
    mid_step: impl Fn(&pb::StatusReply) -> bool,
) {
    for attempt in 0..5 {
        let job = format!("crash{attempt}");
        let train = args(&job);
        let train: Vec<&str> = train.iter().map(String::as_str).collect();
        let mut c = Coordinator::start(&train, "127.0.0.1:0", &[]);
        let port = c.port;
        let _a = WorkerProc::start(&c.url, &[], &[]);
        let _b = WorkerProc::start(&c.url, &[], &[]);
        // A finished job lingers and still answers status; that is not
        // mid-step.
        c.wait_for("mid-step", LONG, |st| st.policy_digest.is_empty() && mid_step(st));
        c.kill();
        let checkpointed = has_mid_step_checkpoint(&s.store, &job);
        let mut resume = train.clone();
        resume.push("--resume");
        let c2 = match Coordinator::start_or_complete(&resume, &format!("127.0.0.1:{port}"), &[]) {
            Started::Listening(c2) => c2,
            Started::Complete { digest } => {
                assert_eq!(digest, s.reference);
                eprintln!("attempt {attempt}: the kill landed after the job completed; again");
                continue;
            }
        };
        let (st, digest, log) = c2.finish(LONG);
        assert!(st.success(), "{log}");
        assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
        if checkpointed {
            assert!(log.contains("resumed step from checkpoints"), "{log}");
            // Resuming the finished job reports it, digest and all.
            match Coordinator::start_or_complete(&resume, "127.0.0.1:0", &[]) {
                Started::Complete { digest } => assert_eq!(digest, s.reference),
                Started::Listening(_) => panic!("a complete job was served again"),
            }
            return;
        }
        eprintln!("attempt {attempt}: the kill missed the mid-step window; again");
    }
    panic!("no kill landed between a checkpoint and the step's commit in 5 attempts");
}
