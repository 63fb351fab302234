//! `magail learner`, `magail actor` and `magail launch`: the distributed service's processes.
//!
//! `launch` starts one learner and N actors as child processes of this same binary on
//! loopback with ephemeral ports, forwards their logs prefixed `[learner]` / `[actor-k]`,
//! polls the learner's Status for a progress bar, and stops everything when training ends or
//! on Ctrl-C / SIGTERM. The children get a per-launch random auth token through the
//! environment (`MAGAIL_TOKEN`), never on a command line.

use crate::args::{ConfigArgs, MethodArgs};
use anyhow::{Context, Result, anyhow, bail};
use indicatif::ProgressBar;
use magail_actor::client::{self, ActorExit, ActorMetrics, ActorOptions};
use magail_service::{self as service, ServiceOptions, ServiceOutcome};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

/// The environment variable carrying the shared token.
pub const TOKEN_ENV: &str = "MAGAIL_TOKEN";

/// Set by `launch` on its children: the launcher's process id. A child that sees it asks the
/// kernel for SIGTERM when the launcher dies, so a launcher killed with SIGKILL leaves no
/// learner or actor behind (the learner then checkpoints and exits as on any SIGTERM, and
/// `launch --resume` can continue from it).
const LAUNCH_PARENT_ENV: &str = "MAGAIL_LAUNCH_PARENT";

/// In a child of `launch`: SIGTERM on the launcher's death (Linux), and an error if the
/// launcher is already gone.
fn follow_launch_parent() -> Result<()> {
    let Some(parent) = std::env::var(LAUNCH_PARENT_ENV).ok() else {
        return Ok(());
    };
    #[cfg(target_os = "linux")]
    {
        use rustix::process::{Signal, getppid, set_parent_process_death_signal};
        set_parent_process_death_signal(Some(Signal::TERM))
            .context("cannot ask for SIGTERM on the launcher's death")?;
        // The launcher may have died between our fork and the call above.
        let now = getppid().map_or(0, |p| p.as_raw_nonzero().get());
        if parent.parse::<i32>().ok() != Some(now) {
            bail!("the launching process {parent} is gone; not starting");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = parent;
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub method: MethodArgs,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run directory (config, demos, checkpoints, metrics.jsonl, eval.json).
    #[arg(long, default_value = "runs/learner")]
    pub run_dir: PathBuf,
    /// gRPC address; port 0 picks a free port (printed as `listening on ADDR`).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Address of the Prometheus `/metrics` endpoint (printed as `metrics on URL`).
    #[arg(long)]
    pub metrics_addr: Option<SocketAddr>,
    /// Shared token required from actors and evaluators (or set MAGAIL_TOKEN).
    #[arg(long)]
    pub auth_token: Option<String>,
    /// Allow a --listen address other machines can reach without an auth token (refused
    /// otherwise: anyone reaching it could feed episodes and read the policy).
    #[arg(long)]
    pub insecure: bool,
    /// Train on this demo file instead of generating demonstrations.
    #[arg(long)]
    pub demos: Option<PathBuf>,
    /// Most actors registered at once.
    #[arg(long, default_value_t = 256)]
    pub max_actors: usize,
    /// Threads of the evaluation pool (separate from training).
    #[arg(long, default_value_t = 1)]
    pub eval_threads: usize,
    /// Threads decoding and validating trajectory streams, at lowered OS priority (default:
    /// half the cores, at least 1). They cap the CPU ingest can take from training and probes.
    #[arg(long)]
    pub ingest_threads: Option<usize>,
    /// After training: keep answering Status, Evaluate and /metrics this many seconds.
    #[arg(long, default_value_t = 0)]
    pub serve_after_training: u64,
    /// Only check the arguments and the configuration (preset, TOML file, token, track),
    /// print what would run, and exit without listening or writing anything.
    #[arg(long)]
    pub check: bool,
    /// Continue from the newest valid checkpoint in the run directory (same version
    /// numbering, optimiser and RNG state); corrupt checkpoints are skipped with a warning.
    #[arg(long)]
    pub resume: bool,
    /// Serve TLS with this PEM certificate chain (needs --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Most episodes one Evaluate request may ask for.
    #[arg(long, default_value_t = 50)]
    pub max_eval_episodes: u32,
    /// Evaluations running at once; more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 1)]
    pub eval_concurrency: usize,
}

#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    /// The learner's URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// Address of this actor's `/metrics` endpoint.
    #[arg(long)]
    pub metrics_addr: Option<SocketAddr>,
    /// Shared token of the learner (or set MAGAIL_TOKEN).
    #[arg(long)]
    pub auth_token: Option<String>,
    /// Episodes stepped in lockstep per batch (a new snapshot drops at most one batch).
    #[arg(long, default_value_t = 2)]
    pub lockstep: usize,
    /// Threads a batch's episodes are rolled out on (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Name shown in the learner's logs and Status.
    #[arg(long)]
    pub name: Option<String>,
    /// Give up after the learner has been unreachable this many seconds (0 = never).
    #[arg(long, default_value_t = 300)]
    pub give_up_after: u64,
    /// Seed of the reconnect jitter and action noise (mixed with the process id).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Only check the arguments (learner URL, token, lockstep), print what would run, and exit
    /// without connecting or listening.
    #[arg(long)]
    pub check: bool,
    /// PEM file of the CA that signed the learner's TLS certificate (the learner URL is then
    /// `https://...`).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// gzip episodes and snapshots on the wire (for slow or lossy links: they shrink to
    /// about half, at some CPU on both ends).
    #[arg(long)]
    pub compress: bool,
    /// Arithmetic the episodes are rolled out in: `f64`, the learner's (a launch is then
    /// `magail train`'s run with the same seed), or `f32` (the snapshot's weights rounded once;
    /// faster per step, but the episodes, and so the run, differ).
    #[arg(long, value_enum, default_value_t = ActingPrecisionArg::F64)]
    pub precision: ActingPrecisionArg,
}

/// `--precision` of an actor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ActingPrecisionArg {
    F64,
    F32,
}

impl From<ActingPrecisionArg> for client::ActingPrecision {
    fn from(p: ActingPrecisionArg) -> Self {
        match p {
            ActingPrecisionArg::F64 => client::ActingPrecision::F64,
            ActingPrecisionArg::F32 => client::ActingPrecision::F32,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct LaunchArgs {
    /// Run directory; everything the job writes goes under it.
    #[arg(long, default_value = "runs/launch")]
    pub run_dir: PathBuf,
    #[command(flatten)]
    pub method: MethodArgs,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Number of actor processes.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Episodes each actor steps in lockstep (default: the GAIL batch split evenly over the
    /// actors, so each iteration's batch is one lockstep round per actor).
    #[arg(long)]
    pub lockstep: Option<usize>,
    /// Arithmetic the actors act in (`magail actor --precision`): `f64` makes the launch the
    /// same run as `magail train` with the same seed.
    #[arg(long, value_enum, default_value_t = ActingPrecisionArg::F64)]
    pub actor_precision: ActingPrecisionArg,
    /// Where the learner serves `/metrics` (default: an ephemeral loopback port).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub metrics_addr: SocketAddr,
    /// Continue a stopped or crashed launch in the same run directory: the learner resumes
    /// from the newest valid checkpoint (same version numbering, optimiser and RNG state) and
    /// fresh actors join it. Pass the same preset, config, seed and iterations as before.
    #[arg(long)]
    pub resume: bool,
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// Resolves when SIGINT (Ctrl-C) or SIGTERM arrives.
async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match (
            signal(SignalKind::interrupt()),
            signal(SignalKind::terminate()),
        ) {
            (Ok(mut i), Ok(mut t)) => {
                tokio::select! {
                    _ = i.recv() => {}
                    _ = t.recv() => {}
                }
            }
            _ => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

fn token(flag: Option<String>) -> Option<String> {
    flag.or_else(|| std::env::var(TOKEN_ENV).ok().filter(|t| !t.is_empty()))
}

fn say(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

pub fn learner(args: LearnerArgs) -> Result<()> {
    follow_launch_parent()?;
    let cfg = args.config.load()?;
    let mut train = crate::train::train_options(&args.method, args.demos, args.resume);
    train.run_dir = args.run_dir.clone();
    let mut opts = ServiceOptions::new(train, args.listen);
    opts.metrics_addr = args.metrics_addr;
    opts.auth_token = token(args.auth_token);
    opts.insecure = args.insecure;
    opts.max_actors = args.max_actors;
    opts.eval_threads = args.eval_threads;
    if let Some(n) = args.ingest_threads {
        if n == 0 {
            bail!("--ingest-threads must be at least 1");
        }
        opts.ingest_threads = n;
    }
    opts.max_eval_episodes = args.max_eval_episodes;
    opts.eval_concurrency = args.eval_concurrency;
    if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
        opts.tls = Some(service::TlsIdentity {
            cert_pem: std::fs::read(cert)
                .with_context(|| format!("cannot read the TLS certificate {}", cert.display()))?,
            key_pem: std::fs::read(key)
                .with_context(|| format!("cannot read the TLS key {}", key.display()))?,
        });
    }
    opts.serve_after_training = Duration::from_secs(args.serve_after_training);
    if args.check {
        return check_learner(
            &cfg,
            &opts,
            &args.config.preset,
            args.config.config.as_deref(),
        );
    }
    let rt = runtime()?;
    let outcome = rt.block_on(async {
        let bound = service::bind(cfg, opts).await?;
        say(&format!("listening on {}", bound.addr()));
        if let Some(m) = bound.metrics_addr() {
            say(&format!("metrics on http://{m}/metrics"));
        }
        bound.run(stop_signal()).await
    });
    // A pretraining thread cannot be interrupted; do not wait for it on the way out.
    rt.shutdown_timeout(Duration::from_secs(1));
    match outcome.map_err(|e| anyhow!(e))? {
        ServiceOutcome::Finished(summary) => {
            crate::train::print_summary(&summary);
            say(&format!("run directory: {}", args.run_dir.display()));
        }
        ServiceOutcome::Interrupted { iterations } => {
            say(&format!(
                "stopped after {iterations} iterations; run directory: {}",
                args.run_dir.display()
            ));
        }
    }
    Ok(())
}

/// `magail learner --check`: the learner's own pre-bind checks, nothing bound or written.
fn check_learner(
    cfg: &magail_learner::config::TrainConfig,
    opts: &ServiceOptions,
    preset: &str,
    config_file: Option<&std::path::Path>,
) -> Result<()> {
    if let Some(d) = &opts.train.demos {
        std::fs::File::open(d)
            .with_context(|| format!("cannot open the demo file {}", d.display()))?;
    }
    let checked = service::check(cfg, opts).map_err(|e| anyhow!(e))?;
    let c = checked.resolved();
    let config = match config_file {
        Some(p) => format!(" + {}", p.display()),
        None => String::new(),
    };
    let metrics = match opts.metrics_addr {
        Some(m) => format!("metrics on {m}"),
        None => "no metrics endpoint".to_string(),
    };
    say(&format!(
        "check: learner OK: {} on preset {}{config}, {} observation, {} GAIL iterations of {} \
         episodes, layout {}, gRPC on {}, {metrics}, auth token {}, run directory {}",
        opts.train.algo.name(),
        preset,
        match c.model.trunk {
            Some(_) => "camera (frozen trunk)",
            None => "features",
        },
        c.gail.iterations,
        c.gail.batch_episodes,
        c.sim.all_layouts().collect::<Vec<_>>().join(" + "),
        opts.listen,
        match (&opts.auth_token, opts.insecure) {
            (Some(_), _) => "required",
            (None, true) => "not required (--insecure)",
            (None, false) => "not required",
        },
        opts.train.run_dir.display()
    ));
    Ok(())
}

pub fn actor(args: ActorArgs) -> Result<()> {
    follow_launch_parent()?;
    if args.lockstep == 0 {
        bail!("--lockstep must be at least 1");
    }
    if args.threads == Some(0) {
        bail!("--threads must be at least 1");
    }
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("actor@{}", std::process::id()));
    let opts = ActorOptions {
        learner: args.learner.clone(),
        name,
        auth_token: token(args.auth_token),
        lockstep: args.lockstep,
        threads: args.threads.unwrap_or_else(client::default_threads),
        give_up_after: (args.give_up_after > 0).then(|| Duration::from_secs(args.give_up_after)),
        seed: args.seed,
        tls_ca: match &args.tls_ca {
            Some(p) => Some(
                std::fs::read(p)
                    .with_context(|| format!("cannot read the TLS CA {}", p.display()))?,
            ),
            None => None,
        },
        compress: args.compress,
        precision: args.precision.into(),
        ..ActorOptions::default()
    };
    client::check_options(&opts).map_err(|e| anyhow!(e))?;
    if args.check {
        let metrics = match args.metrics_addr {
            Some(m) => format!("metrics on {m}"),
            None => "no metrics endpoint".to_string(),
        };
        say(&format!(
            "check: actor OK: learner {}, {} episode(s) in lockstep on {} thread(s) in {}, {metrics}, auth token {}",
            opts.learner,
            opts.lockstep,
            opts.threads,
            opts.precision.name(),
            if opts.auth_token.is_some() {
                "sent"
            } else {
                "not sent"
            }
        ));
        return Ok(());
    }
    let rt = runtime()?;
    let exit = rt.block_on(async {
        let metrics = Arc::new(ActorMetrics::default());
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let (mstop_tx, mut mstop_rx) = tokio::sync::watch::channel(false);
        if let Some(addr) = args.metrics_addr {
            let (listener, bound) = magail_metrics::bind(addr)
                .await
                .with_context(|| format!("cannot listen on {addr} for metrics"))?;
            say(&format!("metrics on http://{bound}/metrics"));
            let m = Arc::clone(&metrics);
            tokio::spawn(magail_metrics::serve(
                listener,
                Arc::new(move || m.render()),
                async move {
                    let _ = mstop_rx.wait_for(|s| *s).await;
                },
            ));
        }
        tokio::spawn(async move {
            stop_signal().await;
            let _ = stop_tx.send(true);
        });
        let r = client::run(opts, metrics, stop_rx).await;
        let _ = mstop_tx.send(true);
        r.map_err(|e| anyhow!(e))
    });
    rt.shutdown_timeout(Duration::from_secs(1));
    match exit? {
        ActorExit::Goodbye { message, .. } => say(&format!("the learner said goodbye: {message}")),
        ActorExit::Stopped => say("stopped"),
    }
    Ok(())
}

/// A child process with its role's name.
struct Proc {
    name: String,
    child: Child,
}

fn term(child: &Child) {
    if let Some(pid) = child.id() {
        // SIGTERM without unsafe code: the system's kill(1).
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &pid.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

/// Forwards a child's output line by line with a prefix; lines of the learner's stdout are
/// also offered to `watch` (which looks for the `listening on` line).
fn forward<R: tokio::io::AsyncRead + Unpin + Send + 'static>(
    stream: R,
    prefix: String,
    bar: ProgressBar,
    watch: Option<tokio::sync::mpsc::UnboundedSender<String>>,
) {
    tokio::spawn(async move {
        let mut lines = BufReader::new(stream).lines();
        while let Ok(Some(line)) = lines.next_line().await {
            bar.suspend(|| eprintln!("{prefix} {line}"));
            if let Some(w) = &watch {
                let _ = w.send(line);
            }
        }
    });
}

fn spawn_child(
    exe: &std::path::Path,
    args: &[String],
    name: &str,
    token: &str,
    bar: &ProgressBar,
    watch: Option<tokio::sync::mpsc::UnboundedSender<String>>,
) -> Result<Proc> {
    let mut child = Command::new(exe)
        .args(args)
        .env(TOKEN_ENV, token)
        .env(LAUNCH_PARENT_ENV, std::process::id().to_string())
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start the {name} process"))?;
    let prefix = format!("[{name}]");
    if let Some(out) = child.stdout.take() {
        forward(out, prefix.clone(), bar.clone(), watch);
    }
    if let Some(err) = child.stderr.take() {
        forward(err, prefix, bar.clone(), None);
    }
    Ok(Proc {
        name: name.to_string(),
        child,
    })
}

/// Stops the processes: SIGTERM, up to `grace` to exit, then SIGKILL.
async fn stop_all(procs: &mut [Proc], grace: Duration) {
    for p in procs.iter() {
        term(&p.child);
    }
    let deadline = Instant::now() + grace;
    for p in procs.iter_mut() {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, p.child.wait()).await {
            Ok(_) => {}
            Err(_) => {
                tracing::warn!("{} did not stop in time; killing it", p.name);
                let _ = p.child.kill().await;
            }
        }
    }
}

fn launch_token() -> String {
    let mut z = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
        ^ u64::from(std::process::id()).rotate_left(32);
    let mut s = String::new();
    for _ in 0..2 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        s.push_str(&format!("{:016x}", x ^ (x >> 31)));
    }
    s
}

pub fn launch(args: LaunchArgs, log: &str) -> Result<()> {
    if args.actors == 0 {
        bail!("--actors must be at least 1: the learner trains only on actors' episodes");
    }
    // Fail on a bad config here, before any process starts.
    let cfg = args.config.load()?;
    let iterations = cfg.gail.iterations;
    let seed = cfg.seed;
    let lockstep = match args.lockstep {
        Some(0) => bail!("--lockstep must be at least 1"),
        Some(n) => n,
        None => cfg.gail.batch_episodes.div_ceil(args.actors.max(1)),
    };
    std::fs::create_dir_all(&args.run_dir)
        .with_context(|| format!("cannot create {}", args.run_dir.display()))?;
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let rt = runtime()?;
    let r = rt.block_on(launch_async(
        args,
        log.to_string(),
        exe,
        iterations,
        lockstep,
        seed,
    ));
    rt.shutdown_timeout(Duration::from_secs(2));
    r
}

async fn launch_async(
    args: LaunchArgs,
    log: String,
    exe: PathBuf,
    iterations: usize,
    lockstep: usize,
    seed: u64,
) -> Result<()> {
    let started = Instant::now();
    let token = launch_token();
    // Dropped (cleared) when launch returns; `bar` draws it.
    let shown = crate::term::Bar::new();
    shown.stage("starting the learner", iterations as u64);
    let bar = shown.handle().clone();
    let mut largs: Vec<String> = vec![
        "--log".into(),
        log.clone(),
        "learner".into(),
        "--run-dir".into(),
        args.run_dir.display().to_string(),
        "--listen".into(),
        "127.0.0.1:0".into(),
        "--metrics-addr".into(),
        args.metrics_addr.to_string(),
    ];
    largs.extend(args.method.to_flags());
    largs.extend(args.config.to_flags());
    if args.resume {
        largs.push("--resume".into());
    }
    let (lines_tx, mut lines_rx) = tokio::sync::mpsc::unbounded_channel();
    let mut learner = spawn_child(&exe, &largs, "learner", &token, &bar, Some(lines_tx))?;
    let addr = loop {
        let line = tokio::select! {
            l = lines_rx.recv() => l,
            status = learner.child.wait() => {
                bail!("the learner exited before listening ({})", status.map(|s| s.to_string()).unwrap_or_default());
            }
            () = tokio::time::sleep(Duration::from_secs(60)) => {
                bail!("the learner did not report its address within 60 s");
            }
        };
        match line {
            Some(l) => {
                if let Some(a) = l.strip_prefix("listening on ") {
                    break a.trim().to_string();
                }
            }
            None => bail!("the learner closed its output before listening"),
        }
    };
    let url = format!("http://{addr}");
    bar.suspend(|| {
        eprintln!(
            "launch: learner at {url}; starting {} actor(s); run directory {}{}",
            args.actors,
            args.run_dir.display(),
            if args.resume { " (resumed)" } else { "" }
        )
    });
    let actor_args = |k: usize| -> Vec<String> {
        vec![
            "--log".into(),
            log.clone(),
            "actor".into(),
            "--learner".into(),
            url.clone(),
            "--name".into(),
            format!("actor-{k}"),
            "--lockstep".into(),
            lockstep.to_string(),
            // The actors share this machine's cores.
            "--threads".into(),
            (client::default_threads() / args.actors.max(1))
                .max(1)
                .to_string(),
            "--give-up-after".into(),
            "60".into(),
            "--seed".into(),
            (seed ^ (k as u64) << 32).to_string(),
            "--precision".into(),
            client::ActingPrecision::from(args.actor_precision)
                .name()
                .into(),
        ]
    };
    let mut actors: Vec<Proc> = Vec::with_capacity(args.actors);
    for k in 1..=args.actors {
        actors.push(spawn_child(
            &exe,
            &actor_args(k),
            &format!("actor-{k}"),
            &token,
            &bar,
            None,
        )?);
    }
    let mut restarts = vec![0usize; args.actors];
    let mut finished = vec![false; args.actors];
    let status_bar = bar.clone();
    let status_url = url.clone();
    let status_token = token.clone();
    let poller =
        tokio::spawn(async move { poll_status(status_url, status_token, status_bar).await });
    let signal = stop_signal();
    tokio::pin!(signal);
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    let outcome: Result<std::process::ExitStatus> = loop {
        tokio::select! {
            status = learner.child.wait() => break status.context("waiting for the learner"),
            () = &mut signal => {
                bar.suspend(|| eprintln!("launch: stopping the learner and the actors"));
                let mut all: Vec<Proc> = std::mem::take(&mut actors);
                stop_all(&mut all, Duration::from_secs(10)).await;
                stop_all(std::slice::from_mut(&mut learner), Duration::from_secs(10)).await;
                poller.abort();
                bar.finish_and_clear();
                bail!(
                    "interrupted; the run directory {} holds what was written so far (`magail launch --resume --run-dir {}` with the same options continues from its newest checkpoint)",
                    args.run_dir.display(),
                    args.run_dir.display()
                );
            }
            _ = tick.tick() => {
                for (k, p) in actors.iter_mut().enumerate() {
                    if finished[k] {
                        continue;
                    }
                    if let Ok(Some(st)) = p.child.try_wait() {
                        if st.success() {
                            finished[k] = true;
                        } else if restarts[k] < 3 {
                            restarts[k] += 1;
                            bar.suspend(|| eprintln!("launch: {} exited ({st}); restarting it ({}/3)", p.name, restarts[k]));
                            *p = spawn_child(&exe, &actor_args(k + 1), &p.name.clone(), &token, &bar, None)?;
                        } else {
                            finished[k] = true;
                            bar.suspend(|| eprintln!("launch: {} exited ({st}) too often; the learner continues with the others", p.name));
                        }
                    }
                }
            }
        }
    };
    poller.abort();
    // Training is over (or the learner failed): the actors had their goodbye; give them a
    // moment, then make sure none is left.
    let deadline = Instant::now() + Duration::from_secs(15);
    for p in actors.iter_mut() {
        let left = deadline.saturating_duration_since(Instant::now());
        if tokio::time::timeout(left, p.child.wait()).await.is_err() {
            stop_all(std::slice::from_mut(p), Duration::from_secs(5)).await;
        }
    }
    bar.finish_and_clear();
    let status = outcome?;
    if !status.success() {
        bail!("the learner failed ({status}); see its log above");
    }
    eprintln!(
        "launch: finished in {:.1}s; run directory {} (checkpoints/, metrics.jsonl, eval.json)",
        started.elapsed().as_secs_f64(),
        args.run_dir.display()
    );
    Ok(())
}

/// Updates the progress bar from the learner's Status once a second.
async fn poll_status(url: String, token: String, bar: ProgressBar) {
    let opts = magail_client::ConnectOptions {
        token: Some(token),
        ..Default::default()
    };
    // The progress display is best effort: a learner it cannot reach shows no numbers.
    let Ok(learner) = magail_client::Learner::new(&url, &opts) else {
        return;
    };
    let mut client = None;
    loop {
        tokio::time::sleep(Duration::from_secs(1)).await;
        if client.is_none() {
            client = learner.connect().await.ok();
        }
        let Some(c) = client.as_mut() else { continue };
        match c.status(magail_proto::v1::StatusRequest {}).await {
            Ok(s) => {
                let s = s.into_inner();
                let counters = s.counters.clone().unwrap_or_default();
                if !s.stage.is_empty() {
                    crate::term::restage(&bar, &s.stage, s.stage_total);
                    bar.set_position(s.stage_done);
                }
                bar.set_message(if s.phase() == magail_proto::v1::Phase::Pretraining {
                    String::new()
                } else {
                    format!(
                        "v{}, {} actors, batch {}/{}, {} accepted, {} stale",
                        s.policy_version,
                        s.connected_actors,
                        s.batch_episodes_held,
                        s.batch_episodes_needed,
                        counters.accepted,
                        counters.stale
                    )
                });
            }
            Err(_) => client = None,
        }
    }
}
