//! The learner process's threads by role, so that one kind of work cannot starve another:
//!
//! - **control** — the caller's tokio runtime: HTTP/2 connections, health, Join, Status,
//!   Evaluate admission, WatchSnapshots, `/metrics`, and the training task's orchestration.
//!   Nothing CPU-heavy runs here, so probes answer while everything else is saturated.
//! - **ingest** — a small runtime of its own (`magail-ingest-*`, lowered OS priority) that
//!   runs every StreamTrajectories handler: protobuf decoding of the trajectory messages,
//!   validation and the hand-over to the batch. Its worker count caps the CPU decoding can
//!   take; when it falls behind, unread data waits in the HTTP/2 flow-control windows and
//!   actors are slowed down (never dropped).
//! - **train** — a fixed rayon pool (`magail-train-*`) for setup, BC, GAIL updates and the
//!   final evaluation. Fixed threads also mean a fixed set of malloc arenas: an update's
//!   freed working memory is reused by the next update instead of piling up in the arenas of
//!   ever new blocking threads.
//! - **eval** — the Evaluate RPC's own rayon pool behind a semaphore (see `mod.rs`).

/// How much lower (in nice steps) the ingest threads run than the rest of the process. While
/// an update runs, episodes ingested are QUEUE_FULL or stale anyway, so training and the
/// control plane go first.
pub(crate) const INGEST_NICE: i32 = 5;

/// Lowers the calling thread's OS scheduling priority by `steps` nice levels (Linux: per
/// thread). Best effort: a failure is logged at debug level and otherwise ignored.
pub(crate) fn lower_this_thread(steps: i32) {
    #[cfg(target_os = "linux")]
    {
        let tid = rustix::thread::gettid();
        let now = rustix::process::getpriority_process(Some(tid)).unwrap_or(0);
        if let Err(e) = rustix::process::setpriority_process(Some(tid), (now + steps).min(19)) {
            tracing::debug!("cannot lower the priority of thread {tid:?}: {e}");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = steps;
}

/// The nice value of the calling thread (Linux; 0 elsewhere).
#[cfg(test)]
pub(crate) fn this_thread_nice() -> i32 {
    #[cfg(target_os = "linux")]
    {
        rustix::process::getpriority_process(Some(rustix::thread::gettid())).unwrap_or(0)
    }
    #[cfg(not(target_os = "linux"))]
    0
}

/// A tokio runtime owned by the learner. Dropping it never blocks (it may be dropped inside
/// the control runtime): its tasks are cancelled and its threads left to exit.
#[derive(Debug)]
pub(crate) struct OwnedRuntime {
    rt: Option<tokio::runtime::Runtime>,
    handle: tokio::runtime::Handle,
}

impl OwnedRuntime {
    /// The ingest runtime: `threads` workers at lowered priority.
    pub fn ingest(threads: usize) -> std::io::Result<OwnedRuntime> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads.max(1))
            .thread_name("magail-ingest")
            .on_thread_start(|| lower_this_thread(INGEST_NICE))
            .enable_time()
            .build()?;
        Ok(OwnedRuntime {
            handle: rt.handle().clone(),
            rt: Some(rt),
        })
    }

    pub fn handle(&self) -> &tokio::runtime::Handle {
        &self.handle
    }
}

impl Drop for OwnedRuntime {
    fn drop(&mut self) {
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// The default number of ingest threads: half the cores, at least one.
pub fn default_ingest_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1))
}

/// The training pool: one thread per core.
pub(crate) fn train_pool() -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("magail-train-{i}"))
        .build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ingest_threads_run_at_lower_priority() {
        let rt = OwnedRuntime::ingest(1).expect("runtime");
        let base = this_thread_nice();
        let (tx, rx) = std::sync::mpsc::channel();
        rt.handle().spawn(async move {
            let name = std::thread::current().name().map(str::to_owned);
            let _ = tx.send((this_thread_nice(), name));
        });
        let (nice, name) = rx
            .recv_timeout(std::time::Duration::from_secs(10))
            .expect("the ingest task ran");
        assert_eq!(name.as_deref(), Some("magail-ingest"));
        if cfg!(target_os = "linux") {
            assert_eq!(nice, (base + INGEST_NICE).min(19));
        }
    }
}
