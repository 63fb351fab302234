//! Whether a trajectory stream ended between episodes or in the middle of one.
//!
//! tonic's `Streaming` reports a connection that went away the same way whether a message was
//! half received or not, so the learner used to count every such end as a broken stream that
//! dropped an episode — also an actor leaving cleanly after the learner's goodbye.
//! [`TrackFraming`] wraps the `magail.v1.Learner` service and, for each StreamTrajectories
//! request, follows the gRPC message framing (1 flag byte, a 4-byte big-endian length, the
//! message) of the body as tonic reads it, in a [`FrameWatch`] the handler finds in the
//! request's extensions. tonic only reads more of the body when no whole message is buffered,
//! so "at a message boundary" means nothing was half received.

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use tonic::body::Body as TonicBody;
use tonic::codegen::{Body, Bytes, Service, http};
use tonic::server::NamedService;

use super::state::lock;

/// Where a request body is in the gRPC framing.
#[derive(Debug, Default)]
struct Framing {
    /// Bytes of the current message's 5-byte prefix seen so far.
    header: [u8; 5],
    have: usize,
    /// Message bytes still to come after the prefix.
    remaining: u64,
    /// The body ended (end of stream) or failed (reset, connection lost).
    ended: bool,
}

impl Framing {
    fn feed(&mut self, mut data: &[u8]) {
        while !data.is_empty() {
            if self.remaining > 0 {
                let k = (self.remaining.min(data.len() as u64)) as usize;
                self.remaining -= k as u64;
                data = &data[k..];
                continue;
            }
            let k = (5 - self.have).min(data.len());
            self.header[self.have..self.have + k].copy_from_slice(&data[..k]);
            self.have += k;
            data = &data[k..];
            if self.have == 5 {
                let len = [
                    self.header[1],
                    self.header[2],
                    self.header[3],
                    self.header[4],
                ];
                self.remaining = u64::from(u32::from_be_bytes(len));
                self.have = 0;
            }
        }
    }

    fn mid_message(&self) -> bool {
        self.have > 0 || self.remaining > 0
    }
}

/// How a stream's request body stands when the handler stops reading it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BodyEnd {
    /// It ended or failed exactly between two messages: nothing was lost.
    BetweenMessages,
    /// It ended or failed with a message partly received: that message is lost.
    MidMessage,
    /// It is still open (tonic stopped by itself: a message over the size limit, or one that
    /// does not decode).
    Open,
}

/// The framing state of one request body, shared by the body and the handler.
#[derive(Clone, Debug, Default)]
pub(crate) struct FrameWatch(Arc<Mutex<Framing>>);

impl FrameWatch {
    pub fn end(&self) -> BodyEnd {
        let f = lock(&self.0);
        match (f.ended, f.mid_message()) {
            (_, true) => BodyEnd::MidMessage,
            (true, false) => BodyEnd::BetweenMessages,
            (false, false) => BodyEnd::Open,
        }
    }
}

/// A request body that reports what passes through it to its [`FrameWatch`].
struct Tracked {
    inner: TonicBody,
    watch: FrameWatch,
}

impl Body for Tracked {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, tonic::Status>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    lock(&self.watch.0).feed(data);
                }
            }
            Poll::Ready(Some(Err(_)) | None) => lock(&self.watch.0).ended = true,
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The service `S` with a [`FrameWatch`] on every StreamTrajectories request.
#[derive(Clone, Debug)]
pub(crate) struct TrackFraming<S> {
    inner: S,
}

impl<S> TrackFraming<S> {
    pub fn new(inner: S) -> Self {
        TrackFraming { inner }
    }
}

impl<S> Service<http::Request<TonicBody>> for TrackFraming<S>
where
    S: Service<http::Request<TonicBody>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<TonicBody>) -> Self::Future {
        if req.uri().path().ends_with("/StreamTrajectories") {
            let watch = FrameWatch::default();
            req.extensions_mut().insert(watch.clone());
            let req = req.map(|inner| TonicBody::new(Tracked { inner, watch }));
            return self.inner.call(req);
        }
        self.inner.call(req)
    }
}

impl<S: NamedService> NamedService for TrackFraming<S> {
    const NAME: &'static str = S::NAME;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(len: u32) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend_from_slice(&len.to_be_bytes());
        m.extend(std::iter::repeat_n(7u8, len as usize));
        m
    }

    #[test]
    fn the_framing_is_followed_across_any_split_of_the_bytes() {
        let mut stream = message(300);
        stream.extend(message(0));
        stream.extend(message(2_000));
        let boundaries = [0, 305, 310, stream.len()];
        // Every split point, in chunks of several sizes: mid-message exactly off the
        // boundaries.
        for chunk in [1, 3, 5, 64, 4096] {
            for cut in 0..=stream.len() {
                let mut f = Framing::default();
                for piece in stream[..cut].chunks(chunk) {
                    f.feed(piece);
                }
                assert_eq!(
                    f.mid_message(),
                    !boundaries.contains(&cut),
                    "cut at {cut}, chunks of {chunk}"
                );
            }
        }
    }

    #[test]
    fn an_end_is_clean_only_between_messages() {
        let w = FrameWatch::default();
        assert_eq!(w.end(), BodyEnd::Open);
        lock(&w.0).feed(&message(10));
        assert_eq!(w.end(), BodyEnd::Open);
        lock(&w.0).ended = true;
        assert_eq!(w.end(), BodyEnd::BetweenMessages);
        let w = FrameWatch::default();
        lock(&w.0).feed(&message(10)[..8]);
        assert_eq!(w.end(), BodyEnd::MidMessage);
        lock(&w.0).ended = true;
        assert_eq!(w.end(), BodyEnd::MidMessage);
    }
}
