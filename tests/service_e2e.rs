//! End-to-end tests of the distributed service: the real `magail learner` and `magail actor`
//! processes on 127.0.0.1 with ephemeral ports, a test client speaking gRPC to the learner,
//! and `magail launch`. Every wait is bounded; child processes are killed when a test fails.
#![allow(clippy::unwrap_used)]

mod common;

use std::time::Duration;

use common::*;
use magail_proto::v1::{self, Phase, RejectReason};

#[tokio::test(flavor = "current_thread")]
async fn learner_and_two_actors_train_refuse_bad_input_and_answer_every_rpc() {
    let dir = tempfile::tempdir().unwrap();
    let mut learner = Proc::spawn(
        "learner",
        &[
            "learner",
            "--preset",
            "tiny",
            "--iterations",
            "3",
            "--run-dir",
            "run",
            "--listen",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
            "--serve-after-training",
            "60",
        ],
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let metrics = learner.wait_line("metrics on http://", Duration::from_secs(5));
    let metrics = metrics.trim_end_matches("/metrics").to_string();

    // A wrong or missing token is refused.
    let mut wrong = client(&addr, Some("not-the-token")).await;
    let e = wrong.status(v1::StatusRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    let mut anonymous = client(&addr, None).await;
    let e = anonymous
        .join(v1::JoinRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");

    // No actors yet: the learner finishes BC, publishes version 1 and waits for episodes.
    let mut c = client(&addr, Some(TOKEN)).await;
    wait_status(
        &mut c,
        Duration::from_secs(40),
        "version 1 published",
        |s| s.policy_version == 1 && s.phase() == Phase::Collecting,
    )
    .await;
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: magail_proto::SERVICE_NAME.into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );

    // A test client joins and sends malformed, stale and foreign episodes.
    let joined = c
        .join(v1::JoinRequest {
            actor_name: "test-client".into(),
            capabilities: Some(v1::ActorCapabilities {
                num_envs: 1,
                obs_dim: magail_sim::N_FEATURES as u32,
                action_dim: 3,
                info_dim: magail_proto::INFO_DIM as u32,
                ..Default::default()
            }),
            instance: 42,
            rejoin_actor_id: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let id = joined.actor_id;
    let frames = joined.rollout.as_ref().unwrap().episode_frames as usize;
    let mut nan = episode(id, 1, 1, frames);
    nan.observations[5] = f32::NAN;
    let mut narrow = episode(id, 2, 1, frames);
    narrow.obs_dim -= 1;
    let stale = episode(id, 3, 7, frames);
    let stranger = episode(id + 1000, 4, 1, frames);
    let acks: Vec<v1::TrajectoryAck> = c
        .stream_trajectories(tokio_stream::iter(vec![nan, narrow, stale, stranger]))
        .await
        .unwrap()
        .into_inner()
        .collect_acks()
        .await;
    let got: Vec<(u64, bool, RejectReason, tonic::Code)> = acks
        .iter()
        .map(|a| {
            (
                a.sequence,
                a.accepted,
                a.reason(),
                tonic::Code::from(a.code),
            )
        })
        .collect();
    assert_eq!(
        got,
        [
            (
                1,
                false,
                RejectReason::NonFinite,
                tonic::Code::InvalidArgument
            ),
            (
                2,
                false,
                RejectReason::BadDimensions,
                tonic::Code::InvalidArgument
            ),
            (
                3,
                false,
                RejectReason::StaleVersion,
                tonic::Code::FailedPrecondition
            ),
            (
                4,
                false,
                RejectReason::UnknownActor,
                tonic::Code::FailedPrecondition
            ),
        ]
    );
    let s = status(&mut c).await;
    let counters = s.counters.clone().unwrap();
    assert_eq!(counters.accepted, 0, "nothing malformed was accepted");
    assert_eq!((counters.stale, counters.rejected), (1, 3));
    let m = scrape(&metrics);
    assert_eq!(sample(&m, "magail_trajectories_accepted_total"), 0.0);
    assert_eq!(
        sample(
            &m,
            "magail_trajectories_rejected_total{reason=\"NON_FINITE\"}"
        ),
        1.0
    );
    assert_eq!(sample(&m, "magail_trajectories_stale_total"), 1.0);
    assert_eq!(sample(&m, "magail_policy_version"), 1.0);

    // Evaluate the current policy over gRPC.
    let ev = c
        .evaluate(v1::EvaluateRequest {
            episodes: 2,
            seed: 9,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((ev.policy_version, ev.episodes), (1, 2));
    assert!(ev.frames > 0 && ev.kl.unwrap().speed.is_some());
    // The CLI's scenario names work on the wire, overrides on top, and the response names
    // the world actually driven.
    let ev = c
        .evaluate(v1::EvaluateRequest {
            episodes: 1,
            seed: 9,
            scenario: "dense".into(),
            layout: "generated:5".into(),
            speed_limit: Some(20.0),
            frames: 30,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        ev.world.starts_with("generated:5 layout, 40 traffic cars")
            && ev.world.contains("20.0 m/s limit, 30 frames"),
        "{}",
        ev.world
    );
    assert_eq!(ev.frames, 30);
    let e = c
        .evaluate(v1::EvaluateRequest {
            episodes: 1,
            scenario: "generated:5".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(
        e.message().contains("unknown scenario") && e.message().contains("layout"),
        "{}",
        e.message()
    );
    let e = c
        .evaluate(v1::EvaluateRequest {
            episodes: 0,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    c.leave(v1::LeaveRequest {
        actor_id: id,
        reason: "test done".into(),
    })
    .await
    .unwrap();

    // Two real actors train it to the end; the second gzips its messages both ways
    // (`--compress`), the first does not: the learner serves both.
    let url = format!("http://{addr}");
    let mut actors: Vec<Proc> = [("actor-1", false), ("actor-2", true)]
        .iter()
        .map(|&(name, compress)| {
            let mut args = vec![
                "actor",
                "--learner",
                &url,
                "--name",
                name,
                "--metrics-addr",
                "127.0.0.1:0",
                "--give-up-after",
                "20",
            ];
            if compress {
                args.push("--compress");
            }
            Proc::spawn(name, &args, dir.path(), Some(TOKEN))
        })
        .collect();
    let actor_metrics: Vec<String> = actors
        .iter_mut()
        .map(|a| a.wait_line("metrics on http://", Duration::from_secs(10)))
        .map(|m| m.trim_end_matches("/metrics").to_string())
        .collect();
    let done = wait_status(&mut c, Duration::from_secs(60), "training finished", |s| {
        s.phase() == Phase::Finished
    })
    .await;
    assert_eq!(done.iteration, 3);
    let counters = done.counters.unwrap();
    assert!(counters.accepted >= 12, "{counters:?}");
    let m = scrape(&metrics);
    assert!(
        sample(&m, "magail_trajectories_accepted_total") >= 12.0,
        "{m}"
    );
    assert_eq!(sample(&m, "magail_iteration"), 3.0);
    assert!(sample(&m, "magail_broadcast_bytes_total") > 0.0);
    assert!(
        m.contains("magail_rpc_seconds_count{method=\"StreamTrajectories\"}"),
        "{m}"
    );
    for (a, mu) in actors.iter_mut().zip(&actor_metrics) {
        let st = a.wait_exit(Duration::from_secs(20));
        assert!(st.success(), "{} failed:\n{}", a.name, a.text());
        let t = a.text();
        for v in 1..=3 {
            assert!(
                t.contains(&format!("now acting with policy version {v}")),
                "{} never acted with version {v}:\n{t}",
                a.name
            );
        }
        assert!(t.contains("the learner said goodbye"), "{t}");
        // The actor's metrics endpoint went away with it.
        assert!(std::net::TcpStream::connect(mu.as_str()).is_err());
    }
    // Issue #22 item 4: actors leaving after the goodbye are a normal end, not broken
    // streams that dropped an episode.
    std::thread::sleep(Duration::from_millis(300));
    let m = scrape(&metrics);
    assert_eq!(
        sample(&m, "magail_trajectory_streams_broken_total"),
        0.0,
        "{m}\n{}",
        learner.text()
    );
    assert!(!learner.text().contains("broke off"), "{}", learner.text());
    let run = dir.path().join("run");
    for f in [
        "eval.json",
        "metrics.jsonl",
        "bc.json",
        "demos.bin",
        "config.json",
    ] {
        assert!(run.join(f).exists(), "missing {f}");
    }
    assert_eq!(
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        3
    );
    assert!(run.join("checkpoints/ckpt-000003.safetensors").exists());
    let eval: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("eval.json")).unwrap()).unwrap();
    assert_eq!(eval["iterations"], 3);

    // A checkpoint can be evaluated too; a path outside the run directory cannot.
    let ev = c
        .evaluate(v1::EvaluateRequest {
            policy: Some(v1::evaluate_request::Policy::Checkpoint(
                "checkpoints/ckpt-000003.safetensors".into(),
            )),
            episodes: 1,
            seed: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ev.policy_version, 4);
    let e = c
        .evaluate(v1::EvaluateRequest {
            policy: Some(v1::evaluate_request::Policy::Checkpoint("../x".into())),
            episodes: 1,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);

    // `magail eval --remote` is the command-line client of the same RPC.
    let remote = |token: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
            .args([
                "eval",
                "--remote",
                &format!("http://{addr}"),
                "--episodes",
                "1",
                "--auth-token",
                token,
            ])
            .env_remove("MAGAIL_TOKEN")
            .output()
            .unwrap()
    };
    let out = remote(TOKEN);
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("policy version 4") && text.contains("KL(expert"),
        "{text}"
    );
    let out = remote("wrong-token");
    let text = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !out.status.success() && text.contains("Unauthenticated"),
        "{text}"
    );

    // SIGTERM ends the lingering learner cleanly.
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", learner.text());
}

/// Issue #22 item 3: standalone actors (default lockstep) used to keep simulating once the
/// learner's batch was full, and the learner answered QUEUE_FULL more often than it accepted.
/// Now each actor reserves room before a lockstep batch and idles when none is left: over a
/// run, QUEUE_FULL and stale episodes stay within 5 % of those accepted, and the actors spend
/// time idle instead.
#[tokio::test(flavor = "current_thread")]
async fn standalone_actors_roll_out_only_what_the_learner_still_needs() {
    const BATCH: u64 = 24;
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("batch.toml"),
        format!("[gail]\nbatch_episodes = {BATCH}\n"),
    )
    .unwrap();
    let iterations = 6u64;
    let it = iterations.to_string();
    let mut learner = Proc::spawn(
        "learner",
        &[
            "learner",
            "--preset",
            "tiny",
            "--config",
            "batch.toml",
            "--iterations",
            &it,
            "--run-dir",
            "run",
            "--listen",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
            "--serve-after-training",
            "60",
        ],
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let metrics = learner.wait_line("metrics on http://", Duration::from_secs(5));
    let metrics = metrics.trim_end_matches("/metrics").to_string();
    let url = format!("http://{addr}");
    let mut actors: Vec<Proc> = ["actor-1", "actor-2", "actor-3"]
        .iter()
        .map(|&name| {
            Proc::spawn(
                name,
                &[
                    "actor",
                    "--learner",
                    &url,
                    "--name",
                    name,
                    "--metrics-addr",
                    "127.0.0.1:0",
                    "--give-up-after",
                    "20",
                ],
                dir.path(),
                Some(TOKEN),
            )
        })
        .collect();
    let actor_metrics: Vec<String> = actors
        .iter_mut()
        .map(|a| a.wait_line("metrics on http://", Duration::from_secs(10)))
        .map(|m| m.trim_end_matches("/metrics").to_string())
        .collect();
    let mut c = client(&addr, Some(TOKEN)).await;
    // The actors' counters, read as late as they can be: an actor's endpoint goes with it once
    // the learner says goodbye, so keep each actor's last reading until training has finished.
    let mut last: Vec<Option<(f64, f64)>> = vec![None; actor_metrics.len()];
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let done = loop {
        for (m, slot) in actor_metrics.iter().zip(&mut last) {
            if let Some(text) = try_scrape(m) {
                *slot = Some((
                    sample(&text, "magail_actor_idle_seconds_total"),
                    sample(&text, "magail_actor_episodes_reserved_total"),
                ));
            }
        }
        let s = status(&mut c).await;
        if s.phase() == Phase::Finished {
            break s;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "training finished within 60 s: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let idle: f64 = last.iter().flatten().map(|v| v.0).sum();
    let reserved: f64 = last.iter().flatten().map(|v| v.1).sum();
    let m = scrape(&metrics);
    let accepted = sample(&m, "magail_trajectories_accepted_total");
    let full = sample(
        &m,
        "magail_trajectories_rejected_total{reason=\"QUEUE_FULL\"}",
    );
    let stale = sample(
        &m,
        "magail_trajectories_rejected_total{reason=\"STALE_VERSION\"}",
    );
    assert_eq!(accepted, (iterations * BATCH) as f64, "{m}");
    assert!(
        full + stale <= 0.05 * accepted,
        "{full} QUEUE_FULL and {stale} stale episodes against {accepted} accepted:\n{m}"
    );
    assert!(
        reserved >= (iterations - 1) as f64 * BATCH as f64,
        "{reserved} reserved"
    );
    assert!(idle > 0.0, "the actors never waited for the next snapshot");
    assert_eq!(done.batch_episodes_reserved, 0, "{done:?}");
    assert!(
        m.contains("magail_rpc_seconds_count{method=\"ReserveEpisodes\"}"),
        "{m}"
    );
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(20));
        assert!(st.success(), "{} failed:\n{}", a.name, a.text());
    }
    drop(c);
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", learner.text());
}

#[test]
fn launch_tiny_with_two_actors_completes() {
    let _ = launch_tiny(&[]);
}

/// A training mix travels to the actors with the sim config: the learner and both actors
/// drive `[sim] layouts`, the demos were recorded on the mix, and the run's evaluation names
/// the mixed world it drove.
#[test]
fn launch_tiny_on_a_layout_mix_with_two_actors_completes() {
    let (_dir, run) = launch_tiny(&["--config", "@MIX@"]);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        cfg["sim"]["layouts"],
        serde_json::json!(["oval", "generated:4"]),
        "{cfg}"
    );
    let eval = std::fs::read_to_string(run.join("eval.json")).unwrap();
    assert!(
        eval.contains("layouts circuit, oval, generated:4 (one per episode)"),
        "{eval}"
    );
}

/// `[eval] layout` with the distributed actors: they drive the training mix, and the run is
/// measured on the named track.
#[test]
fn launch_tiny_on_a_mix_measured_on_one_track_completes() {
    let (_dir, run) = launch_tiny(&["--config", "@MIX-TECHNICAL@"]);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["eval"]["layout"], "technical", "{cfg}");
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    let world = eval["world"].as_str().unwrap();
    assert!(world.starts_with("technical layout"), "{world}");
}

/// `[eval] layout` reaches the service: the learner's Evaluate call drives the run's
/// evaluation world by default, and its scenarios start from that track.
#[tokio::test(flavor = "current_thread")]
async fn the_learner_evaluates_on_the_runs_eval_layout() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("mix-technical.toml"),
        "[sim]\nlayouts = [\"oval\"]\n[eval]\nlayout = \"technical\"\n",
    )
    .unwrap();
    let mut learner = Proc::spawn(
        "learner",
        &tiny_learner_args("1", "127.0.0.1:0", &["--config", "mix-technical.toml"]),
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let mut c = client(&addr, Some(TOKEN)).await;
    wait_status(
        &mut c,
        Duration::from_secs(40),
        "version 1 published",
        |s| s.policy_version == 1,
    )
    .await;
    let world = |scenario: &str| v1::EvaluateRequest {
        episodes: 1,
        seed: 9,
        scenario: scenario.into(),
        frames: 20,
        ..Default::default()
    };
    let ev = c.evaluate(world("")).await.unwrap().into_inner();
    assert!(ev.world.starts_with("technical layout"), "{}", ev.world);
    let ev = c.evaluate(world("dense")).await.unwrap().into_inner();
    assert!(
        ev.world.starts_with("technical layout, 40 traffic cars"),
        "{}",
        ev.world
    );
    learner.terminate();
}

/// The camera observation over the wire: actors encode the raster with the frozen trunk the
/// snapshots carry, and the learner accepts their camera-trunk episodes.
#[test]
fn launch_tiny_camera_with_two_actors_completes() {
    let (_dir, run) = launch_tiny(&["--obs", "camera"]);
    let cfg = std::fs::read_to_string(run.join("config.json")).unwrap();
    assert!(cfg.contains("\"trunk\""), "{cfg}");
    assert!(run.join("trunk.json").exists());
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(log.lines().count() >= 1, "{log}");
}

/// Same seed, same launch: the learner hands out the episode seeds of each batch (and its
/// noise seed) with the reservations and takes the batch in plan order, so two launches give
/// the same training metrics and evaluation frames, whatever the timing — and with one actor
/// instead of two, since an episode depends on its seed, not on who simulates it.
#[test]
fn two_launches_of_one_seed_give_the_same_run_with_one_or_two_actors() {
    let read = read_run_without_timings;
    let (_a, run_a) = launch_tiny(&[]);
    let (_b, run_b) = launch_tiny(&[]);
    let (metrics_a, frames_a) = read(&run_a);
    assert!(metrics_a.len() >= 2, "{metrics_a:?}");
    let (metrics_b, frames_b) = read(&run_b);
    assert_eq!(metrics_a, metrics_b, "two launches, two actors each");
    assert!(
        frames_a == frames_b,
        "eval-frames.csv differs between two launches"
    );
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "launch",
        "--preset",
        "tiny",
        "--actors",
        "1",
        "--run-dir",
        "run",
    ];
    let mut p = Proc::spawn("launch", &args, dir.path(), None);
    let st = p.wait_exit(Duration::from_secs(50));
    assert!(st.success(), "{}", p.text());
    let (metrics_c, frames_c) = read(&dir.path().join("run"));
    assert_eq!(metrics_a, metrics_c, "two actors against one");
    assert!(
        frames_a == frames_c,
        "eval-frames.csv differs with one actor"
    );
}

/// A run's metrics.jsonl without its wall-clock fields, and its eval-frames.csv.
fn read_run_without_timings(run: &std::path::Path) -> (Vec<serde_json::Value>, String) {
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let metrics = metrics
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if let Some(o) = v.as_object_mut() {
                o.retain(|k, _| !k.ends_with("seconds"));
            }
            v
        })
        .collect();
    let frames = std::fs::read_to_string(run.join("eval-frames.csv")).unwrap();
    (metrics, frames)
}

/// The distributed service trains the same thing as `magail train`: actors acting in f64 (the
/// default) roll out exactly the episodes in-process training would, so a launch and a
/// `magail train` of one seed give the same metrics and evaluation frames. Actors acting in f32
/// (`--actor-precision f32`) round the weights and so make another run.
#[test]
fn a_launch_is_the_run_magail_train_makes_with_the_same_seed() {
    let (_l, launched) = launch_tiny(&[]);
    let dir = tempfile::tempdir().unwrap();
    let args = ["train", "--preset", "tiny", "--run-dir", "run"];
    let mut p = Proc::spawn("train", &args, dir.path(), None);
    let st = p.wait_exit(Duration::from_secs(50));
    assert!(st.success(), "{}", p.text());
    let (metrics_l, frames_l) = read_run_without_timings(&launched);
    let (metrics_t, frames_t) = read_run_without_timings(&dir.path().join("run"));
    assert!(metrics_t.len() >= 2, "{metrics_t:?}");
    assert_eq!(metrics_l, metrics_t, "launch against magail train");
    assert!(
        frames_l == frames_t,
        "eval-frames.csv differs between the launch and magail train"
    );
    let (_f, rounded) = launch_tiny(&["--actor-precision", "f32"]);
    let (metrics_f, _) = read_run_without_timings(&rounded);
    assert_ne!(metrics_f, metrics_t, "f32 actors gave magail train's run");
}

/// Model selection runs in the one training loop, so a launch with `[selection]` is the run
/// `magail train` makes with it: the same validation scores on the metrics lines, the same
/// choice in eval.json, the same evaluation frames; and `magail eval --run` scores the chosen
/// policy (`selected.safetensors`), reproducing eval.json.
#[test]
fn a_launch_with_model_selection_chooses_what_magail_train_chooses() {
    let dir = tempfile::tempdir().unwrap();
    let sel = dir.path().join("selection.toml");
    std::fs::write(
        &sel,
        "[selection]
every = 1
episodes = 2
",
    )
    .unwrap();
    let sel = sel.to_string_lossy().into_owned();
    let (_l, launched) = launch_tiny(&["--config", &sel]);
    let args = [
        "train",
        "--preset",
        "tiny",
        "--config",
        &sel,
        "--run-dir",
        "run",
    ];
    let mut p = Proc::spawn("train", &args, dir.path(), None);
    let st = p.wait_exit(Duration::from_secs(50));
    assert!(st.success(), "{}", p.text());
    let trained = dir.path().join("run");
    let (metrics_l, frames_l) = read_run_without_timings(&launched);
    let (metrics_t, frames_t) = read_run_without_timings(&trained);
    assert!(
        metrics_t.iter().all(|m| m["validation"].is_object()),
        "{metrics_t:?}"
    );
    assert_eq!(metrics_l, metrics_t, "launch against magail train");
    assert!(frames_l == frames_t, "eval-frames.csv differs");
    let eval = |run: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(run.join("eval.json")).unwrap()).unwrap()
    };
    let (eval_l, eval_t) = (eval(&launched), eval(&trained));
    assert_eq!(eval_l["selection"], eval_t["selection"]);
    assert_eq!(
        eval_t["selection"]["candidates"].as_array().map(Vec::len),
        Some(3),
        "the BC start and both iterations"
    );
    let json = dir.path().join("again.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
        .args(["eval", "--run"])
        .arg(&trained)
        .arg("--episodes")
        .arg(eval_t["eval"]["episodes"].to_string())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{text}");
    assert!(text.contains("selected.safetensors"), "{text}");
    let again: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(again["policy"]["emergent"], eval_t["eval"]["emergent"]);
    assert_eq!(again["policy"]["kl"], eval_t["eval"]["kl"]);
}

/// Runs `magail launch --preset tiny --actors 2` (plus `extra`) to completion; returns the
/// temporary directory (removed on drop) and the run directory inside it.
fn launch_tiny(extra: &[&str]) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let mix = dir.path().join("mix.toml");
    std::fs::write(&mix, "[sim]\nlayouts = [\"oval\", \"generated:4\"]\n").unwrap();
    let mix = mix.to_string_lossy().into_owned();
    let measured = dir.path().join("mix-technical.toml");
    std::fs::write(
        &measured,
        "[sim]\nlayouts = [\"oval\", \"generated:4\"]\n[eval]\nlayout = \"technical\"\n",
    )
    .unwrap();
    let measured = measured.to_string_lossy().into_owned();
    let extra: Vec<&str> = extra
        .iter()
        .map(|a| match *a {
            "@MIX@" => mix.as_str(),
            "@MIX-TECHNICAL@" => measured.as_str(),
            other => other,
        })
        .collect();
    let mut args = vec![
        "launch",
        "--preset",
        "tiny",
        "--actors",
        "2",
        "--run-dir",
        "run",
    ];
    args.extend(&extra);
    let mut p = Proc::spawn("launch", &args, dir.path(), None);
    let st = p.wait_exit(Duration::from_secs(50));
    std::thread::sleep(Duration::from_millis(200)); // let the reader threads drain
    let t = p.text();
    assert!(st.success(), "{t}");
    for needle in [
        "[learner] listening on",
        "[actor-1]",
        "[actor-2]",
        "launch: finished",
    ] {
        assert!(t.contains(needle), "missing {needle:?}:\n{t}");
    }
    // A normal end of training is no broken stream (issue #22 item 4).
    assert!(!t.contains("broke off"), "{t}");
    let run = dir.path().join("run");
    for f in ["eval.json", "metrics.jsonl", "demos.bin"] {
        assert!(run.join(f).exists(), "missing {f}:\n{t}");
    }
    let ckpts = std::fs::read_dir(run.join("checkpoints")).unwrap().count();
    assert!(ckpts >= 1, "{ckpts} checkpoints");
    (dir, run)
}
