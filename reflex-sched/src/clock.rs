//! Injectable time. Every timestamp and every paced sleep in the crate reads a [`Clock`]: the
//! real monotonic clock in production, a [`MockClock`] that tests advance explicitly. Capture,
//! launch and completion times, latencies, the hang timeout and the tick/frame pacing all go
//! through it.
//!
//! Not through it: the *blocking waits* of the threaded [`crate::Pipeline`], which are bounds on
//! how long a thread sleeps before re-checking its stop flag, not measurements. The policy
//! thread's wait for a request and for a new frame (`Condvar::wait_timeout_while`, at most
//! [`crate::PipelineConfig`]'s poll interval) and the shutdown's wait for each thread
//! (`mpsc::Receiver::recv_timeout`) run on the real clock; a [`MockClock`] does not shorten or
//! lengthen them. No metric is computed from them.
//!
//! Times are [`Duration`]s since the clock's own epoch (its creation for [`MonotonicClock`],
//! zero for [`MockClock`]), so they are plain numbers that serialise and subtract without
//! platform types.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A monotonic time source.
pub trait Clock: Send + Sync {
    /// The current time since the clock's epoch. Never decreases.
    fn now(&self) -> Duration;
    /// Blocks until [`Clock::now`] is at least `deadline` (returns at once if it already is).
    fn sleep_until(&self, deadline: Duration);
}

/// The real monotonic clock (`std::time::Instant`), epoch = construction.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }

    fn sleep_until(&self, deadline: Duration) {
        let now = self.now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
    }
}

/// A virtual clock for deterministic tests and simulations.
///
/// Time moves only when told: [`MockClock::advance`], [`MockClock::set`], or
/// [`Clock::sleep_until`], which jumps time forward to the deadline instead of waiting (virtual
/// time: a single driving thread runs as fast as the CPU allows). Clones share the same time.
/// Time never goes backwards. Meant for one driving thread; threaded code under test should use
/// [`MonotonicClock`], since a sleeping thread would move every other thread's time too.
#[derive(Debug, Clone, Default)]
pub struct MockClock {
    nanos: Arc<AtomicU64>,
}

impl MockClock {
    /// A mock clock at time zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Moves time forward by `d`.
    pub fn advance(&self, d: Duration) {
        self.nanos.fetch_add(to_nanos(d), Ordering::SeqCst);
    }

    /// Moves time to `t` if `t` is later than now (time never goes backwards).
    pub fn set(&self, t: Duration) {
        self.nanos.fetch_max(to_nanos(t), Ordering::SeqCst);
    }
}

impl Clock for MockClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::SeqCst))
    }

    fn sleep_until(&self, deadline: Duration) {
        self.set(deadline);
    }
}

fn to_nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now(&self) -> Duration {
        (**self).now()
    }

    fn sleep_until(&self, deadline: Duration) {
        (**self).sleep_until(deadline)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mock_clock_moves_only_when_told_and_never_back() {
        let c = MockClock::new();
        assert_eq!(c.now(), Duration::ZERO);
        c.advance(Duration::from_millis(20));
        assert_eq!(c.now(), Duration::from_millis(20));
        c.set(Duration::from_millis(5));
        assert_eq!(
            c.now(),
            Duration::from_millis(20),
            "set never goes backwards"
        );
        c.sleep_until(Duration::from_millis(60));
        assert_eq!(c.now(), Duration::from_millis(60));
        let shared = c.clone();
        shared.advance(Duration::from_millis(1));
        assert_eq!(c.now(), Duration::from_millis(61), "clones share time");
    }

    #[test]
    fn monotonic_clock_is_monotonic() {
        let c = MonotonicClock::new();
        let a = c.now();
        c.sleep_until(a + Duration::from_millis(1));
        assert!(c.now() >= a + Duration::from_millis(1));
    }
}
