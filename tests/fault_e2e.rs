//! Fault and shutdown tests of the distributed service with real `magail` processes on
//! 127.0.0.1: an actor killed with SIGKILL mid-stream, the learner killed with SIGKILL
//! mid-iteration and resumed on the same port, and a graceful SIGTERM. Every wait is bounded
//! and every child is killed when a test fails.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;
use magail_proto::v1::{self, Phase};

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

/// A tiny learner with `slow.toml` (`slow_config`).
fn learner_args<'a>(iterations: &'a str, listen: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut slow = vec!["--config", "slow.toml"];
    slow.extend_from_slice(extra);
    tiny_learner_args(iterations, listen, &slow)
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

/// The policy version of the last "now acting with policy version N (precision)" line.
fn acting_version(p: &Proc) -> u64 {
    p.text()
        .lines()
        .filter_map(|l| l.split("now acting with policy version ").nth(1))
        .next_back()
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "current_thread")]
async fn an_actor_killed_mid_stream_is_survived_and_a_restarted_one_rejoins() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    // Room for the kill, its detection and two more versions before training ends: with 14
    // iterations an idle machine once finished them all first ("trained too fast").
    let iterations = 40u64;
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
    // The learner notices the stream's end: broken off if a message was cut mid-way (which
    // never becomes an episode: only whole, validated messages are acknowledged or held), or
    // between episodes, when nothing was lost.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !(learner.text().contains("broke off")
        || learner.text().contains("ended between episodes"))
    {
        assert!(
            std::time::Instant::now() < deadline,
            "the learner did not notice the killed actor:\n{}",
            learner.text()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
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
    // The counters continued from the checkpoint: over both learners, exactly the episodes
    // trained were accepted (the killed one's partial batch died with it, uncounted).
    let counters = done.counters.unwrap();
    assert_eq!(counters.accepted, iterations * BATCH, "{counters:?}");
    // Every actor rejoined and acted for the resumed learner; the resumed learner's first
    // version reached at least one of them (its batch had to come from somewhere). Not every
    // one: an actor whose reconnect backoff ends late can find the other has already carried
    // training on past k + 1.
    let mut first_resumed_version_acted = false;
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(20));
        let t = a.text();
        assert!(st.success(), "{} failed:\n{t}", a.name);
        assert!(
            t.matches("joined the learner").count() >= 2,
            "{} never rejoined:\n{t}",
            a.name
        );
        let after_loss = t
            .split_once("lost the learner")
            .map_or("", |(_, rest)| rest);
        let versions: Vec<u64> = after_loss
            .lines()
            .filter_map(|l| l.split("now acting with policy version ").nth(1))
            .filter_map(|rest| rest.split(' ').next()?.parse().ok())
            .collect();
        assert!(
            versions.iter().any(|&v| v > k),
            "{} never acted for the resumed learner (versions {versions:?}):\n{t}",
            a.name
        );
        first_resumed_version_acted |= versions.contains(&(k + 1));
    }
    assert!(
        first_resumed_version_acted,
        "no actor acted with the resumed version {}",
        k + 1
    );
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

/// The counters of a Status, for "did not go back" comparisons.
fn counters_of(s: &magail_proto::v1::StatusResponse) -> Vec<(String, u64)> {
    let c = s.counters.clone().unwrap();
    let mut v = vec![
        ("accepted".to_string(), c.accepted),
        ("stale".to_string(), c.stale),
        ("rejected".to_string(), c.rejected),
        ("frames_accepted".to_string(), c.frames_accepted),
        ("snapshots_published".to_string(), c.snapshots_published),
        ("snapshot_bytes_sent".to_string(), c.snapshot_bytes_sent),
    ];
    for r in c.rejected_by_reason {
        v.push((format!("reason {}", r.reason), r.count));
    }
    v
}

/// Issue #22, items 1 and 2. Every checkpoint of a finished run is corrupt; `--resume` starts
/// from the beginning. That fresh lineage's checkpoints used to be pruned at once (the corrupt
/// files, numbered higher, were never moved away and counted as "the newest 3"), so the
/// checkpoint SIGTERM reported on disk was not there, the next `--resume` started from
/// scratch again and metrics.jsonl repeated iterations. And the Status counters started at
/// zero on every resume. Now the corrupt files are set aside (named in the log, kept), the
/// next resume continues from the reported checkpoint, metrics.jsonl holds each iteration
/// once, and the counters continue.
#[tokio::test(flavor = "current_thread")]
async fn a_resume_over_corrupt_checkpoints_sets_them_aside_and_the_next_resume_continues() {
    let dir = tempfile::tempdir().unwrap();
    slow_config(dir.path());
    let run = dir.path().join("run");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
        .args([
            "train",
            "--preset",
            "tiny",
            "--config",
            "slow.toml",
            "--iterations",
            "10",
            "--run-dir",
            "run",
        ])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(metrics_log(&run).len(), 10);
    let ckpts = run.join("checkpoints");
    let names: Vec<String> = (8..=10)
        .map(|i| format!("ckpt-{i:06}.safetensors"))
        .collect();
    let mut listed: Vec<String> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    listed.sort();
    assert_eq!(listed, names);
    // Corrupt every one: cut short, one bit flipped, overwritten.
    for (k, name) in names.iter().enumerate() {
        let p = ckpts.join(name);
        let mut b = std::fs::read(&p).unwrap();
        match k {
            0 => b.truncate(b.len() - 100),
            1 => {
                let mid = b.len() / 2;
                b[mid] ^= 0x08;
            }
            _ => b.iter_mut().for_each(|x| *x = b'x'),
        }
        std::fs::write(&p, &b).unwrap();
    }

    let mut l1 = Proc::spawn(
        "learner",
        &learner_args("500", "127.0.0.1:0", &["--resume"]),
        dir.path(),
        Some(TOKEN),
    );
    let addr = l1.wait_line("listening on ", Duration::from_secs(30));
    let url = format!("http://{addr}");
    l1.wait_text("holds no valid checkpoint", Duration::from_secs(30));
    let mut c = client(&addr, Some(TOKEN)).await;
    let mut actors = [
        actor("actor-1", &url, dir.path()),
        actor("actor-2", &url, dir.path()),
    ];
    wait_status(&mut c, Duration::from_secs(60), "4 iterations", |s| {
        s.iteration >= 4
    })
    .await;
    let before = status(&mut c).await;
    drop(c);
    l1.terminate();
    let st = l1.wait_exit(Duration::from_secs(30));
    let t = l1.text();
    assert!(st.success(), "learner:\n{t}");
    let n: u64 = t
        .lines()
        .find_map(|l| l.strip_prefix("stopped after "))
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `stopped after N iterations` line:\n{t}"));
    assert!(n >= 4, "{t}");
    assert!(
        t.contains("`magail learner --resume` continues from it"),
        "{t}"
    );
    let claimed = ckpts.join(format!("ckpt-{n:06}.safetensors"));
    assert!(
        claimed.exists(),
        "the checkpoint the learner reported is not on disk:\n{t}"
    );
    // Each corrupt file is named in the log and kept under checkpoints/corrupt/.
    for name in &names {
        assert!(
            t.lines()
                .any(|l| l.contains("WARN") && l.contains(name.as_str()) && l.contains("corrupt/")),
            "{name} not reported as set aside:\n{t}"
        );
        assert!(ckpts.join("corrupt").join(name).exists(), "{name}");
        assert!(!ckpts.join(name).exists(), "{name}");
    }
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(20));
        assert!(st.success(), "{} failed:\n{}", a.name, a.text());
    }

    // The next resume continues from the reported checkpoint, counters included.
    let total = n + 2;
    let it = total.to_string();
    let mut l2 = Proc::spawn(
        "learner-resumed",
        &learner_args(
            &it,
            "127.0.0.1:0",
            &["--resume", "--serve-after-training", "60"],
        ),
        dir.path(),
        Some(TOKEN),
    );
    let addr = l2.wait_line("listening on ", Duration::from_secs(30));
    l2.wait_text("resuming from", Duration::from_secs(30));
    let t2 = l2.text();
    assert!(
        t2.contains(&format!("{n} iterations done, policy version {}", n + 1)),
        "did not resume from iteration {n}:\n{t2}"
    );
    assert!(!t2.contains("holds no valid checkpoint"), "{t2}");
    let mut c = client(&addr, Some(TOKEN)).await;
    let resumed = wait_status(&mut c, Duration::from_secs(30), "version n+1", |s| {
        s.policy_version == n + 1
    })
    .await;
    let (b, r) = (counters_of(&before), counters_of(&resumed));
    for (name, v) in &b {
        let now = r.iter().find(|(k, _)| k == name).map_or(0, |(_, v)| *v);
        assert!(
            now >= *v,
            "{name} went back from {v} to {now}: {b:?} -> {r:?}"
        );
    }
    assert!(
        resumed.counters.as_ref().unwrap().accepted >= n * BATCH,
        "{resumed:?}"
    );
    let url = format!("http://{addr}");
    let mut actors = [
        actor("actor-3", &url, dir.path()),
        actor("actor-4", &url, dir.path()),
    ];
    wait_status(&mut c, Duration::from_secs(60), "training finished", |s| {
        s.phase() == Phase::Finished
    })
    .await;
    // One line per iteration of this lineage, none repeated; the earlier run's lines were
    // moved aside, not appended to.
    let log = metrics_log(&run);
    assert_eq!(
        log.iter().map(|(i, v, _)| (*i, *v)).collect::<Vec<_>>(),
        (0..total).map(|i| (i, i + 1)).collect::<Vec<_>>()
    );
    let old = std::fs::read_to_string(run.join("superseded/metrics.jsonl")).unwrap();
    assert_eq!(old.lines().count(), 10);
    for a in &mut actors {
        let st = a.wait_exit(Duration::from_secs(20));
        assert!(st.success(), "{} failed:\n{}", a.name, a.text());
    }
    drop(c);
    l2.terminate();
    let st = l2.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", l2.text());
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

    // Issue #22 item 4: a connection lost *between* episodes (here: right after the ack of a
    // whole one, as an actor killed while simulating) drops nothing and is no broken stream.
    let ep2 = episode(join.actor_id, 2, s.policy_version, frames);
    let bytes = prost::Message::encode_to_vec(&ep2);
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
    let (response, mut send) = h2c.send_request(req, false).unwrap();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(bytes.len() as u32).to_be_bytes());
    frame.extend_from_slice(&bytes);
    send.send_data(bytes::Bytes::from(frame), false).unwrap();
    let mut body = tokio::time::timeout(Duration::from_secs(10), response)
        .await
        .unwrap()
        .unwrap()
        .into_body();
    let ack = tokio::time::timeout(Duration::from_secs(10), body.data())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let ack: v1::TrajectoryAck = prost::Message::decode(&ack[5..]).unwrap();
    assert!(ack.accepted, "{ack:?}");
    drop((send, body, h2c));
    conn.abort();
    let _ = conn.await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let m = scrape(&metrics);
    assert_eq!(
        sample(&m, "magail_trajectory_streams_broken_total"),
        1.0,
        "a stream lost between episodes was counted as broken:\n{m}"
    );
    assert_eq!(sample(&m, "magail_trajectories_accepted_total"), 2.0, "{m}");
    assert_eq!(
        learner.text().matches("broke off").count(),
        1,
        "{}",
        learner.text()
    );
    drop(c);
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(20));
    assert!(st.success(), "learner:\n{}", learner.text());
}

/// Issue #22 item 6: a client holding a `grpc.health.v1.Health/Watch` open used to keep a
/// SIGTERMed learner alive for 5 s (the server's graceful stop waited for that stream, then
/// gave up). Now the watches end on shutdown, after telling NOT_SERVING, and the learner exits
/// at once.
#[test]
fn sigterm_ends_open_health_watches_and_the_learner_exits_at_once() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().unwrap();
    let mut learner = Proc::spawn(
        "learner",
        &[
            "learner",
            "--preset",
            "tiny",
            "--iterations",
            "500",
            "--run-dir",
            "run",
            "--listen",
            "127.0.0.1:0",
        ],
        dir.path(),
        Some(TOKEN),
    );
    let addr = learner.wait_line("listening on ", Duration::from_secs(30));
    learner.wait_text("published policy version 1", Duration::from_secs(40));
    // The watcher lives on its own runtime thread, so its connection keeps answering the
    // server (GOAWAY, pings) while this thread waits for the learner to exit.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let (first_tx, first_rx) = std::sync::mpsc::channel();
    let watcher = rt.spawn(async move {
        let ch = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(ch);
        let mut stream = health
            .watch(tonic_health::pb::HealthCheckRequest {
                service: magail_proto::SERVICE_NAME.into(),
            })
            .await
            .unwrap()
            .into_inner();
        let mut seen = Vec::new();
        let ended = loop {
            match tokio::time::timeout(Duration::from_secs(30), stream.message()).await {
                Ok(Ok(Some(m))) => {
                    if seen.is_empty() {
                        let _ = first_tx.send(());
                    }
                    seen.push(m.status());
                }
                Ok(Ok(None)) => break "ended".to_string(),
                Ok(Err(e)) => break format!("failed: {e}"),
                Err(_) => break "still open after 30 s".to_string(),
            }
        };
        (seen, ended)
    });
    first_rx
        .recv_timeout(Duration::from_secs(10))
        .expect("the health watch answers");
    let t0 = std::time::Instant::now();
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(20));
    let took = t0.elapsed();
    let t = learner.text();
    assert!(st.success(), "learner:\n{t}");
    assert!(!t.contains("did not stop within"), "{t}");
    assert!(
        took < Duration::from_secs(3),
        "the learner took {took:?} to stop:\n{t}"
    );
    let (seen, ended) = rt.block_on(watcher).unwrap();
    assert_eq!(ended, "ended", "{seen:?}");
    assert_eq!(seen.last(), Some(&ServingStatus::NotServing), "{seen:?}");
}

/// Issue #22 item 6: `--give-up-after 4` gave up after 6-7 s, the last backoff step running
/// past the budget; now the last sleep is cut to what is left of it.
#[test]
fn an_actor_gives_up_when_its_budget_ends_not_a_backoff_step_later() {
    // A loopback port nobody listens on (bound, then released).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let t0 = std::time::Instant::now();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
        .args([
            "actor",
            "--learner",
            &format!("http://127.0.0.1:{port}"),
            "--give-up-after",
            "4",
        ])
        .env_remove("MAGAIL_TOKEN")
        .output()
        .unwrap();
    let took = t0.elapsed();
    let t =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{t}");
    assert!(t.contains("giving up"), "{t}");
    assert!(
        took >= Duration::from_secs(4) && took < Duration::from_secs(5),
        "gave up after {took:?}:\n{t}"
    );
}
