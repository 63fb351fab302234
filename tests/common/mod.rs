//! Helpers shared by the end-to-end tests: child processes of the real `magail` binary that
//! are killed when dropped, `/metrics` scraping, a gRPC test client, bounded waits.
#![allow(dead_code, clippy::unwrap_used)]

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use magail_proto::v1;
use magail_proto::{Ending, TrajectoryBuilder, TrajectoryHeader};

pub const TOKEN: &str = "e2e-token";

/// Arguments of a `magail learner` on the tiny preset: `iterations` GAIL iterations into the
/// run directory `run`, listening on `listen` (loopback), then `extra`.
pub fn tiny_learner_args<'a>(
    iterations: &'a str,
    listen: &'a str,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut v = vec![
        "learner",
        "--preset",
        "tiny",
        "--iterations",
        iterations,
        "--run-dir",
        "run",
        "--listen",
        listen,
    ];
    v.extend_from_slice(extra);
    v
}

/// A child process that is killed (and reaped) when dropped, with its output collected.
pub struct Proc {
    pub name: &'static str,
    pub child: Child,
    lines: mpsc::Receiver<String>,
    log: Arc<Mutex<Vec<String>>>,
}

impl Proc {
    pub fn spawn(name: &'static str, args: &[&str], dir: &Path, token: Option<&str>) -> Proc {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_magail"));
        cmd.args(args)
            .current_dir(dir)
            .env("NO_COLOR", "1")
            .env_remove("MAGAIL_TOKEN")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(t) = token {
            cmd.env("MAGAIL_TOKEN", t);
        }
        let mut child = cmd.spawn().expect("the magail binary starts");
        let (tx, lines) = mpsc::channel();
        let log = Arc::new(Mutex::new(Vec::new()));
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        for (stream, tx) in [
            (Box::new(out) as Box<dyn Read + Send>, Some(tx)),
            (Box::new(err) as Box<dyn Read + Send>, None),
        ] {
            let log = Arc::clone(&log);
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    log.lock().unwrap().push(line.clone());
                    if let Some(tx) = &tx {
                        let _ = tx.send(line);
                    }
                }
            });
        }
        Proc {
            name,
            child,
            lines,
            log,
        }
    }

    /// The rest of the first stdout line starting with `prefix`, waiting at most `limit`.
    pub fn wait_line(&mut self, prefix: &str, limit: Duration) -> String {
        let deadline = Instant::now() + limit;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    if let Some(rest) = l.strip_prefix(prefix) {
                        return rest.trim().to_string();
                    }
                }
                Err(_) => panic!(
                    "{} printed no line starting with {prefix:?} within {limit:?}:\n{}",
                    self.name,
                    self.text()
                ),
            }
        }
    }

    pub fn text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    /// Waits for the process to exit by itself.
    pub fn wait_exit(&mut self, limit: Duration) -> std::process::ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return st;
            }
            if Instant::now() > deadline {
                panic!(
                    "{} did not exit within {limit:?}:\n{}",
                    self.name,
                    self.text()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn terminate(&self) {
        self.signal("-TERM");
    }

    /// Sends a signal by name, e.g. `-INT` (what Ctrl-C sends).
    pub fn signal(&self, sig: &str) {
        let _ = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status();
    }

    /// The TCP addresses this process listens on (Linux: its socket inodes in /proc/PID/fd
    /// matched against the LISTEN rows of /proc/net/tcp and tcp6), as `ip:port` strings.
    pub fn listening(&self) -> Vec<String> {
        let pid = self.child.id();
        let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .filter_map(|e| std::fs::read_link(e.path()).ok())
                    .filter_map(|l| {
                        l.to_str()
                            .and_then(|s| s.strip_prefix("socket:["))
                            .map(|s| s.trim_end_matches(']').to_string())
                    })
                    .collect()
            })
            .unwrap_or_default();
        let mut out = Vec::new();
        for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
            let Ok(text) = std::fs::read_to_string(table) else {
                continue;
            };
            for row in text.lines().skip(1) {
                let f: Vec<&str> = row.split_whitespace().collect();
                if f.len() < 10 || f[3] != "0A" || !inodes.iter().any(|i| i == f[9]) {
                    continue;
                }
                out.push(decode_proc_addr(f[1]));
            }
        }
        out.sort();
        out
    }
}

/// `0100007F:1F90` (little-endian IPv4 hex, port hex) → `127.0.0.1:8080`; IPv6 rows are
/// rendered as the hex they are.
fn decode_proc_addr(s: &str) -> String {
    let (ip, port) = s.split_once(':').unwrap_or((s, "0"));
    let port = u16::from_str_radix(port, 16).unwrap_or(0);
    if ip.len() == 8 {
        let v = u32::from_str_radix(ip, 16).unwrap_or(0).to_le_bytes();
        format!("{}.{}.{}.{}:{port}", v[0], v[1], v[2], v[3])
    } else {
        format!("[{ip}]:{port}")
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// One `/metrics` page, or `None` when nothing answers (the process is gone) or the answer is
/// not a whole 200 response.
pub fn try_scrape(addr: &str) -> Option<String> {
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: test\r\n\r\n")
        .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    out.starts_with("HTTP/1.1 200 OK").then_some(out)
}

pub fn scrape(addr: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).expect("connect to /metrics");
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: test\r\n\r\n")
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(out.starts_with("HTTP/1.1 200 OK"), "{out}");
    out
}

/// The value of an unlabelled (or exactly labelled) sample.
pub fn sample(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series).and_then(|r| r.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("no sample {series} in\n{text}"))
        .trim()
        .parse()
        .unwrap()
}

pub type Client = magail_client::LearnerConnection;

pub async fn client(addr: &str, token: Option<&str>) -> Client {
    let opts = magail_client::ConnectOptions {
        token: token.map(str::to_string),
        connect_timeout: Some(Duration::from_secs(5)),
        ..Default::default()
    };
    magail_client::Learner::new(&format!("http://{addr}"), &opts)
        .expect("a well-formed learner address")
        .connect()
        .await
        .expect("connect to the learner")
}

pub fn episode(actor_id: u64, sequence: u64, version: u64, frames: usize) -> v1::Trajectory {
    let header = TrajectoryHeader {
        actor_id,
        sequence,
        policy_version: version,
        episode_seed: 1000 + sequence,
        obs_dim: magail_sim::N_FEATURES,
        action_dim: 3,
        latent_code: None,
    };
    let mut b = TrajectoryBuilder::new(header, frames).unwrap();
    for _ in 0..frames {
        b.push_frame(
            &[0.1; magail_sim::N_FEATURES],
            &[0.0, 0.5, 0.0],
            -1.0,
            &magail_sim::FrameInfo::default(),
        )
        .unwrap();
    }
    b.finish(Ending::TimeLimit, 0.01)
}

pub async fn status(c: &mut Client) -> v1::StatusResponse {
    c.status(v1::StatusRequest {}).await.unwrap().into_inner()
}

pub async fn wait_status(
    c: &mut Client,
    limit: Duration,
    what: &str,
    ok: impl Fn(&v1::StatusResponse) -> bool,
) -> v1::StatusResponse {
    let deadline = Instant::now() + limit;
    loop {
        let s = status(c).await;
        if ok(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "{what} within {limit:?}: {s:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

impl Proc {
    /// SIGKILL: the process gets no chance to clean up.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Whether the process is still running.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().ok().flatten().is_none()
    }

    /// Waits until the collected output (stdout and stderr) contains `needle`.
    pub fn wait_text(&self, needle: &str, limit: Duration) {
        let deadline = Instant::now() + limit;
        while !self.text().contains(needle) {
            assert!(
                Instant::now() < deadline,
                "{} never printed {needle:?} within {limit:?}:\n{}",
                self.name,
                self.text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[allow(async_fn_in_trait)]
pub trait CollectAcks {
    async fn collect_acks(self) -> Vec<v1::TrajectoryAck>;
}

impl CollectAcks for tonic::Streaming<v1::TrajectoryAck> {
    async fn collect_acks(mut self) -> Vec<v1::TrajectoryAck> {
        let mut out = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while let Ok(Some(a)) = tokio::time::timeout(
            deadline.saturating_duration_since(Instant::now()),
            self.message(),
        )
        .await
        .unwrap_or(Ok(None))
        {
            out.push(a);
        }
        out
    }
}
