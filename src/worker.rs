//! One helper for the project's worker threads: a named thread that is
//! asked to stop and joined when its owner is dropped, so no thread
//! outlives the part that started it; and `Pending`, a one-shot job on a
//! thread of its own whose answer the loop polls without waiting.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::thread::JoinHandle;
use std::time::Duration;

/// Whether the owner asked the thread to stop.
#[derive(Clone, Debug, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
    fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A thread stopped and joined on drop. A thread fed by a channel ends
/// when its sender is dropped: declare the sender before the `Worker` in
/// the owning struct (fields drop in order) and the join finds it ending.
pub struct Worker<T = ()> {
    stop: StopFlag,
    handle: Option<JoinHandle<T>>,
}

impl<T: Send + 'static> Worker<T> {
    pub fn spawn(name: &str, f: impl FnOnce(StopFlag) -> T + Send + 'static) -> std::io::Result<Self> {
        let stop = StopFlag::default();
        let s2 = stop.clone();
        let handle = std::thread::Builder::new().name(name.into()).spawn(move || f(s2))?;
        Ok(Self { stop, handle: Some(handle) })
    }

    /// Asks the thread to stop and waits for its result (`None` if it panicked).
    pub fn join(mut self) -> Option<T> {
        self.stop.request();
        self.handle.take().and_then(|h| h.join().ok())
    }
}

impl<T> Drop for Worker<T> {
    fn drop(&mut self) {
        self.stop.request();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A job's state when polled.
#[derive(Debug, PartialEq)]
pub enum Poll<T> {
    Ready(T),
    Waiting,
    /// The job's thread ended without an answer (it panicked).
    Gone,
}

/// A one-shot job (loading a policy or a recording, writing a goal image)
/// on its own thread. It is not joined when dropped: a job nobody waits
/// for any more finishes on its own, and ending a session must not wait
/// for a checkpoint to load.
pub struct Pending<T> {
    rx: Receiver<T>,
}

impl<T: Send + 'static> Pending<T> {
    pub fn spawn(name: &str, job: impl FnOnce() -> T + Send + 'static) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new().name(name.into()).spawn(move || {
            let _ = tx.send(job());
        })?;
        Ok(Self { rx })
    }

    /// The answer if it is there, without waiting.
    pub fn poll(&self) -> Poll<T> {
        match self.rx.try_recv() {
            Ok(v) => Poll::Ready(v),
            Err(TryRecvError::Empty) => Poll::Waiting,
            Err(TryRecvError::Disconnected) => Poll::Gone,
        }
    }

    /// Waits up to `timeout` for the answer.
    pub fn wait(&self, timeout: Duration) -> Poll<T> {
        match self.rx.recv_timeout(timeout) {
            Ok(v) => Poll::Ready(v),
            Err(RecvTimeoutError::Timeout) => Poll::Waiting,
            Err(RecvTimeoutError::Disconnected) => Poll::Gone,
        }
    }

    /// `wait` for up to `timeout`, or `poll` without one.
    pub fn check(&self, timeout: Option<Duration>) -> Poll<T> {
        match timeout {
            Some(t) => self.wait(t),
            None => self.poll(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_worker_is_stopped_and_joined_when_dropped() {
        let seen = Arc::new(AtomicBool::new(false));
        let s2 = seen.clone();
        let w = Worker::spawn("test", move |stop| {
            while !stop.requested() {
                std::thread::sleep(Duration::from_millis(1));
            }
            s2.store(true, Ordering::Relaxed);
        })
        .unwrap();
        drop(w);
        assert!(seen.load(Ordering::Relaxed), "the thread ran to its end before drop returned");
        let w = Worker::spawn("test", |stop| {
            while !stop.requested() {
                std::thread::yield_now();
            }
            7
        })
        .unwrap();
        assert_eq!(w.join(), Some(7));
    }

    #[test]
    fn a_pending_job_answers_once_and_a_panic_is_gone() {
        let p = Pending::spawn("job", || {
            std::thread::sleep(Duration::from_millis(20));
            5
        })
        .unwrap();
        assert_eq!(p.poll(), Poll::Waiting);
        assert_eq!(p.wait(Duration::from_secs(5)), Poll::Ready(5));
        #[allow(clippy::panic)]
        let q: Pending<u8> = Pending::spawn("job", || panic!("the job failed")).unwrap();
        assert_eq!(q.wait(Duration::from_secs(5)), Poll::Gone);
    }
}
