//! Shared-token authentication: `authorization: Bearer <token>` metadata on every call.
//!
//! [`ClientAuth`] adds the header on actors and evaluators, [`ServerAuth`] checks it on the
//! learner (UNAUTHENTICATED otherwise). Both are `tonic` interceptors; neither prints the
//! token in `Debug`.

use std::fmt;
use std::sync::Arc;

use tonic::metadata::{Ascii, MetadataMap, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The metadata key carrying the token.
pub const AUTH_METADATA_KEY: &str = "authorization";

/// The token cannot be sent as gRPC metadata.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    #[error("the auth token is empty")]
    Empty,
    #[error("the auth token must be visible ASCII without spaces")]
    NotAscii,
}

fn bearer_value(token: &str) -> Result<MetadataValue<Ascii>, TokenError> {
    if token.is_empty() {
        return Err(TokenError::Empty);
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(TokenError::NotAscii);
    }
    format!("Bearer {token}")
        .parse::<MetadataValue<Ascii>>()
        .map_err(|_| TokenError::NotAscii)
}

/// Compares without an early exit, so timing does not reveal a matching prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Checks `metadata` for `authorization: Bearer <expected>`.
pub fn check_token(metadata: &MetadataMap, expected: &str) -> Result<(), Status> {
    let Some(value) = metadata.get(AUTH_METADATA_KEY) else {
        return Err(Status::unauthenticated(
            "missing authorization metadata (this learner requires --auth-token)",
        ));
    };
    let given = value.as_bytes();
    let Some(token) = given.strip_prefix(b"Bearer ") else {
        return Err(Status::unauthenticated(
            "authorization metadata must be \"Bearer <token>\"",
        ));
    };
    if constant_time_eq(token, expected.as_bytes()) {
        Ok(())
    } else {
        Err(Status::unauthenticated("wrong auth token"))
    }
}

/// Client interceptor adding the token (or nothing, when built without one).
#[derive(Clone, Default)]
pub struct ClientAuth {
    value: Option<MetadataValue<Ascii>>,
}

impl ClientAuth {
    /// Sends `token` when given; `None` sends no authorization metadata.
    pub fn new(token: Option<&str>) -> Result<ClientAuth, TokenError> {
        Ok(ClientAuth {
            value: token.map(bearer_value).transpose()?,
        })
    }
}

impl fmt::Debug for ClientAuth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let token = if self.value.is_some() {
            "<redacted>"
        } else {
            "<none>"
        };
        f.debug_struct("ClientAuth").field("token", &token).finish()
    }
}

impl Interceptor for ClientAuth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.value {
            request.metadata_mut().insert(AUTH_METADATA_KEY, v.clone());
        }
        Ok(request)
    }
}

/// Server interceptor requiring the token (or letting everything through, when built
/// without one).
#[derive(Clone, Default)]
pub struct ServerAuth {
    token: Option<Arc<str>>,
}

impl ServerAuth {
    /// Requires `token` when given; `None` disables the check. An empty token is refused so
    /// that a blank `MAGAIL_TOKEN` cannot silently mean "no auth".
    pub fn new(token: Option<&str>) -> Result<ServerAuth, TokenError> {
        if let Some(t) = token {
            bearer_value(t)?;
        }
        Ok(ServerAuth {
            token: token.map(Arc::from),
        })
    }

    /// Whether a token is required.
    pub fn enabled(&self) -> bool {
        self.token.is_some()
    }
}

impl fmt::Debug for ServerAuth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let token = if self.token.is_some() {
            "<redacted>"
        } else {
            "<none>"
        };
        f.debug_struct("ServerAuth").field("token", &token).finish()
    }
}

impl Interceptor for ServerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(t) = &self.token {
            check_token(request.metadata(), t)?;
        }
        Ok(request)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_token_passes_the_server_check() {
        let mut client = ClientAuth::new(Some("s3cret-token")).unwrap();
        let mut server = ServerAuth::new(Some("s3cret-token")).unwrap();
        assert!(server.enabled());
        let req = client.call(Request::new(())).unwrap();
        assert_eq!(
            req.metadata()
                .get(AUTH_METADATA_KEY)
                .unwrap()
                .to_str()
                .unwrap(),
            "Bearer s3cret-token"
        );
        assert!(server.call(req).is_ok());
    }

    #[test]
    fn missing_or_wrong_tokens_are_unauthenticated() {
        let mut server = ServerAuth::new(Some("right")).unwrap();
        let cases = [
            (None, "missing authorization"),
            (Some("wrong"), "wrong auth token"),
            (Some("righ"), "wrong auth token"),
        ];
        for (token, needle) in cases {
            let mut client = ClientAuth::new(token).unwrap();
            let req = client.call(Request::new(())).unwrap();
            let s = server.call(req).unwrap_err();
            assert_eq!(s.code(), tonic::Code::Unauthenticated);
            assert!(s.message().contains(needle), "{}", s.message());
        }
        let mut req = Request::new(());
        req.metadata_mut()
            .insert(AUTH_METADATA_KEY, "right".parse().unwrap());
        let s = server.call(req).unwrap_err();
        assert!(s.message().contains("Bearer"), "{}", s.message());
    }

    #[test]
    fn no_token_means_no_check_and_bad_tokens_are_refused() {
        let mut open = ServerAuth::new(None).unwrap();
        assert!(!open.enabled());
        assert!(open.call(Request::new(())).is_ok());
        assert_eq!(ServerAuth::new(Some("")).unwrap_err(), TokenError::Empty);
        assert_eq!(
            ClientAuth::new(Some("two words")).unwrap_err(),
            TokenError::NotAscii
        );
        assert_eq!(
            ClientAuth::new(Some("é")).unwrap_err(),
            TokenError::NotAscii
        );
        let c = ClientAuth::new(Some("hidden")).unwrap();
        let s = ServerAuth::new(Some("hidden")).unwrap();
        assert!(!format!("{c:?}{s:?}").contains("hidden"));
    }
}
