//! The `/metrics` endpoint in the Prometheus text exposition format (version 0.0.4),
//! served by both the actor and the learner.
//!
//! Written by hand on a tokio `TcpListener` rather than pulled in as a crate: the format is a
//! few lines of text and the only request we answer is `GET /metrics`, so this costs no
//! compile time and no dependency. Every connection has a read deadline, requests are capped at
//! 8 KiB and at most [`MAX_CONNECTIONS`] are served at once (others are closed), so a
//! misbehaving scraper cannot hold memory or tasks.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// Scrapes served concurrently; further connections are closed at once.
pub const MAX_CONNECTIONS: usize = 16;
const MAX_REQUEST_BYTES: usize = 8 * 1024;
const READ_DEADLINE: Duration = Duration::from_secs(5);

/// Builds the text of one scrape.
#[derive(Debug, Default)]
pub struct Exposition {
    text: String,
}

fn escape_label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

fn fmt_value(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v == f64::INFINITY {
        "+Inf".into()
    } else if v == f64::NEG_INFINITY {
        "-Inf".into()
    } else {
        format!("{v}")
    }
}

impl Exposition {
    pub fn new() -> Exposition {
        Exposition::default()
    }

    /// `# HELP` and `# TYPE` lines of a family.
    pub fn family(&mut self, name: &str, kind: &str, help: &str) -> &mut Self {
        let _ = writeln!(self.text, "# HELP {name} {help}");
        let _ = writeln!(self.text, "# TYPE {name} {kind}");
        self
    }

    /// One sample line.
    pub fn sample(&mut self, name: &str, labels: &[(&str, &str)], value: f64) -> &mut Self {
        self.text.push_str(name);
        if !labels.is_empty() {
            self.text.push('{');
            for (i, (k, v)) in labels.iter().enumerate() {
                if i > 0 {
                    self.text.push(',');
                }
                let _ = write!(self.text, "{k}=\"{}\"", escape_label(v));
            }
            self.text.push('}');
        }
        let _ = writeln!(self.text, " {}", fmt_value(value));
        self
    }

    /// A counter family with one unlabelled sample.
    pub fn counter(&mut self, name: &str, help: &str, value: f64) -> &mut Self {
        self.family(name, "counter", help).sample(name, &[], value)
    }

    /// A gauge family with one unlabelled sample.
    pub fn gauge(&mut self, name: &str, help: &str, value: f64) -> &mut Self {
        self.family(name, "gauge", help).sample(name, &[], value)
    }

    /// The samples of a histogram (`_bucket`, `_sum`, `_count`) with extra labels; call
    /// [`Exposition::family`] with kind `histogram` once before.
    pub fn histogram(&mut self, name: &str, labels: &[(&str, &str)], h: &Histogram) -> &mut Self {
        let mut cumulative = 0u64;
        for (i, le) in h.bounds.iter().enumerate() {
            cumulative += h.counts[i];
            let le = fmt_value(*le);
            let mut l: Vec<(&str, &str)> = labels.to_vec();
            l.push(("le", &le));
            self.sample(&format!("{name}_bucket"), &l, cumulative as f64);
        }
        let mut l: Vec<(&str, &str)> = labels.to_vec();
        l.push(("le", "+Inf"));
        self.sample(&format!("{name}_bucket"), &l, h.count as f64);
        self.sample(&format!("{name}_sum"), labels, h.sum);
        self.sample(&format!("{name}_count"), labels, h.count as f64)
    }

    pub fn finish(self) -> String {
        self.text
    }
}

/// A fixed-bucket histogram (cumulative buckets are computed when rendered).
#[derive(Clone, Debug)]
pub struct Histogram {
    bounds: Vec<f64>,
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    /// Buckets with these upper bounds (ascending).
    pub fn new(bounds: &[f64]) -> Histogram {
        Histogram {
            bounds: bounds.to_vec(),
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    /// Buckets for latencies from 100 µs to 60 s.
    pub fn latency() -> Histogram {
        Histogram::new(&[
            1e-4, 5e-4, 1e-3, 5e-3, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
            60.0,
        ])
    }

    pub fn observe(&mut self, v: f64) {
        if !v.is_finite() {
            return;
        }
        if let Some(i) = self.bounds.iter().position(|b| v <= *b) {
            self.counts[i] += 1;
        }
        self.sum += v;
        self.count += 1;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn sum(&self) -> f64 {
        self.sum
    }
}

/// Something that renders the current scrape.
pub type Render = Arc<dyn Fn() -> String + Send + Sync>;

/// Serves `GET /metrics` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: TcpListener,
    render: Render,
    shutdown: impl std::future::Future<Output = ()>,
) {
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            accepted = listener.accept() => {
                let Ok((stream, peer)) = accepted else { continue };
                let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
                    tracing::debug!(%peer, "metrics: too many scrapes at once, closing a connection");
                    continue;
                };
                let render = Arc::clone(&render);
                tokio::spawn(async move {
                    if let Err(e) = answer(stream, &render).await {
                        tracing::debug!(%peer, "metrics: connection ended with {e}");
                    }
                    drop(permit);
                });
            }
        }
    }
}

/// Binds the metrics address (e.g. `127.0.0.1:0`) and returns the listener and its address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}

async fn answer(mut stream: TcpStream, render: &Render) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    let head = tokio::time::timeout(READ_DEADLINE, async {
        loop {
            let n = stream.read(&mut chunk).await?;
            if n == 0 {
                return Ok::<bool, std::io::Error>(false);
            }
            buf.extend_from_slice(&chunk[..n]);
            if buf.windows(4).any(|w| w == b"\r\n\r\n") || buf.windows(2).any(|w| w == b"\n\n") {
                return Ok(true);
            }
            if buf.len() > MAX_REQUEST_BYTES {
                return Ok(true);
            }
        }
    })
    .await;
    let complete = match head {
        Ok(r) => r?,
        Err(_) => return Ok(()), // deadline: drop the connection
    };
    if !complete {
        return Ok(());
    }
    let line = buf
        .split(|b| *b == b'\n')
        .next()
        .map(|l| String::from_utf8_lossy(l).trim().to_string())
        .unwrap_or_default();
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let path = path.split('?').next().unwrap_or("");
    let (status, ctype, body) = if buf.len() > MAX_REQUEST_BYTES {
        (
            "431 Request Header Fields Too Large",
            "text/plain",
            String::new(),
        )
    } else if method != "GET" && method != "HEAD" {
        ("405 Method Not Allowed", "text/plain", "only GET\n".into())
    } else if path == "/metrics" {
        (
            "200 OK",
            "text/plain; version=0.0.4; charset=utf-8",
            render(),
        )
    } else {
        ("404 Not Found", "text/plain", "try /metrics\n".into())
    };
    let body = if method == "HEAD" {
        String::new()
    } else {
        body
    };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body.as_bytes()).await?;
    stream.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_has_help_type_labels_and_histograms() {
        let mut h = Histogram::new(&[0.1, 1.0]);
        h.observe(0.05);
        h.observe(0.5);
        h.observe(5.0);
        let mut e = Exposition::new();
        e.counter("x_total", "Things.", 3.0);
        e.family("lat_seconds", "histogram", "Latency.");
        e.histogram("lat_seconds", &[("method", "Join")], &h);
        e.family("r_total", "counter", "By reason.")
            .sample("r_total", &[("reason", "a\"b")], 1.0);
        let t = e.finish();
        assert!(t.contains("# TYPE x_total counter\nx_total 3\n"), "{t}");
        assert!(
            t.contains("lat_seconds_bucket{method=\"Join\",le=\"0.1\"} 1\n"),
            "{t}"
        );
        assert!(
            t.contains("lat_seconds_bucket{method=\"Join\",le=\"1\"} 2\n"),
            "{t}"
        );
        assert!(
            t.contains("lat_seconds_bucket{method=\"Join\",le=\"+Inf\"} 3\n"),
            "{t}"
        );
        assert!(t.contains("lat_seconds_count{method=\"Join\"} 3\n"), "{t}");
        assert!(t.contains("r_total{reason=\"a\\\"b\"} 1\n"), "{t}");
    }

    #[test]
    fn serves_metrics_and_refuses_other_paths() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let (l, addr) = bind("127.0.0.1:0".parse().expect("addr"))
                .await
                .expect("bind");
            let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
            let server = tokio::spawn(serve(l, Arc::new(|| "m 1\n".to_string()), async {
                let _ = stop_rx.await;
            }));
            for (path, want) in [("/metrics", "200 OK"), ("/x", "404")] {
                let mut s = TcpStream::connect(addr).await.expect("connect");
                s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())
                    .await
                    .expect("write");
                let mut out = String::new();
                s.read_to_string(&mut out).await.expect("read");
                assert!(out.starts_with(&format!("HTTP/1.1 {want}")), "{out}");
                if want == "200 OK" {
                    assert!(out.ends_with("\r\n\r\nm 1\n"), "{out}");
                }
            }
            let _ = stop_tx.send(());
            server.await.expect("server task");
        });
    }
}
