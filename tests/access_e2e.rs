//! Access control end to end: a learner serving TLS with a certificate generated here (signed
//! by a throw-away CA), actors and `magail eval --remote` trusting that CA, clients that do
//! not trust it (or speak plaintext) refused, and the Evaluate limits on episodes and on
//! concurrent evaluations.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;
use magail_proto::v1::{self, Phase};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair, KeyUsagePurpose,
};

/// A CA, a server certificate for 127.0.0.1 / localhost signed by it, and an unrelated CA.
struct Pki {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    other_ca: PathBuf,
}

fn new_ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, name);
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap()
}

fn pki(dir: &Path) -> Pki {
    let ca = new_ca("magail test CA");
    let key = KeyPair::generate().unwrap();
    let mut params =
        CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    params
        .distinguished_name
        .push(DnType::CommonName, "magail learner");
    let cert = params.signed_by(&key, &*ca).unwrap();
    let other = new_ca("someone else's CA");
    let out = Pki {
        ca: dir.join("ca.pem"),
        cert: dir.join("learner.pem"),
        key: dir.join("learner.key"),
        other_ca: dir.join("other-ca.pem"),
    };
    std::fs::write(&out.ca, ca.pem()).unwrap();
    std::fs::write(&out.cert, cert.pem()).unwrap();
    std::fs::write(&out.key, key.serialize_pem()).unwrap();
    std::fs::write(&out.other_ca, other.pem()).unwrap();
    out
}

async fn tls_client(url: &str, ca: &Path) -> Result<Client, String> {
    let opts = magail_client::ConnectOptions {
        token: Some(TOKEN.into()),
        connect_timeout: Some(Duration::from_secs(5)),
        ..Default::default()
    }
    .with_ca_file(ca)
    .map_err(|e| e.to_string())?;
    magail_client::Learner::new(url, &opts)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| e.to_string())
}

#[tokio::test(flavor = "current_thread")]
async fn tls_learner_serves_trusted_clients_only_and_enforces_evaluate_limits() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki(dir.path());
    let (cert, key) = (
        pki.cert.display().to_string(),
        pki.key.display().to_string(),
    );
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
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--max-eval-episodes",
            "40",
            "--eval-concurrency",
            "1",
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
    let url = format!("https://{addr}");
    learner.wait_text("(TLS)", Duration::from_secs(5));
    // Nothing listens but the two configured addresses.
    if std::path::Path::new("/proc/net/tcp").exists() {
        let mut want = vec![addr.clone(), metrics.clone()];
        want.sort();
        assert_eq!(learner.listening(), want);
    }

    // Plaintext to the TLS port fails; so does TLS trusting another CA.
    let plain_opts = magail_client::ConnectOptions {
        token: Some(TOKEN.into()),
        connect_timeout: Some(Duration::from_secs(5)),
        ..Default::default()
    };
    let plain = magail_client::Learner::new(&format!("http://{addr}"), &plain_opts)
        .unwrap()
        .connect()
        .await;
    if let Ok(mut c) = plain {
        let r = tokio::time::timeout(Duration::from_secs(10), c.status(v1::StatusRequest {}))
            .await
            .expect("a plaintext call is answered or fails within 10 s");
        assert!(r.is_err(), "a plaintext client was served: {r:?}");
    }
    match tls_client(&url, &pki.other_ca).await {
        Err(_) => {}
        Ok(mut c) => {
            let r = c.status(v1::StatusRequest {}).await;
            assert!(r.is_err(), "a client trusting another CA was served");
        }
    }
    // With the learner URL over http:// and a CA, the client refuses before connecting.
    let opts = magail_client::ConnectOptions::default()
        .with_ca_file(&pki.ca)
        .unwrap();
    let e = magail_client::Learner::new(&format!("http://{addr}"), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("https://"), "{e}");

    // A trusting client: Status, then the Evaluate limits.
    let mut c = tls_client(&url, &pki.ca).await.unwrap();
    wait_status(
        &mut c,
        Duration::from_secs(40),
        "version 1 published",
        |s| s.policy_version == 1,
    )
    .await;
    let e = c
        .evaluate(v1::EvaluateRequest {
            episodes: 41,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("40"), "{e}");
    let request = || v1::EvaluateRequest {
        episodes: 40,
        seed: 3,
        ..Default::default()
    };
    let (mut c1, mut c2, mut c3) = (c.clone(), c.clone(), c.clone());
    let (r1, r2, r3) = tokio::join!(
        c1.evaluate(request()),
        c2.evaluate(request()),
        c3.evaluate(request())
    );
    let results = [r1, r2, r3];
    let ok = results.iter().filter(|r| r.is_ok()).count();
    let busy = results
        .iter()
        .filter(|r| {
            r.as_ref()
                .err()
                .is_some_and(|e| e.code() == tonic::Code::ResourceExhausted)
        })
        .count();
    assert!(
        ok >= 1 && busy >= 1 && ok + busy == 3,
        "with one evaluation slot: {results:?}"
    );

    // An actor over TLS trains it to the end.
    let ca = pki.ca.display().to_string();
    let mut actor = Proc::spawn(
        "actor",
        &[
            "actor",
            "--learner",
            &url,
            "--tls-ca",
            &ca,
            "--give-up-after",
            "20",
        ],
        dir.path(),
        Some(TOKEN),
    );
    let done = wait_status(&mut c, Duration::from_secs(60), "training finished", |s| {
        s.phase() == Phase::Finished
    })
    .await;
    assert_eq!(done.iteration, 3);
    let st = actor.wait_exit(Duration::from_secs(20));
    assert!(st.success(), "actor:\n{}", actor.text());
    assert!(
        actor.text().contains("now acting with policy version 3"),
        "{}",
        actor.text()
    );

    // `magail eval --remote` over TLS: with the CA it works, with another CA it does not.
    let remote = |ca: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_magail"))
            .args(["eval", "--remote", &url, "--episodes", "1", "--tls-ca"])
            .arg(ca)
            .env("MAGAIL_TOKEN", TOKEN)
            .output()
            .unwrap()
    };
    let out = remote(&pki.ca);
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("policy version 4"), "{text}");
    let out = remote(&pki.other_ca);
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );

    drop((c, c1, c2, c3));
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(15));
    assert!(st.success(), "learner:\n{}", learner.text());
}

#[test]
fn a_learner_with_an_unusable_certificate_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.pem"), "not a certificate").unwrap();
    std::fs::write(dir.path().join("bad.key"), "not a key").unwrap();
    let mut p = Proc::spawn(
        "learner",
        &[
            "learner",
            "--preset",
            "tiny",
            "--run-dir",
            "run",
            "--listen",
            "127.0.0.1:0",
            "--tls-cert",
            "bad.pem",
            "--tls-key",
            "bad.key",
        ],
        dir.path(),
        None,
    );
    let st = p.wait_exit(Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(100));
    assert!(!st.success());
    let t = p.text();
    assert!(t.contains("TLS certificate or key"), "{t}");
    assert!(!t.contains("listening on"), "{t}");
}

/// `magail learner` on an address other machines can reach refuses to start without a token
/// unless told `--insecure` (and then warns). Checked with `--check`, which runs the same
/// decision as a start but binds nothing, so no traffic ever leaves loopback.
#[test]
fn a_learner_open_to_the_network_needs_a_token_or_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str], token: Option<&str>| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_magail"));
        cmd.args(["learner", "--preset", "tiny", "--check"])
            .args(extra)
            .current_dir(dir.path())
            .env("NO_COLOR", "1")
            .env_remove("MAGAIL_TOKEN");
        if let Some(t) = token {
            cmd.env("MAGAIL_TOKEN", t);
        }
        let out = cmd.output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let (ok, t) = run(&["--listen", "0.0.0.0:50051"], None);
    assert!(!ok, "{t}");
    assert!(
        t.contains("refusing to listen on 0.0.0.0:50051 without an auth token")
            && t.contains("MAGAIL_TOKEN")
            && t.contains("--insecure"),
        "{t}"
    );
    assert!(!t.contains("check: learner OK"), "{t}");
    let (ok, t) = run(&["--listen", "0.0.0.0:50051", "--insecure"], None);
    assert!(ok, "{t}");
    assert!(
        t.contains("check: learner OK") && t.contains("not required (--insecure)"),
        "{t}"
    );
    assert!(
        t.lines()
            .any(|l| l.contains("WARN") && l.contains("0.0.0.0:50051") && l.contains("--insecure")),
        "{t}"
    );
    let (ok, t) = run(&["--listen", "0.0.0.0:50051"], Some(TOKEN));
    assert!(ok && t.contains("auth token required"), "{t}");
    // Loopback needs neither (the default address).
    let (ok, t) = run(&[], None);
    assert!(ok && t.contains("gRPC on 127.0.0.1:50051"), "{t}");
    assert!(!dir.path().join("runs").exists(), "--check writes nothing");
}
