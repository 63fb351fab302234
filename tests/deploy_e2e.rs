//! End-to-end tests of `deploy/`: the container command lines of the compose file and of the
//! Kubernetes manifests are run through the real `magail` binary's `--check` (the same
//! argument parser, config loader and pre-bind checks the containers will run), with the
//! ConfigMap's TOML and the Secret's token as the containers would see them; ports and names
//! are checked to agree across the Dockerfile, the manifests and the Prometheus config; and a
//! real Prometheus server (Debian package `prometheus`) scrapes a running learner on loopback
//! until its query API returns `magail_` series.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_norway::Value;

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn read_yaml_docs(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_norway::Deserializer::from_str(&text)
        .map(|d| {
            <Value as serde::Deserialize>::deserialize(d)
                .unwrap_or_else(|e| panic!("{} is not valid YAML: {e}", path.display()))
        })
        .filter(|v| !v.is_null())
        .collect()
}

fn str_of(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        other => panic!("expected a scalar, found {other:?}"),
    }
}

fn strings(v: &Value) -> Vec<String> {
    v.as_sequence()
        .unwrap_or_else(|| panic!("expected a list, found {v:?}"))
        .iter()
        .map(str_of)
        .collect()
}

fn get<'a>(v: &'a Value, path: &[&str]) -> &'a Value {
    let mut cur = v;
    for key in path {
        cur = cur
            .get(*key)
            .unwrap_or_else(|| panic!("no field {key:?} (path {path:?}) in {v:?}"));
    }
    cur
}

/// The value of `--flag` in an argument list.
fn flag<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':')
        .next()
        .and_then(|p| p.trim_end_matches('/').parse().ok())
        .unwrap_or_else(|| panic!("no port in {addr:?}"))
}

/// One container's command line as a manifest gives it, with what it needs from outside.
#[derive(Clone, Debug)]
struct Container {
    origin: String,
    args: Vec<String>,
    /// Container path → file in this repository (ConfigMap keys, bind mounts).
    files: BTreeMap<String, PathBuf>,
    token: Option<String>,
}

/// Runs `magail ARGS --check` as the container would, with its mounted files mapped to the
/// repository's copies and its token in MAGAIL_TOKEN. Returns (success, stdout, stderr).
fn check(c: &Container, override_file: Option<(&str, &Path)>) -> (bool, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let args: Vec<String> = c
        .args
        .iter()
        .map(|a| match override_file {
            Some((path, file)) if a == path => file.display().to_string(),
            _ => match c.files.get(a) {
                Some(file) => file.display().to_string(),
                None => a.clone(),
            },
        })
        .chain(["--check".to_string()])
        .collect();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_magail"));
    cmd.args(&args)
        .current_dir(dir.path())
        .env_remove("MAGAIL_TOKEN")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null());
    if let Some(t) = &c.token {
        cmd.env("MAGAIL_TOKEN", t);
    }
    let out = cmd.output().expect("the magail binary runs");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert!(
        leftovers.is_empty(),
        "{}: --check wrote {leftovers:?}; it must not write anything",
        c.origin
    );
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn assert_check_passes(c: &Container) {
    let (ok, stdout, stderr) = check(c, None);
    let role = &c.args[0];
    if !ok && stderr.contains("'--resume'") {
        panic!(
            "{}: this magail has no `--resume` flag yet, but the manifest passes it (the learner \
             resumes from its checkpoint after a restart). `--resume` arrives with issue #7; \
             the manifest is right and the binary is behind.\nargs: {:?}\n{stderr}",
            c.origin, c.args
        );
    }
    assert!(
        ok,
        "{}: `magail {} --check` refused the manifest's arguments:\n{stderr}",
        c.origin,
        c.args.join(" ")
    );
    assert!(
        stdout.contains(&format!("check: {role} OK")),
        "{}: unexpected output of --check: {stdout}",
        c.origin
    );
}

/// The learner and actor containers of deploy/compose.yaml.
fn compose_containers() -> (Vec<Container>, Value) {
    let path = deploy_dir().join("compose.yaml");
    let doc = read_yaml_docs(&path).remove(0);
    let services = get(&doc, &["services"]).as_mapping().unwrap();
    let mut out = Vec::new();
    for (name, svc) in services {
        let name = str_of(name);
        let image = svc.get("image").map(str_of).unwrap_or_default();
        if !image.starts_with("magail") {
            continue;
        }
        assert!(
            svc.get("entrypoint").is_none(),
            "compose service {name}: keep the image's entrypoint (magail)"
        );
        let args = strings(get(svc, &["command"]));
        let mut files = BTreeMap::new();
        if let Some(vols) = svc.get("volumes") {
            for v in strings(vols) {
                let parts: Vec<&str> = v.split(':').collect();
                if parts[0].starts_with("./") {
                    files.insert(parts[1].to_string(), deploy_dir().join(parts[0]));
                }
            }
        }
        let token = svc
            .get("environment")
            .and_then(|e| e.get("MAGAIL_TOKEN"))
            .map(|t| {
                let t = str_of(t);
                assert!(
                    t.starts_with("${MAGAIL_TOKEN:?"),
                    "compose service {name}: MAGAIL_TOKEN must come from the environment and be \
                     required, found {t:?}"
                );
                "compose-token-from-the-environment".to_string()
            });
        out.push(Container {
            origin: format!("deploy/compose.yaml service {name}"),
            args,
            files,
            token,
        });
    }
    (out, doc)
}

/// Every YAML document of the kustomization in `dir` (its `resources` files), and its
/// generated ConfigMaps as name → (key → file).
fn kustomize_sources(dir: &Path) -> (Vec<Value>, BTreeMap<String, BTreeMap<String, PathBuf>>) {
    let k = read_yaml_docs(&dir.join("kustomization.yaml")).remove(0);
    let mut docs = Vec::new();
    for r in strings(get(&k, &["resources"])) {
        let p = dir.join(&r);
        if p.is_dir() {
            let (d, _) = kustomize_sources(&p);
            docs.extend(d);
        } else {
            docs.extend(read_yaml_docs(&p));
        }
    }
    let mut maps = BTreeMap::new();
    if let Some(gens) = k.get("configMapGenerator") {
        for g in gens.as_sequence().unwrap() {
            let mut keys = BTreeMap::new();
            for f in strings(get(g, &["files"])) {
                let (key, file) = match f.split_once('=') {
                    Some((k, f)) => (k.to_string(), f.to_string()),
                    None => (
                        Path::new(&f)
                            .file_name()
                            .unwrap()
                            .to_string_lossy()
                            .into_owned(),
                        f.clone(),
                    ),
                };
                keys.insert(key, dir.join(file));
            }
            maps.insert(str_of(get(g, &["name"])), keys);
        }
    }
    (docs, maps)
}

fn kind_name(d: &Value) -> (String, String) {
    (
        str_of(get(d, &["kind"])),
        str_of(get(d, &["metadata", "name"])),
    )
}

/// The containers of the Kubernetes base, resolved as the kubelet would resolve them: files
/// of mounted ConfigMaps, MAGAIL_TOKEN from the Secret, `$(VAR)` references to env entries.
fn k8s_containers() -> (Vec<Container>, Vec<Value>) {
    let base = deploy_dir().join("k8s/base");
    let (docs, configmaps) = kustomize_sources(&base);
    let secrets: BTreeMap<String, &Value> = docs
        .iter()
        .filter(|d| kind_name(d).0 == "Secret")
        .map(|d| (kind_name(d).1, get(d, &["stringData"])))
        .collect();
    let mut out = Vec::new();
    for d in &docs {
        let (kind, name) = kind_name(d);
        if kind != "StatefulSet" && kind != "Deployment" {
            continue;
        }
        let pod = get(d, &["spec", "template", "spec"]);
        let volumes: BTreeMap<String, &Value> = pod
            .get("volumes")
            .and_then(Value::as_sequence)
            .map(|vs| vs.iter().map(|v| (str_of(get(v, &["name"])), v)).collect())
            .unwrap_or_default();
        for c in get(pod, &["containers"]).as_sequence().unwrap() {
            let cname = str_of(get(c, &["name"]));
            let origin = format!("deploy/k8s/base {kind}/{name} container {cname}");
            assert!(
                c.get("command").is_none(),
                "{origin}: keep the image's entrypoint (magail); pass the role in args"
            );
            assert_eq!(
                str_of(get(c, &["image"])),
                "magail",
                "{origin}: the image is named `magail`, set by the kustomization's images"
            );
            let mut env = BTreeMap::new();
            let mut token = None;
            for e in c
                .get("env")
                .and_then(Value::as_sequence)
                .cloned()
                .unwrap_or_default()
            {
                let ename = str_of(get(&e, &["name"]));
                let value = if let Some(v) = e.get("value") {
                    str_of(v)
                } else if let Some(s) = e.get("valueFrom").and_then(|v| v.get("secretKeyRef")) {
                    let secret = str_of(get(s, &["name"]));
                    let key = str_of(get(s, &["key"]));
                    let data = secrets
                        .get(&secret)
                        .unwrap_or_else(|| panic!("{origin}: no Secret {secret} in the base"));
                    str_of(get(data, &[&key]))
                } else if let Some(f) = e.get("valueFrom").and_then(|v| v.get("fieldRef")) {
                    // A pod field: any value of the right shape will do for --check.
                    format!(
                        "fieldref-{}",
                        str_of(get(f, &["fieldPath"])).replace('.', "-")
                    )
                } else {
                    panic!("{origin}: env {ename} has a source this test does not know")
                };
                if ename == "MAGAIL_TOKEN" {
                    token = Some(value.clone());
                }
                env.insert(ename, value);
            }
            let args: Vec<String> = strings(get(c, &["args"]))
                .into_iter()
                .map(|a| {
                    let mut a = a;
                    for (k, v) in &env {
                        a = a.replace(&format!("$({k})"), v);
                    }
                    assert!(!a.contains("$("), "{origin}: unresolved reference in {a:?}");
                    a
                })
                .collect();
            let mut files = BTreeMap::new();
            for m in c
                .get("volumeMounts")
                .and_then(Value::as_sequence)
                .cloned()
                .unwrap_or_default()
            {
                let vname = str_of(get(&m, &["name"]));
                let mount = str_of(get(&m, &["mountPath"]));
                let Some(cm) = volumes.get(&vname).and_then(|v| v.get("configMap")) else {
                    continue;
                };
                let cm = str_of(get(cm, &["name"]));
                let keys = configmaps
                    .get(&cm)
                    .unwrap_or_else(|| panic!("{origin}: ConfigMap {cm} is not generated"));
                for (key, file) in keys {
                    files.insert(format!("{mount}/{key}"), file.clone());
                }
            }
            out.push(Container {
                origin,
                args,
                files,
                token,
            });
        }
    }
    (out, docs)
}

fn find_doc<'a>(docs: &'a [Value], kind: &str, name: &str) -> &'a Value {
    docs.iter()
        .find(|d| kind_name(d) == (kind.to_string(), name.to_string()))
        .unwrap_or_else(|| panic!("no {kind}/{name} in deploy/k8s/base"))
}

#[test]
fn every_container_command_line_passes_the_binarys_own_check() {
    let (compose, _) = compose_containers();
    let (k8s, _) = k8s_containers();
    let roles: Vec<(&str, &str)> = compose
        .iter()
        .chain(&k8s)
        .map(|c| (c.origin.as_str(), c.args[0].as_str()))
        .collect();
    for role in ["learner", "actor"] {
        assert_eq!(
            roles.iter().filter(|(_, r)| *r == role).count(),
            2,
            "one {role} in compose and one in Kubernetes: {roles:?}"
        );
    }
    let mut failures = Vec::new();
    for c in compose.iter().chain(&k8s) {
        if c.args[0] == "learner" {
            assert!(
                flag(&c.args, "--config").is_some_and(|p| c.files.contains_key(p)),
                "{}: the learner reads the mounted TOML config ({:?})",
                c.origin,
                c.files
            );
        }
        assert!(c.token.is_some(), "{}: no MAGAIL_TOKEN", c.origin);
        // Collect, so every manifest is reported, then fail with all of them.
        if let Err(e) = std::panic::catch_unwind(|| assert_check_passes(c)) {
            failures.push(
                e.downcast_ref::<String>()
                    .cloned()
                    .unwrap_or_else(|| format!("{}: check panicked", c.origin)),
            );
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

#[test]
fn the_check_refuses_what_the_containers_would_refuse() {
    // The validation above is only worth something if --check really fails: a config key the
    // loader does not know, an unknown flag, a bad token, a learner URL without a scheme.
    let (k8s, _) = k8s_containers();
    let learner = k8s.iter().find(|c| c.args[0] == "learner").unwrap();
    let config_path = flag(&learner.args, "--config").unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let good = std::fs::read_to_string(&learner.files[&config_path]).unwrap();
    std::fs::write(&bad, format!("{good}\n[trpo]\nmax_kll = 0.01\n")).unwrap();
    let without_resume = Container {
        origin: learner.origin.clone(),
        args: learner
            .args
            .iter()
            .filter(|a| *a != "--resume")
            .cloned()
            .collect(),
        files: learner.files.clone(),
        token: learner.token.clone(),
    };
    let (ok, _, stderr) = check(&without_resume, Some((config_path.as_str(), bad.as_path())));
    assert!(!ok && stderr.contains("max_kll"), "{stderr}");
    let (ok, _, stderr) = check(
        &Container {
            token: Some("has a space".into()),
            ..without_resume.clone()
        },
        None,
    );
    assert!(!ok && stderr.contains("auth token"), "{stderr}");
    // The manifests listen on every interface: that is allowed only because they carry the
    // Secret's token; without it the learner refuses to start, naming the address.
    let listen = flag(&learner.args, "--listen").unwrap().to_string();
    let (ok, _, stderr) = check(
        &Container {
            token: None,
            ..without_resume
        },
        None,
    );
    assert!(
        !ok && stderr.contains(&format!(
            "refusing to listen on {listen} without an auth token"
        )),
        "{stderr}"
    );

    let actor = k8s.iter().find(|c| c.args[0] == "actor").unwrap();
    let mut args = actor.args.clone();
    args.push("--no-such-flag".into());
    let (ok, _, stderr) = check(
        &Container {
            origin: actor.origin.clone(),
            args,
            files: BTreeMap::new(),
            token: actor.token.clone(),
        },
        None,
    );
    assert!(!ok && stderr.contains("--no-such-flag"), "{stderr}");
    let mut args = actor.args.clone();
    let i = args.iter().position(|a| a == "--learner").unwrap();
    args[i + 1] = "magail-learner:50051".into();
    let (ok, _, stderr) = check(
        &Container {
            origin: actor.origin.clone(),
            args,
            files: BTreeMap::new(),
            token: actor.token.clone(),
        },
        None,
    );
    assert!(!ok && stderr.contains("learner URL"), "{stderr}");
}

#[test]
fn ports_names_and_probes_agree_across_dockerfile_manifests_and_prometheus() {
    let dockerfile = std::fs::read_to_string(deploy_dir().join("Dockerfile")).unwrap();
    assert!(
        dockerfile
            .lines()
            .any(|l| l.trim() == r#"ENTRYPOINT ["magail"]"#),
        "the image's entrypoint is the magail binary"
    );
    let exposed: Vec<u16> = dockerfile
        .lines()
        .filter_map(|l| l.trim().strip_prefix("EXPOSE "))
        .flat_map(|l| l.split_whitespace().map(|p| p.parse::<u16>().unwrap()))
        .collect();

    let (k8s, docs) = k8s_containers();
    let learner = k8s.iter().find(|c| c.args[0] == "learner").unwrap();
    let actor = k8s.iter().find(|c| c.args[0] == "actor").unwrap();
    assert!(
        learner.args.iter().any(|a| a == "--resume"),
        "the StatefulSet's learner always resumes"
    );
    let grpc = port_of(flag(&learner.args, "--listen").unwrap());
    let metrics = port_of(flag(&learner.args, "--metrics-addr").unwrap());
    let actor_metrics = port_of(flag(&actor.args, "--metrics-addr").unwrap());
    for p in [grpc, metrics, actor_metrics] {
        assert!(exposed.contains(&p), "port {p} is not EXPOSEd: {exposed:?}");
    }

    let sts = find_doc(&docs, "StatefulSet", "magail-learner");
    let service_name = str_of(get(sts, &["spec", "serviceName"]));
    let svc = find_doc(&docs, "Service", &service_name);
    let svc_ports: BTreeMap<String, u16> = get(svc, &["spec", "ports"])
        .as_sequence()
        .unwrap()
        .iter()
        .map(|p| {
            (
                str_of(get(p, &["name"])),
                str_of(get(p, &["port"])).parse().unwrap(),
            )
        })
        .collect();
    assert_eq!(svc_ports.get("grpc"), Some(&grpc), "{svc_ports:?}");
    assert_eq!(svc_ports.get("metrics"), Some(&metrics), "{svc_ports:?}");
    let url = flag(&actor.args, "--learner").unwrap();
    assert_eq!(
        url,
        format!("http://{service_name}:{grpc}"),
        "actors reach the learner's Service"
    );

    let lc = &get(sts, &["spec", "template", "spec", "containers"])[0];
    for probe in ["readinessProbe", "livenessProbe"] {
        let port: u16 = str_of(get(lc, &[probe, "grpc", "port"])).parse().unwrap();
        assert_eq!(port, grpc, "the learner's {probe} is a gRPC health check");
    }
    for c in [
        lc,
        &get(
            find_doc(&docs, "Deployment", "magail-actor"),
            &["spec", "template", "spec", "containers"],
        )[0],
    ] {
        for r in ["requests", "limits"] {
            for what in ["cpu", "memory"] {
                get(c, &["resources", r, what]);
            }
        }
    }
    for (kind, name, port) in [
        ("StatefulSet", "magail-learner", metrics),
        ("Deployment", "magail-actor", actor_metrics),
    ] {
        let ann = get(
            find_doc(&docs, kind, name),
            &["spec", "template", "metadata", "annotations"],
        );
        assert_eq!(str_of(get(ann, &["prometheus.io/scrape"])), "true");
        assert_eq!(str_of(get(ann, &["prometheus.io/port"])), port.to_string());
        assert_eq!(str_of(get(ann, &["prometheus.io/path"])), "/metrics");
    }
    let claims = get(sts, &["spec", "volumeClaimTemplates"])
        .as_sequence()
        .unwrap();
    let claim = str_of(get(&claims[0], &["metadata", "name"]));
    let run_dir = flag(&learner.args, "--run-dir").unwrap();
    let mounted = get(lc, &["volumeMounts"])
        .as_sequence()
        .unwrap()
        .iter()
        .any(|m| {
            str_of(get(m, &["name"])) == claim
                && run_dir.starts_with(&str_of(get(m, &["mountPath"])))
        });
    assert!(
        mounted,
        "the run directory {run_dir} is on the claim {claim}"
    );

    // The overlay may change replicas and resources, never the command lines checked above.
    let overlay = deploy_dir().join("k8s/overlays/more-actors");
    for entry in std::fs::read_dir(&overlay).unwrap() {
        let p = entry.unwrap().path();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(
            !text.contains("args:") && !text.contains("command:"),
            "{} changes a container command line; check it here too",
            p.display()
        );
    }

    // Compose: the same ports, and Prometheus scrapes what the services serve.
    let (compose, doc) = compose_containers();
    let cl = compose.iter().find(|c| c.args[0] == "learner").unwrap();
    let ca = compose.iter().find(|c| c.args[0] == "actor").unwrap();
    let c_grpc = port_of(flag(&cl.args, "--listen").unwrap());
    let c_metrics = port_of(flag(&cl.args, "--metrics-addr").unwrap());
    let c_actor_metrics = port_of(flag(&ca.args, "--metrics-addr").unwrap());
    assert_eq!(
        flag(&ca.args, "--learner").unwrap(),
        format!("http://learner:{c_grpc}")
    );
    let actor_svc = get(&doc, &["services", "actor"]);
    assert!(
        actor_svc.get("container_name").is_none() && actor_svc.get("ports").is_none(),
        "a scalable actor has no container name and no host ports"
    );
    let prom = read_yaml_docs(&deploy_dir().join("prometheus.yml")).remove(0);
    let jobs = get(&prom, &["scrape_configs"]).as_sequence().unwrap();
    let targets: Vec<String> = jobs
        .iter()
        .filter_map(|j| j.get("static_configs"))
        .flat_map(|s| s.as_sequence().unwrap().iter())
        .flat_map(|s| strings(get(s, &["targets"])))
        .collect();
    assert!(
        targets.contains(&format!("learner:{c_metrics}")),
        "{targets:?}"
    );
    let dns = jobs
        .iter()
        .filter_map(|j| j.get("dns_sd_configs"))
        .flat_map(|s| s.as_sequence().unwrap().iter())
        .find(|s| strings(get(s, &["names"])).contains(&"actor".to_string()))
        .expect("actors are discovered by the compose DNS name `actor`");
    assert_eq!(str_of(get(dns, &["port"])), c_actor_metrics.to_string());
}

/// A child process, killed and reaped when dropped, with its output collected.
struct Proc {
    name: &'static str,
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Arc<Mutex<Vec<String>>>,
}

impl Proc {
    fn spawn(name: &'static str, mut cmd: Command) -> Proc {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let (tx, lines) = mpsc::channel();
        let log = Arc::new(Mutex::new(Vec::new()));
        let streams: [Box<dyn Read + Send>; 2] = [
            Box::new(child.stdout.take().unwrap()),
            Box::new(child.stderr.take().unwrap()),
        ];
        for stream in streams {
            let (log, tx) = (Arc::clone(&log), tx.clone());
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    log.lock().unwrap().push(line.clone());
                    let _ = tx.send(line);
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

    fn wait_line(&mut self, prefix: &str, limit: Duration) -> String {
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

    fn text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    fn assert_running(&mut self) {
        if let Some(st) = self.child.try_wait().unwrap() {
            panic!("{} exited ({st}):\n{}", self.name, self.text());
        }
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

/// `GET path` on 127.0.0.1:port; the status code and body.
fn http_get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut s =
        TcpStream::connect_timeout(&([127, 0, 0, 1], port).into(), Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(format!("GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").as_bytes())
        .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    let (head, body) = out.split_once("\r\n\r\n")?;
    let code = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((code, body.to_string()))
}

fn free_loopback_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

const PROMETHEUS: &str = "/usr/bin/prometheus";

#[test]
fn a_real_prometheus_scrapes_a_running_learner() {
    if !Path::new(PROMETHEUS).is_file() {
        let how = "install Debian's package: apt-get install --no-install-recommends prometheus \
                   (.ci/validate-deploy does)";
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!(
                "CI: {PROMETHEUS} is missing; .ci/run must install it before cargo test ({how})"
            );
        }
        panic!("{PROMETHEUS} is missing: this test runs a real Prometheus server; {how}");
    }
    let dir = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_magail"));
    cmd.args([
        "learner",
        "--preset",
        "tiny",
        "--run-dir",
        "run",
        "--listen",
        "127.0.0.1:0",
        "--metrics-addr",
        "127.0.0.1:0",
    ])
    .current_dir(dir.path())
    .env_remove("MAGAIL_TOKEN")
    .env("NO_COLOR", "1");
    let mut learner = Proc::spawn("learner", cmd);
    let metrics_url = learner.wait_line("metrics on ", Duration::from_secs(60));
    let target = metrics_url
        .strip_prefix("http://")
        .and_then(|r| r.strip_suffix("/metrics"))
        .unwrap_or_else(|| panic!("unexpected metrics line {metrics_url:?}"))
        .to_string();
    assert!(target.starts_with("127.0.0.1:"), "{target}");

    let config = dir.path().join("prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n\
             scrape_configs:\n  - job_name: magail-learner\n    metrics_path: /metrics\n    \
             static_configs:\n      - targets: [\"{target}\"]\n"
        ),
    )
    .unwrap();
    let port = free_loopback_port();
    let mut cmd = Command::new(PROMETHEUS);
    cmd.arg(format!("--config.file={}", config.display()))
        .arg(format!(
            "--storage.tsdb.path={}",
            dir.path().join("tsdb").display()
        ))
        .arg(format!("--web.listen-address=127.0.0.1:{port}"))
        .current_dir(dir.path());
    let mut prometheus = Proc::spawn("prometheus", cmd);

    let deadline = Instant::now() + Duration::from_secs(90);
    let (names, up) = loop {
        learner.assert_running();
        prometheus.assert_running();
        let names = http_get(port, "/api/v1/label/__name__/values");
        let up = http_get(
            port,
            "/api/v1/query?query=up%7Bjob%3D%22magail-learner%22%7D",
        );
        if let (Some((200, names)), Some((200, up))) = (names, up) {
            let names: serde_json::Value = serde_json::from_str(&names).unwrap();
            let magail: Vec<String> = names["data"]
                .as_array()
                .unwrap()
                .iter()
                .filter_map(|n| n.as_str())
                .filter(|n| n.starts_with("magail_"))
                .map(String::from)
                .collect();
            if !magail.is_empty() {
                break (magail, up);
            }
        }
        assert!(
            Instant::now() < deadline,
            "Prometheus had no magail_ series within 90 s.\nprometheus:\n{}\nlearner:\n{}",
            prometheus.text(),
            learner.text()
        );
        std::thread::sleep(Duration::from_millis(250));
    };
    for expected in [
        "magail_policy_version",
        "magail_connected_actors",
        "magail_phase",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} not scraped: {names:?}"
        );
    }
    let up: serde_json::Value = serde_json::from_str(&up).unwrap();
    let sample = &up["data"]["result"][0];
    assert_eq!(sample["metric"]["instance"], target.as_str(), "{up}");
    assert_eq!(sample["value"][1], "1", "the scrape target is up: {up}");

    // A value through the query API, not only a name: the learner's connected actors (none).
    let (code, body) = http_get(port, "/api/v1/query?query=magail_connected_actors").unwrap();
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["data"]["result"][0]["value"][1], "0", "{body}");

    drop(prometheus);
    drop(learner);
}
