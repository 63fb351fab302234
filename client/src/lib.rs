//! The one gRPC client of the learner. Every process that talks to a learner — `magail actor`,
//! `magail eval --remote`, `magail bench load` and `magail launch`'s progress display — builds
//! its connection here, so the URL rules, TLS trust, the bearer token, compression and message
//! limits cannot differ between them.
//!
//! Invariant: nothing here retries or sleeps; reconnect policy (backoff, giving up) belongs to
//! the caller, which knows whether it is a long-lived actor or a one-shot command.

use std::time::Duration;

use magail_proto::auth::ClientAuth;
use magail_proto::v1::learner_client::LearnerClient;
use thiserror::Error;
use tonic::codec::CompressionEncoding;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// A connected (or lazily connecting) client of the learner's gRPC API, with the token attached
/// to every request.
pub type LearnerConnection = LearnerClient<InterceptedService<Channel, ClientAuth>>;

/// Largest message a client accepts from the learner (snapshots arrive in chunks well below it).
pub const MAX_DECODING_BYTES: usize = 4 << 20;

#[derive(Debug, Error)]
pub enum ClientError {
    #[error("learner URL {url:?}: {reason}")]
    Url { url: String, reason: String },
    #[error("with a TLS CA the learner URL must start with https:// (got {0:?})")]
    TlsNeedsHttps(String),
    #[error("TLS configuration for {url}: {reason}")]
    Tls { url: String, reason: String },
    #[error("the bearer token cannot be sent: {0}")]
    Token(String),
    #[error("cannot read the TLS CA {path}: {source}")]
    ReadCa {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot reach the learner at {url}: {reason}")]
    Connect { url: String, reason: String },
}

/// How to reach a learner.
#[derive(Clone, Debug, Default)]
pub struct ConnectOptions {
    /// Bearer token sent with every request (`None`: no authorization metadata).
    pub token: Option<String>,
    /// PEM of the CA to trust; the URL must then be `https://`.
    pub tls_ca: Option<Vec<u8>>,
    /// Give up a connection attempt after this long (`None`: tonic's default, no limit).
    pub connect_timeout: Option<Duration>,
    /// gzip requests and ask for gzip answers (the learner accepts and offers both).
    pub compress: bool,
    /// HTTP/2 keep-alive pings at this interval, the connection dropped when one goes unanswered
    /// as long (long-lived actors; `None` for one-shot commands).
    pub keep_alive: Option<Duration>,
}

impl ConnectOptions {
    /// Reads the CA file at `path` into [`ConnectOptions::tls_ca`].
    pub fn with_ca_file(mut self, path: &std::path::Path) -> Result<ConnectOptions, ClientError> {
        let pem = std::fs::read(path).map_err(|source| ClientError::ReadCa {
            path: path.display().to_string(),
            source,
        })?;
        self.tls_ca = Some(pem);
        Ok(self)
    }
}

/// A learner address with everything needed to connect to it, checked once.
#[derive(Clone, Debug)]
pub struct Learner {
    url: String,
    endpoint: Endpoint,
    auth: ClientAuth,
    compress: bool,
}

impl Learner {
    /// Checks `url`, the CA and the token; connects nothing yet.
    pub fn new(url: &str, opts: &ConnectOptions) -> Result<Learner, ClientError> {
        let bad = |reason: String| ClientError::Url {
            url: url.to_string(),
            reason,
        };
        let uri: tonic::codegen::http::Uri = url.parse().map_err(|e| bad(format!("{e}")))?;
        if !matches!(uri.scheme_str(), Some("http" | "https")) || uri.host().is_none() {
            return Err(bad("must look like http://HOST:PORT (or https://)".into()));
        }
        let mut endpoint =
            Endpoint::from_shared(url.to_string()).map_err(|e| ClientError::Url {
                url: url.to_string(),
                reason: e.to_string(),
            })?;
        if let Some(ca) = &opts.tls_ca {
            if !url.starts_with("https://") {
                return Err(ClientError::TlsNeedsHttps(url.to_string()));
            }
            endpoint = endpoint
                .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca)))
                .map_err(|e| ClientError::Tls {
                    url: url.to_string(),
                    reason: e.to_string(),
                })?;
        }
        if let Some(t) = opts.connect_timeout {
            endpoint = endpoint.connect_timeout(t);
        }
        if let Some(k) = opts.keep_alive {
            endpoint = endpoint.http2_keep_alive_interval(k).keep_alive_timeout(k);
        }
        // Episodes and acks are small messages on a stream: never hold them back for Nagle.
        endpoint = endpoint.tcp_nodelay(true);
        let auth = ClientAuth::new(opts.token.as_deref())
            .map_err(|e| ClientError::Token(e.to_string()))?;
        Ok(Learner {
            url: url.to_string(),
            endpoint,
            auth,
            compress: opts.compress,
        })
    }

    /// The URL as given.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Opens one HTTP/2 connection now.
    pub async fn connect(&self) -> Result<LearnerConnection, ClientError> {
        Ok(self.client(self.open_channel().await?))
    }

    /// Opens one HTTP/2 connection now, for sharing between this API's client
    /// ([`Learner::client`]) and another service on the same port (gRPC health).
    pub async fn open_channel(&self) -> Result<Channel, ClientError> {
        self.endpoint
            .connect()
            .await
            .map_err(|e| ClientError::Connect {
                url: self.url.clone(),
                reason: e.to_string(),
            })
    }

    /// A client whose connection is opened by its first request (one HTTP/2 connection per call
    /// of this function, as separate processes would have).
    pub fn connect_lazy(&self) -> LearnerConnection {
        self.client(self.endpoint.connect_lazy())
    }

    /// This API's client on an open `channel` (with the token, limits and compression).
    pub fn client(&self, channel: Channel) -> LearnerConnection {
        let client = LearnerClient::with_interceptor(channel, self.auth.clone())
            .max_decoding_message_size(MAX_DECODING_BYTES);
        if self.compress {
            client
                .send_compressed(CompressionEncoding::Gzip)
                .accept_compressed(CompressionEncoding::Gzip)
        } else {
            client
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ca_needs_an_https_url() {
        let opts = ConnectOptions {
            tls_ca: Some(b"-----BEGIN CERTIFICATE-----\n".to_vec()),
            ..ConnectOptions::default()
        };
        let err = Learner::new("http://127.0.0.1:50051", &opts).unwrap_err();
        assert!(matches!(err, ClientError::TlsNeedsHttps(_)), "{err}");
        assert!(err.to_string().contains("https://"), "{err}");
    }

    #[test]
    fn a_malformed_url_is_named_in_the_error() {
        let err = Learner::new("not a url", &ConnectOptions::default()).unwrap_err();
        assert!(err.to_string().contains("\"not a url\""), "{err}");
    }

    #[test]
    fn a_token_that_is_not_header_text_is_refused_before_connecting() {
        let opts = ConnectOptions {
            token: Some("line\nbreak".into()),
            ..ConnectOptions::default()
        };
        let err = Learner::new("http://127.0.0.1:50051", &opts).unwrap_err();
        assert!(matches!(err, ClientError::Token(_)), "{err}");
    }

    #[test]
    fn a_missing_ca_file_names_its_path() {
        let err = ConnectOptions::default()
            .with_ca_file(std::path::Path::new("/nonexistent/ca.pem"))
            .unwrap_err();
        assert!(err.to_string().contains("/nonexistent/ca.pem"), "{err}");
    }

    #[tokio::test]
    async fn nothing_listening_is_a_connect_error_naming_the_url() {
        // Bind and drop a loopback listener so the port is very likely free.
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let url = format!("http://127.0.0.1:{port}");
        let opts = ConnectOptions {
            connect_timeout: Some(Duration::from_secs(2)),
            ..ConnectOptions::default()
        };
        let err = Learner::new(&url, &opts)
            .unwrap()
            .connect()
            .await
            .unwrap_err();
        assert!(matches!(err, ClientError::Connect { .. }), "{err}");
        assert!(err.to_string().contains(&url), "{err}");
    }
}
