//! Clocks for acquisition: a monotonic wall clock for real stages, and a virtual clock that
//! a simulated stage and the acquisition loop share, so that tests of timed motion run
//! instantly and give the same numbers every time.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Seconds since the clock started, and a way to wait on it.
pub trait Clock: Send + Sync {
    /// Seconds since the clock's start (monotonic, never decreasing).
    fn now_s(&self) -> f64;
    /// Waits `d` on this clock.
    fn sleep(&self, d: Duration);
}

/// The process's monotonic clock (`std::time::Instant`), from its creation.
#[derive(Clone, Copy, Debug)]
pub struct MonotonicClock {
    start: Instant,
}

impl MonotonicClock {
    /// A clock reading 0 now.
    pub fn new() -> Self {
        MonotonicClock {
            start: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn sleep(&self, d: Duration) {
        std::thread::sleep(d);
    }
}

/// A clock that only moves when slept on: `sleep(d)` advances it by `d` at once. Clones
/// share the same time.
#[derive(Clone, Debug, Default)]
pub struct VirtualClock(Arc<Mutex<f64>>);

impl VirtualClock {
    /// A clock reading 0.
    pub fn new() -> Self {
        Self::default()
    }
}

impl Clock for VirtualClock {
    fn now_s(&self) -> f64 {
        *self.0.lock().expect("clock")
    }
    fn sleep(&self, d: Duration) {
        *self.0.lock().expect("clock") += d.as_secs_f64();
    }
}

/// A shared clock.
pub type SharedClock = Arc<dyn Clock>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn virtual_clock_advances_only_when_slept_and_clones_share_it() {
        let c = VirtualClock::new();
        let d = c.clone();
        assert_eq!(c.now_s(), 0.0);
        d.sleep(Duration::from_millis(250));
        assert_eq!(c.now_s(), 0.25);
        let m = MonotonicClock::new();
        let a = m.now_s();
        m.sleep(Duration::from_millis(2));
        assert!(m.now_s() >= a + 0.002);
    }
}
