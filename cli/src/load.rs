//! `magail bench load`: a bounded load generator against a real learner process.
//!
//! Starts `magail learner` (this binary) as a child on loopback, then opens `--clients`
//! concurrent actor connections that join and stream synthetic episodes as fast as the
//! learner's in-flight window allows: mostly valid episodes of the current version, and every
//! `--invalid-every`-th one malformed in turn (NaN observation, wrong width, unknown actor).
//! Meanwhile a monitor times gRPC health checks and `/metrics` scrapes and samples the
//! learner's resident memory. At the end every client stops sending and waits (bounded) for
//! the acknowledgements of everything it sent, so "nothing silently dropped" is checked:
//! sent = accepted + rejected-with-a-reason for every client, and the learner's own accepted
//! counter equals the clients' count of accepted acknowledgements.

use anyhow::{Context, Result, anyhow, bail};
use magail_proto::v1::{self, RejectReason};
use magail_proto::{Ending, TrajectoryBuilder, TrajectoryHeader};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tonic::transport::Channel;

#[derive(Debug, clap::Args)]
pub struct LoadArgs {
    /// Concurrent actor connections.
    #[arg(long, default_value_t = 64)]
    pub clients: usize,
    /// How long the clients stream.
    #[arg(long, default_value_t = 60)]
    pub seconds: u64,
    /// Every this many episodes of a client is malformed (0: none).
    #[arg(long, default_value_t = 4)]
    pub invalid_every: u64,
    /// Configuration preset of the learner under load.
    #[arg(long, default_value = "tiny")]
    pub preset: String,
    /// TOML file overriding preset values of the learner (e.g. `[bc] epochs = 1` to reach
    /// the load phase sooner).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory of the learner (default: a fresh directory under the system temp dir,
    /// removed afterwards).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Also write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What the load run measured.
#[derive(Debug, Default, Serialize)]
pub struct LoadReport {
    pub clients: usize,
    pub seconds: f64,
    pub sent: u64,
    pub sent_valid: u64,
    pub sent_invalid: u64,
    pub accepted: u64,
    pub rejected: BTreeMap<String, u64>,
    pub unacknowledged: u64,
    pub learner_accepted: u64,
    pub learner_iterations: u64,
    pub episodes_per_second: f64,
    pub megabytes_per_second: f64,
    pub ack_p50_ms: f64,
    pub ack_p99_ms: f64,
    pub health_checks: u64,
    pub health_max_ms: f64,
    pub metrics_scrapes: u64,
    pub metrics_max_ms: f64,
    pub probe_failures: u64,
    pub peak_rss_mb: f64,
    /// The learner's resident set when the clients started (after setup and BC).
    pub rss_at_start_mb: f64,
    /// ... and when they stopped.
    pub rss_at_end_mb: f64,
    /// The highest resident set sampled in each third of the run (first, middle, last): a
    /// bounded learner plateaus, so the last third is no higher than the middle one.
    pub rss_peak_by_third_mb: Vec<f64>,
    pub client_errors: Vec<String>,
}

#[derive(Debug, Default)]
struct ClientStats {
    sent: u64,
    sent_valid: u64,
    sent_invalid: u64,
    bytes: u64,
    accepted: u64,
    rejected: BTreeMap<String, u64>,
    unacknowledged: u64,
    latencies_ms: Vec<f64>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The learner's peak and current resident set (MiB), from /proc (Linux only).
fn rss_mib(pid: u32) -> Option<(f64, f64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<f64> {
        s.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|r| r.split_whitespace().next())
            .and_then(|kb| kb.parse::<f64>().ok())
            .map(|kb| kb / 1024.0)
    };
    Some((field("VmHWM:")?, field("VmRSS:")?))
}

async fn scrape(addr: &str) -> Result<String> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: load\r\nConnection: close\r\n\r\n")
        .await?;
    let mut out = String::new();
    s.read_to_string(&mut out).await?;
    if !out.starts_with("HTTP/1.1 200") {
        bail!("/metrics answered {:?}", out.lines().next().unwrap_or(""));
    }
    Ok(out)
}

fn template(join: &v1::JoinResponse) -> Result<v1::Trajectory> {
    let spec = join
        .trajectory_spec
        .as_ref()
        .ok_or_else(|| anyhow!("the learner sent no trajectory spec"))?;
    let frames = join
        .rollout
        .as_ref()
        .map_or(16, |r| r.episode_frames as usize)
        .max(1);
    let obs_dim = spec.obs_dim as usize;
    let header = TrajectoryHeader {
        actor_id: join.actor_id,
        sequence: 0,
        policy_version: join.current_version,
        episode_seed: join.actor_id,
        obs_dim,
        action_dim: 3,
        latent_code: None,
    };
    let mut b = TrajectoryBuilder::new(header, frames).map_err(|e| anyhow!("{e}"))?;
    let obs: Vec<f32> = (0..obs_dim).map(|k| (k as f32 * 0.37).sin()).collect();
    for f in 0..frames {
        let steer = ((f as f32) * 0.1).sin() * 0.3;
        b.push_frame(
            &obs,
            &[steer, 0.5, 0.0],
            -1.5,
            &magail_sim::FrameInfo::default(),
        )
        .map_err(|e| anyhow!("{e}"))?;
    }
    Ok(b.finish(Ending::TimeLimit, 0.1))
}

/// One actor connection: join, stream until `stop`, then collect every outstanding ack.
async fn client(
    k: usize,
    mut c: magail_client::LearnerConnection,
    every: u64,
    stop: Arc<AtomicBool>,
) -> Result<ClientStats> {
    let join = c
        .join(v1::JoinRequest {
            actor_name: format!("load-{k}"),
            capabilities: Some(v1::ActorCapabilities {
                num_envs: 1,
                obs_dim: magail_sim::N_FEATURES as u32,
                action_dim: 3,
                info_dim: magail_proto::INFO_DIM as u32,
                ..Default::default()
            }),
            instance: 0x10AD_0000 + k as u64,
            rejoin_actor_id: 0,
        })
        .await
        .map_err(|s| anyhow!("Join: {}", s.message()))?
        .into_inner();
    let base = template(&join)?;
    let window = Arc::new(tokio::sync::Semaphore::new(
        join.max_in_flight.max(1) as usize
    ));
    let version = Arc::new(AtomicU64::new(join.current_version));
    let pending: Arc<Mutex<HashMap<u64, Instant>>> = Arc::default();
    let (tx, rx) = tokio::sync::mpsc::channel::<v1::Trajectory>(join.max_in_flight.max(1) as usize);
    let sender = {
        let (window, version, pending, stop) = (
            Arc::clone(&window),
            Arc::clone(&version),
            Arc::clone(&pending),
            Arc::clone(&stop),
        );
        tokio::spawn(async move {
            let mut st = ClientStats::default();
            let mut seq = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let Ok(permit) =
                    tokio::time::timeout(Duration::from_millis(200), window.acquire()).await
                else {
                    continue;
                };
                let Ok(permit) = permit else { break };
                permit.forget();
                seq += 1;
                let mut t = base.clone();
                t.sequence = seq;
                t.policy_version = version.load(Ordering::Relaxed);
                let invalid = every > 0 && seq.is_multiple_of(every);
                if invalid {
                    match (seq / every) % 3 {
                        0 => t.observations[3] = f32::NAN,
                        1 => t.obs_dim -= 1,
                        _ => t.actor_id += 1_000_000,
                    }
                    st.sent_invalid += 1;
                } else {
                    st.sent_valid += 1;
                }
                st.bytes += prost::Message::encoded_len(&t) as u64;
                if let Ok(mut p) = pending.lock() {
                    p.insert(seq, Instant::now());
                }
                if tx.send(t).await.is_err() {
                    break;
                }
                st.sent += 1;
            }
            st
        })
    };
    let mut acks = c
        .stream_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .map_err(|s| anyhow!("StreamTrajectories: {}", s.message()))?
        .into_inner();
    let mut st = ClientStats::default();
    // Acks until the sender has stopped and the stream has ended (bounded after the stop).
    let mut drain_deadline: Option<Instant> = None;
    loop {
        if stop.load(Ordering::Relaxed) && drain_deadline.is_none() {
            drain_deadline = Some(Instant::now() + Duration::from_secs(15));
        }
        let wait = match drain_deadline {
            Some(d) => d.saturating_duration_since(Instant::now()),
            None => Duration::from_millis(500),
        };
        match tokio::time::timeout(wait, acks.message()).await {
            Ok(Ok(Some(ack))) => {
                window.add_permits(1);
                version.fetch_max(ack.current_version, Ordering::Relaxed);
                if let Some(t0) = pending
                    .lock()
                    .ok()
                    .and_then(|mut p| p.remove(&ack.sequence))
                {
                    st.latencies_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                }
                if ack.accepted {
                    st.accepted += 1;
                } else {
                    let r = RejectReason::try_from(ack.reason).unwrap_or(RejectReason::Unspecified);
                    *st.rejected
                        .entry(
                            r.as_str_name()
                                .trim_start_matches("REJECT_REASON_")
                                .to_string(),
                        )
                        .or_default() += 1;
                }
            }
            Ok(Ok(None)) => break,
            Ok(Err(s)) => bail!("the acknowledgement stream failed: {}", s.message()),
            Err(_) if drain_deadline.is_some_and(|d| Instant::now() >= d) => break,
            Err(_) => {}
        }
    }
    let sent = sender.await.map_err(|e| anyhow!("sender task: {e}"))?;
    st.sent = sent.sent;
    st.sent_valid = sent.sent_valid;
    st.sent_invalid = sent.sent_invalid;
    st.bytes = sent.bytes;
    st.unacknowledged = pending.lock().map(|p| p.len() as u64).unwrap_or(0);
    let _ = c
        .leave(v1::LeaveRequest {
            actor_id: join.actor_id,
            reason: "load run finished".into(),
        })
        .await;
    Ok(st)
}

#[derive(Debug, Default)]
struct Probes {
    health_checks: u64,
    health_max_ms: f64,
    scrapes: u64,
    scrape_max_ms: f64,
    failures: u64,
    peak_rss_mb: f64,
    /// (seconds since the clients started, resident MiB) every probe round.
    rss: Vec<(f64, f64)>,
}

/// The peak of the samples in each of `parts` equal time slices of `0..seconds`.
fn peak_by_part(samples: &[(f64, f64)], seconds: f64, parts: usize) -> Vec<f64> {
    let mut out = vec![0.0f64; parts];
    for &(t, v) in samples {
        let k = ((t / seconds.max(1e-9)) * parts as f64) as usize;
        let k = k.min(parts - 1);
        out[k] = out[k].max(v);
    }
    out
}

async fn monitor(channel: Channel, metrics: String, pid: u32, stop: Arc<AtomicBool>) -> Probes {
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut p = Probes::default();
    let t0 = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let t = Instant::now();
        let r = tokio::time::timeout(
            Duration::from_secs(5),
            health.check(tonic_health::pb::HealthCheckRequest {
                service: magail_proto::SERVICE_NAME.into(),
            }),
        )
        .await;
        match r {
            Ok(Ok(_)) => {
                p.health_checks += 1;
                p.health_max_ms = p.health_max_ms.max(t.elapsed().as_secs_f64() * 1e3);
            }
            _ => p.failures += 1,
        }
        let t = Instant::now();
        match tokio::time::timeout(Duration::from_secs(5), scrape(&metrics)).await {
            Ok(Ok(_)) => {
                p.scrapes += 1;
                p.scrape_max_ms = p.scrape_max_ms.max(t.elapsed().as_secs_f64() * 1e3);
            }
            _ => p.failures += 1,
        }
        if let Some((hwm, rss)) = rss_mib(pid) {
            p.peak_rss_mb = p.peak_rss_mb.max(hwm);
            p.rss.push((t0.elapsed().as_secs_f64(), rss));
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    p
}

fn term(pid: u32) {
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
}

pub fn run(args: LoadArgs) -> Result<()> {
    if args.clients == 0 || args.clients > 1024 {
        bail!("--clients must be within 1..=1024 (got {})", args.clients);
    }
    if args.seconds == 0 || args.seconds > 3600 {
        bail!("--seconds must be within 1..=3600 (got {})", args.seconds);
    }
    let (run_dir, temporary) = match &args.run_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("magail-bench-load-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create {}", run_dir.display()))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let report = rt.block_on(load(&args, &run_dir));
    rt.shutdown_timeout(Duration::from_secs(1));
    if temporary {
        let _ = std::fs::remove_dir_all(&run_dir);
    }
    let report = report?;
    print_report(&report);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let mut failed = Vec::new();
    if report.unacknowledged > 0 {
        failed.push(format!(
            "{} episodes were never acknowledged",
            report.unacknowledged
        ));
    }
    if report.learner_accepted != report.accepted {
        failed.push(format!(
            "the learner counted {} accepted episodes, the clients {}",
            report.learner_accepted, report.accepted
        ));
    }
    if report.health_max_ms > 1000.0 || report.metrics_max_ms > 1000.0 || report.probe_failures > 0
    {
        failed.push("health or /metrics took over 1 s (or failed)".into());
    }
    if !report.client_errors.is_empty() {
        failed.push(format!("{} client(s) failed", report.client_errors.len()));
    }
    if !failed.is_empty() {
        bail!("the load run failed its checks: {}", failed.join("; "));
    }
    println!("every episode was acknowledged; health and /metrics answered within 1 s");
    Ok(())
}

fn print_report(r: &LoadReport) {
    println!(
        "{} clients for {:.1}s: {} episodes sent ({} valid, {} malformed), {:.0} episodes/s, {:.2} MB/s",
        r.clients,
        r.seconds,
        r.sent,
        r.sent_valid,
        r.sent_invalid,
        r.episodes_per_second,
        r.megabytes_per_second
    );
    let rejected: Vec<String> = r.rejected.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!(
        "acknowledged: {} accepted (the learner counted {}), rejected: {}; {} unacknowledged; {} iterations trained",
        r.accepted,
        r.learner_accepted,
        if rejected.is_empty() {
            "none".to_string()
        } else {
            rejected.join(", ")
        },
        r.unacknowledged,
        r.learner_iterations
    );
    println!(
        "ack latency p50 {:.1} ms, p99 {:.1} ms; health max {:.1} ms over {} checks, /metrics max {:.1} ms over {} scrapes, {} probe failures; learner RSS {:.1} MiB at the start, {:.1} MiB at the end, peak {:.1} MiB",
        r.ack_p50_ms,
        r.ack_p99_ms,
        r.health_max_ms,
        r.health_checks,
        r.metrics_max_ms,
        r.metrics_scrapes,
        r.probe_failures,
        r.rss_at_start_mb,
        r.rss_at_end_mb,
        r.peak_rss_mb
    );
    let thirds: Vec<String> = r
        .rss_peak_by_third_mb
        .iter()
        .map(|m| format!("{m:.1}"))
        .collect();
    println!(
        "learner RSS peak by third of the run: {} MiB",
        thirds.join(" / ")
    );
    for e in &r.client_errors {
        println!("client error: {e}");
    }
}

async fn load(args: &LoadArgs, run_dir: &Path) -> Result<LoadReport> {
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let log = std::fs::File::create(run_dir.join("learner.log"))
        .with_context(|| format!("cannot create {}", run_dir.join("learner.log").display()))?;
    let mut cmd = tokio::process::Command::new(exe);
    cmd.args(["learner", "--preset", &args.preset]);
    if let Some(c) = &args.config {
        cmd.arg("--config").arg(c);
    }
    let mut child = cmd
        .args(["--iterations", "1000000", "--run-dir"])
        .arg(run_dir.join("run"))
        .args([
            "--listen",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
            "--max-actors",
        ])
        .arg((args.clients + 8).to_string())
        .env_remove(crate::service::TOKEN_ENV)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log))
        .kill_on_drop(true)
        .spawn()
        .context("cannot start the learner")?;
    let pid = child
        .id()
        .ok_or_else(|| anyhow!("the learner has no process id"))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| anyhow!("no learner stdout"))?;
    let mut lines = BufReader::new(stdout).lines();
    let (mut addr, mut metrics) = (None, None);
    let deadline = Instant::now() + Duration::from_secs(60);
    while addr.is_none() || metrics.is_none() {
        let line = tokio::time::timeout(
            deadline.saturating_duration_since(Instant::now()),
            lines.next_line(),
        )
        .await
        .map_err(|_| anyhow!("the learner printed no addresses within 60 s"))??
        .ok_or_else(|| {
            anyhow!(
                "the learner exited before listening (see {})",
                run_dir.join("learner.log").display()
            )
        })?;
        if let Some(a) = line.strip_prefix("listening on ") {
            addr = Some(a.trim().to_string());
        } else if let Some(m) = line.strip_prefix("metrics on http://") {
            metrics = Some(m.trim().trim_end_matches("/metrics").to_string());
        }
    }
    let (addr, metrics) = (addr.unwrap_or_default(), metrics.unwrap_or_default());
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    let learner = magail_client::Learner::new(
        &format!("http://{addr}"),
        &magail_client::ConnectOptions {
            connect_timeout: Some(Duration::from_secs(5)),
            ..Default::default()
        },
    )?;
    let channel = learner.open_channel().await?;
    let mut status = learner.client(channel.clone());
    // Setup and BC pretraining come first (seconds for `tiny`, minutes for `quick`).
    let deadline = Instant::now() + Duration::from_secs(1800);
    let first = loop {
        let s = status
            .status(v1::StatusRequest {})
            .await
            .map_err(|s| anyhow!("Status: {}", s.message()))?;
        if s.get_ref().policy_version >= 1 {
            break s.into_inner();
        }
        if Instant::now() > deadline {
            bail!("the learner published no policy within 30 min");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    println!(
        "learner {addr} (pid {pid}) serving policy version {}; {} clients streaming for {}s",
        first.policy_version, args.clients, args.seconds
    );
    let rss_at_start = rss_mib(pid).map_or(0.0, |(_, rss)| rss);
    let stop = Arc::new(AtomicBool::new(false));
    let probes = tokio::spawn(monitor(
        channel.clone(),
        metrics.clone(),
        pid,
        Arc::clone(&stop),
    ));
    let mut tasks = Vec::with_capacity(args.clients);
    for k in 0..args.clients {
        // One HTTP/2 connection per client, as separate actor processes would have.
        tasks.push(tokio::spawn(client(
            k,
            learner.connect_lazy(),
            args.invalid_every,
            Arc::clone(&stop),
        )));
    }
    let t0 = Instant::now();
    tokio::time::sleep(Duration::from_secs(args.seconds)).await;
    stop.store(true, Ordering::Relaxed);
    let rss_at_end = rss_mib(pid).map_or(0.0, |(_, rss)| rss);
    let mut report = LoadReport {
        clients: args.clients,
        seconds: t0.elapsed().as_secs_f64(),
        rss_at_start_mb: rss_at_start,
        rss_at_end_mb: rss_at_end,
        ..LoadReport::default()
    };
    let mut latencies = Vec::new();
    let mut bytes = 0u64;
    for (k, t) in tasks.into_iter().enumerate() {
        match t.await {
            Ok(Ok(st)) => {
                report.sent += st.sent;
                report.sent_valid += st.sent_valid;
                report.sent_invalid += st.sent_invalid;
                report.accepted += st.accepted;
                report.unacknowledged += st.unacknowledged;
                for (r, n) in st.rejected {
                    *report.rejected.entry(r).or_default() += n;
                }
                bytes += st.bytes;
                latencies.extend(st.latencies_ms);
            }
            Ok(Err(e)) => report.client_errors.push(format!("client {k}: {e:#}")),
            Err(e) => report.client_errors.push(format!("client {k}: {e}")),
        }
    }
    let p = probes.await.unwrap_or_default();
    let last = status
        .status(v1::StatusRequest {})
        .await
        .map_err(|s| anyhow!("Status: {}", s.message()))?
        .into_inner();
    report.learner_accepted = last.counters.as_ref().map_or(0, |c| c.accepted);
    report.learner_iterations = last.iteration;
    latencies.sort_by(f64::total_cmp);
    report.ack_p50_ms = percentile(&latencies, 0.5);
    report.ack_p99_ms = percentile(&latencies, 0.99);
    report.episodes_per_second = report.sent as f64 / report.seconds.max(1e-9);
    report.megabytes_per_second = bytes as f64 / 1e6 / report.seconds.max(1e-9);
    report.health_checks = p.health_checks;
    report.health_max_ms = p.health_max_ms;
    report.metrics_scrapes = p.scrapes;
    report.metrics_max_ms = p.scrape_max_ms;
    report.probe_failures = p.failures;
    report.rss_peak_by_third_mb = peak_by_part(&p.rss, report.seconds, 3);
    report.peak_rss_mb = rss_mib(pid).map_or(p.peak_rss_mb, |(hwm, _)| hwm.max(p.peak_rss_mb));
    drop((status, channel));
    term(pid);
    match tokio::time::timeout(Duration::from_secs(20), child.wait()).await {
        Ok(Ok(st)) if st.success() => {}
        Ok(Ok(st)) => report
            .client_errors
            .push(format!("the learner exited with {st}")),
        Ok(Err(e)) => report
            .client_errors
            .push(format!("waiting for the learner: {e}")),
        Err(_) => {
            let _ = child.kill().await;
            report
                .client_errors
                .push("the learner did not stop within 20 s of SIGTERM".into());
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peaks_by_third_take_the_maximum_of_each_time_slice() {
        let samples = [
            (0.0, 5.0),
            (2.9, 7.0),
            (3.1, 6.0),
            (6.5, 9.0),
            (9.0, 8.0),
            (12.0, 1.0),
        ];
        assert_eq!(peak_by_part(&samples, 9.0, 3), vec![7.0, 6.0, 9.0]);
        assert_eq!(peak_by_part(&[], 9.0, 3), vec![0.0, 0.0, 0.0]);
    }
}
