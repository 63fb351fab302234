//! Fault and shutdown tests of the distributed service with real `magail` processes on
//! 127.0.0.1: an actor killed with SIGKILL mid-stream, the learner killed with SIGKILL
//! mid-iteration and resumed on the same port, and a graceful SIGTERM. Every wait is bounded
//! and every child is killed when a test fails.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;
use magail_proto::v1::Phase;

/// Episodes per batch in these tests: enough that an iteration lasts a few tenths of a
/// second with the tiny model, so a kill lands mid-iteration.
const BATCH: u64 = 24;

fn slow_config(dir: &Path) {
    std::fs::write(
        dir.join("slow.toml"),
        format!("[gail]\nbatch_episodes = {BATCH}\n"),
    )
    .unwrap();
}

fn learner_args<'a>(iterations: &'a str, listen: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "learner",
        "--preset",
        "tiny",
        "--config",
        "slow.toml",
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

fn actor(name: &'static str, url: &str, dir: &Path) -> Proc {
    Proc::spawn(
        name,
        &[
            "actor",
            "--learner",
            url,
            "--name",
            name,
            "--give-up-after",
            "60",
        ],
        dir,
        Some(TOKEN),
    )
}

/// (iteration, version, episodes) of every line of `metrics.jsonl`.
fn metrics_log(run: &Path) -> Vec<(u64, u64, u64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["iteration"].as_u64().unwrap(),
                v["version"].as_u64().unwrap(),
                v["episodes"].as_u64().unwrap(),
            )
        })
        .collect()
}

/// The policy version of the last "now acting with policy version N" line.
fn acting_version(p: &Proc) -> u64 {
    p.text()
        .lines()
        .filter_map(|l| l.split("now acting with policy version ").nth(1))
        .next_back()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "current_thread")]
async fn an_actor_killed_mid_stream_is_survived_and_a_restarted_one_rejoins() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    let iterations = 14u64;
    let it = iterations.to_string();
    let mut learner = Proc::spawn(
        "learner",
        &learner_args(&it, "127.0.0.1:0", &["--serve-after-training", "60"]),
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let url = format!("http://{addr}");
    let mut c = client(&addr, Some(TOKEN)).await;
    let mut a1 = actor("actor-1", &url, dir.path());
    let mut a2 = actor("actor-2", &url, dir.path());
    let s = wait_status(&mut c, Duration::from_secs(40), "version 3", |s| {
        s.policy_version >= 3
    })
    .await;
    // Both are streaming all the time (the batch is never full for long): SIGKILL one.
    assert!(a1.running() && a2.running());
    a1.kill9();
    let killed_at = s.policy_version;
    // The learner notices the broken stream; a message cut off mid-way never becomes an
    // episode (only whole, validated messages are acknowledged or held).
    learner.wait_text("broke off", Duration::from_secs(10));
    let s = wait_status(
        &mut c,
        Duration::from_secs(40),
        "two more versions with one actor",
        |s| s.policy_version >= killed_at + 2 || s.phase() == Phase::Finished,
    )
    .await;
    assert_ne!(s.phase(), Phase::Finished, "trained too fast for the test");
    let current = s.policy_version;
    // A restarted actor rejoins and is sent the current snapshot.
    let a1b = actor("actor-1b", &url, dir.path());
    a1b.wait_text("now acting with policy version", Duration::from_secs(20));
    assert!(
        acting_version(&a1b) >= current,
        "the restarted actor got version {} but {current} was current:\n{}",
        acting_version(&a1b),
        a1b.text()
    );
    let done = wait_status(&mut c, Duration::from_secs(90), "training finished", |s| {
        s.phase() == Phase::Finished
    })
    .await;
    assert_eq!(done.iteration, iterations);
    // Nothing counted twice, nothing lost: every accepted episode was trained exactly once.
    let log = metrics_log(&dir.path().join("run"));
    let trained: u64 = log.iter().map(|(_, _, e)| e).sum();
    let counters = done.counters.unwrap();
    assert_eq!(counters.accepted, trained, "{counters:?}");
    assert_eq!(trained, iterations * BATCH);
    assert_eq!(
        log.iter().map(|(_, v, _)| *v).collect::<Vec<_>>(),
        (1..=iterations).collect::<Vec<_>>()
    );
    let mut a1b = a1b;
    for a in [&mut a2, &mut a1b] {
        let st = a.wait_exit(Duration::from_secs(20));
        assert!(st.success(), "{} failed:\n{}", a.name, a.text());
        assert!(
            a.text().contains("the learner said goodbye"),
            "{}",
            a.text()
        );
    }
    drop(c);
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", learner.text());
}

#[tokio::test(flavor = "current_thread")]
async fn a_learner_killed_mid_iteration_resumes_on_the_same_port_and_actors_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    let iterations = 12u64;
    let it = iterations.to_string();
    let mut l1 = Proc::spawn(
        "learner",
        &learner_args(&it, "127.0.0.1:0", &[]),
        dir.path(),
        Some(TOKEN),
    );
    let addr = l1.wait_line("listening on ", Duration::from_secs(30));
    let url = format!("http://{addr}");
    let mut c = client(&addr, Some(TOKEN)).await;
    let mut actors = [
        actor("actor-1", &url, dir.path()),
        actor("actor-2", &url, dir.path()),
    ];
    let s = wait_status(&mut c, Duration::from_secs(40), "version 4", |s| {
        s.policy_version >= 4
    })
    .await;
    assert_ne!(s.phase(), Phase::Finished);
    l1.kill9();
    drop(c);
    // The actors back off and retry; neither exits.
    for a in &actors {
        a.wait_text("lost the learner", Duration::from_secs(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    for a in &mut actors {
        assert!(a.running(), "{} exited:\n{}", a.name, a.text());
    }
    // Same port, same run directory, --resume.
    let mut l2 = Proc::spawn(
        "learner-resumed",
        &learner_args(&it, &addr, &["--resume", "--serve-after-training", "60"]),
        dir.path(),
        Some(TOKEN),
    );
    let again = l2.wait_line("listening on ", Duration::from_secs(30));
    assert_eq!(again, addr);
    l2.wait_text("resuming from", Duration::from_secs(30));
    let line = l2
        .text()
        .lines()
        .find(|l| l.contains("resuming from"))
        .unwrap()
        .to_string();
    // "...: K iterations done, policy version V"
    let k: u64 = line
        .split(": ")
        .last()
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("cannot read the resume line {line:?}"));
    assert!(
        line.contains(&format!("policy version {}", k + 1)),
        "{line}"
    );
    assert!(k >= 2, "resumed from iteration {k}: {line}");
    let mut c = client(&addr, Some(TOKEN)).await;
    let done = wait_status(&mut c, Duration::from_secs(90), "training finished", |s| {
        s.phase() == Phase::Finished
    })
    .await;
    assert_eq!(done.iteration, iterations);
    // Version numbering continued: one line per iteration, versions 1..=N without a gap or a
    // repeat, and the resumed learner accepted exactly the episodes it trained.
    let log = metrics_log(&dir.path().join("run"));
    assert_eq!(
        log.iter().map(|(i, v, _)| (*i, *v)).collect::<Vec<_>>(),
        (0..iterations).map(|i| (i, i + 1)).collect::<Vec<_>>()
    );
    let counters = done.counters.unwrap();
    assert_eq!(counters.accepted, (iterations - k) * BATCH, "{counters:?}");
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(20));
        let t = a.text();
        assert!(st.success(), "{} failed:\n{t}", a.name);
        assert!(
            t.matches("joined the learner").count() >= 2,
            "{} never rejoined:\n{t}",
            a.name
        );
        assert!(
            t.contains(&format!("now acting with policy version {}", k + 1)),
            "{} never got the resumed version {}:\n{t}",
            a.name,
            k + 1
        );
    }
    drop(c);
    l2.terminate();
    let st = l2.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", l2.text());
}

#[tokio::test(flavor = "current_thread")]
async fn sigterm_checkpoints_says_goodbye_and_everyone_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    let mut learner = Proc::spawn(
        "learner",
        &learner_args("500", "127.0.0.1:0", &[]),
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let url = format!("http://{addr}");
    let mut c = client(&addr, Some(TOKEN)).await;
    let mut actors = [
        actor("actor-1", &url, dir.path()),
        actor("actor-2", &url, dir.path()),
    ];
    let mut third = actor("actor-3", &url, dir.path());
    wait_status(&mut c, Duration::from_secs(40), "version 3", |s| {
        s.policy_version >= 3
    })
    .await;
    // An actor's own Ctrl-C (SIGINT): it leaves and exits 0.
    third.signal("-INT");
    let st = third.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "actor-3:\n{}", third.text());
    // The learner's SIGTERM: checkpoint, goodbye, exit 0. (The test's own client goes first:
    // this thread blocks below, so its connection could not answer the server's GOAWAY.)
    drop(c);
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(30));
    let t = learner.text();
    assert!(st.success(), "learner:\n{t}");
    let n: u64 = t
        .lines()
        .find_map(|l| l.strip_prefix("stopped after "))
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `stopped after N iterations` line:\n{t}"));
    assert!(n >= 2, "{t}");
    assert!(
        t.contains("`magail learner --resume` continues from it"),
        "{t}"
    );
    let ckpt = dir
        .path()
        .join(format!("run/checkpoints/ckpt-{n:06}.safetensors"));
    let snap =
        magail_model::snapshot::Snapshot::from_bytes(&std::fs::read(&ckpt).unwrap()).unwrap();
    assert_eq!(snap.version, n + 1, "the checkpoint holds the next version");
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(15));
        let at = a.text();
        assert!(st.success(), "{} failed:\n{at}", a.name);
        assert!(
            at.contains("the learner said goodbye: the learner is shutting down"),
            "{at}"
        );
    }
}

#[test]
fn bench_load_acknowledges_every_episode_and_the_learner_stays_responsive() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
        .args([
            "bench",
            "load",
            "--clients",
            "6",
            "--seconds",
            "3",
            "--json",
            "load.json",
        ])
        .current_dir(dir.path())
        .env_remove("MAGAIL_TOKEN")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("load.json")).unwrap()).unwrap();
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
    let rejected: u64 = r["rejected"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(n("unacknowledged"), 0, "{r}");
    assert_eq!(n("sent"), n("accepted") + rejected, "{r}");
    assert_eq!(n("accepted"), n("learner_accepted"), "{r}");
    assert!(n("accepted") > 0 && n("sent_invalid") > 0, "{r}");
    for reason in ["NON_FINITE", "BAD_DIMENSIONS", "UNKNOWN_ACTOR"] {
        assert!(
            r["rejected"][reason].as_u64().unwrap_or(0) > 0,
            "{reason}: {r}"
        );
    }
    assert!(n("health_checks") > 0 && n("metrics_scrapes") > 0, "{r}");
    assert!(r["health_max_ms"].as_f64().unwrap() < 1000.0, "{r}");
    assert!(r["peak_rss_mb"].as_f64().unwrap() > 0.0, "{r}");
}

/// Children of the launcher `parent` still alive (Linux: the `MAGAIL_LAUNCH_PARENT` that
/// launch puts in its children's environment, read from /proc/PID/environ).
fn children_of_launch(parent: u32) -> Vec<u32> {
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let needle = format!("MAGAIL_LAUNCH_PARENT={parent}");
    rd.filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()))
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/environ"))
                .is_ok_and(|env| env.split(|b| *b == 0).any(|kv| kv == needle.as_bytes()))
        })
        .collect()
}

#[test]
fn a_launch_killed_with_sigkill_leaves_nothing_behind_and_launch_resume_finishes_it() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    let iterations = 10u64;
    let it = iterations.to_string();
    let launch = |name: &'static str, extra: &[&str]| {
        let mut args = vec![
            "launch",
            "--preset",
            "tiny",
            "--config",
            "slow.toml",
            "--iterations",
            &it,
            "--actors",
            "2",
            "--run-dir",
            "run",
        ];
        args.extend_from_slice(extra);
        Proc::spawn(name, &args, dir.path(), None)
    };
    let mut first = launch("launch", &[]);
    first.wait_text(
        &format!("iteration 3/{iterations}"),
        Duration::from_secs(60),
    );
    // SIGKILL: the launcher cannot stop its children; the kernel sends them SIGTERM (their
    // parent-death signal), so the learner checkpoints and everyone exits.
    let launcher = first.child.id();
    assert_eq!(children_of_launch(launcher).len(), 3, "{}", first.text());
    first.kill9();
    let deadline = std::time::Instant::now() + Duration::from_secs(40);
    loop {
        let left = children_of_launch(launcher);
        if left.is_empty() {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "processes {left:?} of the killed launch still run:\n{}",
            first.text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let run = dir.path().join("run");
    let k = metrics_log(&run).len() as u64;
    assert!(
        (3..iterations).contains(&k),
        "stopped after {k}:\n{}",
        first.text()
    );
    assert!(!run.join("eval.json").exists());

    let mut second = launch("launch-resumed", &["--resume"]);
    let st = second.wait_exit(Duration::from_secs(90));
    std::thread::sleep(Duration::from_millis(200)); // let the reader threads drain
    let t = second.text();
    assert!(st.success(), "{t}");
    // The learner's SIGTERM checkpoint holds the last completed iteration: the resumed one
    // continues right after it.
    assert!(
        t.contains(&format!("{k} iterations done, policy version {}", k + 1))
            && t.contains("resuming from"),
        "the learner did not resume from iteration {k}:\n{t}"
    );
    assert!(
        !t.contains("BC epoch"),
        "a resumed launch pretrains again:\n{t}"
    );
    // Fresh actors join the resumed learner, which sends its first version at once (at least
    // one of them acts with it; the other may join just after the first update).
    for name in ["[actor-1]", "[actor-2]"] {
        assert!(
            t.lines()
                .any(|l| l.starts_with(name) && l.contains("joined the learner")),
            "{name} never joined:\n{t}"
        );
    }
    assert!(
        t.contains(&format!("now acting with policy version {}", k + 1)),
        "no actor acted with the resumed version {}:\n{t}",
        k + 1
    );
    assert!(t.contains("launch: finished"), "{t}");
    // One line per iteration, versions 1..=N without a gap or a repeat, each a full batch.
    let log = metrics_log(&run);
    assert_eq!(
        log.iter().map(|(i, v, _)| (*i, *v)).collect::<Vec<_>>(),
        (0..iterations).map(|i| (i, i + 1)).collect::<Vec<_>>()
    );
    assert!(log.iter().all(|(_, _, e)| *e == BATCH), "{log:?}");
    assert!(run.join("eval.json").exists(), "{t}");
}

#[tokio::test(flavor = "current_thread")]
async fn an_episode_cut_off_mid_message_is_dropped_and_never_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let mut learner = Proc::spawn(
        "learner",
        &[
            "learner",
            "--preset",
            "tiny",
            "--iterations",
            "2",
            "--run-dir",
            "run",
            "--listen",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
        ],
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    let metrics = learner.wait_line("metrics on http://", Duration::from_secs(10));
    let metrics = metrics.trim_end_matches("/metrics").to_string();
    let mut c = client(&addr, Some(TOKEN)).await;
    let join = c
        .join(magail_proto::v1::JoinRequest {
            actor_name: "raw".into(),
            capabilities: Some(magail_proto::v1::ActorCapabilities {
                num_envs: 1,
                obs_dim: magail_sim::N_FEATURES as u32,
                action_dim: 3,
                info_dim: magail_proto::INFO_DIM as u32,
                ..Default::default()
            }),
            instance: 7,
            rejoin_actor_id: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let s = wait_status(&mut c, Duration::from_secs(40), "version 1", |s| {
        s.policy_version >= 1
    })
    .await;
    let frames = join.rollout.as_ref().unwrap().episode_frames as usize;
    let ep = episode(join.actor_id, 1, s.policy_version, frames);
    let bytes = prost::Message::encode_to_vec(&ep);
    // One gRPC message frame (flag, big-endian length, protobuf) on a raw HTTP/2 stream, of
    // which only the header and half the protobuf are sent before the connection is dropped.
    let tcp = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let (mut h2c, conn) = h2::client::handshake(tcp).await.unwrap();
    let conn = tokio::spawn(conn);
    let req = http::Request::builder()
        .method("POST")
        .uri(format!(
            "http://{addr}/magail.v1.Learner/StreamTrajectories"
        ))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("authorization", format!("Bearer {TOKEN}"))
        .body(())
        .unwrap();
    let (_response, mut send) = h2c.send_request(req, false).unwrap();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(bytes.len() as u32).to_be_bytes());
    frame.extend_from_slice(&bytes[..bytes.len() / 2]);
    send.send_data(bytes::Bytes::from(frame), false).unwrap();
    // The learner opens the stream and reads what there is.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while sample(&scrape(&metrics), "magail_trajectory_streams") < 1.0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the raw stream never opened"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    // The connection goes away as with an actor killed mid-send: no END_STREAM, no reset,
    // just the TCP close (awaited: the blocking waits below would keep this single-threaded
    // runtime from dropping the socket). (A client that resets its own stream with CANCEL
    // ends it like a normal close in tonic: the partial message is dropped just the same,
    // but not counted as broken.)
    drop((send, h2c));
    conn.abort();
    let _ = conn.await;
    learner.wait_text("broke off", Duration::from_secs(10));
    let m = scrape(&metrics);
    assert_eq!(
        sample(&m, "magail_trajectory_streams_broken_total"),
        1.0,
        "{m}"
    );
    assert_eq!(sample(&m, "magail_trajectories_accepted_total"), 0.0, "{m}");
    let st = status(&mut c).await;
    let counters = st.counters.unwrap();
    assert_eq!(
        (counters.accepted, counters.rejected, counters.stale),
        (0, 0, 0),
        "{counters:?}"
    );
    // The same episode sent whole is accepted: the cut-off one was dropped, not held back.
    let acks = c
        .stream_trajectories(tokio_stream::iter(vec![ep]))
        .await
        .unwrap()
        .into_inner()
        .collect_acks()
        .await;
    assert_eq!(acks.len(), 1);
    assert!(acks[0].accepted, "{acks:?}");
    let counters = status(&mut c).await.counters.unwrap();
    assert_eq!(counters.accepted, 1, "{counters:?}");
    drop(c);
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(20));
    assert!(st.success(), "learner:\n{}", learner.text());
}
