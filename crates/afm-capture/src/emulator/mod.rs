//! Firmware emulators on pseudo-terminals, for tests and demos without hardware.
//!
//! Each emulator owns the master side of a `TTYPort::pair()` and runs the firmware's
//! protocol byte for byte in a thread, with motion that takes real time, so a backend talks
//! to it exactly as it would to the device (the slave side, `/dev/pts/N`). Faults are
//! injected per command: the next command whose text starts with a given prefix is refused,
//! ignored, answered with garbage, makes the axis hit a limit mid-move, or makes the port
//! vanish (the master side is closed, as when a USB adapter is pulled).
//!
//! Compiled for tests and with the `emulators` feature (for CLI demos).

pub mod grbl;
pub mod ptu_d46;

use std::io::{ErrorKind, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

/// A fault to inject into the next matching command.
#[derive(Clone, Debug, PartialEq)]
pub enum Fault {
    /// Refuse the command with this message (`! message` / `error:N` with N parsed from it).
    Refuse(String),
    /// Swallow the command: no reply at all.
    Silent,
    /// Answer with these bytes instead of the reply.
    Garbage(Vec<u8>),
    /// Start the move but stop half-way as if an axis hit its limit switch.
    LimitHitMidMove,
    /// Close the port without replying, as if the cable were pulled.
    Vanish,
}

/// State shared between an emulator thread and its handle.
#[derive(Default)]
pub(crate) struct Shared {
    faults: Mutex<Vec<(String, Fault)>>,
    received: Mutex<Vec<String>>,
    stop: AtomicBool,
}

impl Shared {
    /// Records `command` and returns the fault armed for it, if any (each fires once).
    pub(crate) fn on_command(&self, command: &str) -> Option<Fault> {
        self.received.lock().unwrap().push(command.to_string());
        let mut faults = self.faults.lock().unwrap();
        let up = command.to_ascii_uppercase();
        let i = faults
            .iter()
            .position(|(prefix, _)| up.starts_with(&prefix.to_ascii_uppercase()))?;
        Some(faults.remove(i).1)
    }
}

/// The firmware side of an emulator, driven by [`spawn`].
pub(crate) trait Firmware: Send + 'static {
    /// One byte from the host.
    fn input(&mut self, byte: u8, now: Instant, out: &mut Vec<u8>, shared: &Shared);
    /// Advances motion to `now`, writing asynchronous reports and deferred replies.
    fn tick(&mut self, now: Instant, out: &mut Vec<u8>, shared: &Shared);
    /// True once the firmware wants the port closed (an injected `Vanish`).
    fn vanished(&self) -> bool;
}

/// A running emulator: drop it to stop the thread (and close its side of the port).
pub struct Emulator {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    port_name: String,
}

impl Emulator {
    /// The slave device path the emulated firmware answers on (e.g. `/dev/pts/4`).
    pub fn port_name(&self) -> &str {
        &self.port_name
    }

    /// Arms `fault` for the next command starting with `prefix` (case-insensitive).
    pub fn inject(&self, prefix: &str, fault: Fault) {
        self.shared
            .faults
            .lock()
            .unwrap()
            .push((prefix.to_string(), fault));
    }

    /// Every command received so far, in order (real-time bytes as `?`, `^X`).
    pub fn received(&self) -> Vec<String> {
        self.shared.received.lock().unwrap().clone()
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Opens a pty pair and runs `firmware` on its master side; returns the handle and the
/// slave port for the backend under test.
pub(crate) fn spawn(firmware: impl Firmware) -> std::io::Result<(Emulator, TTYPort)> {
    let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::from)?;
    let port_name = slave.name().unwrap_or_else(|| "pty".to_string());
    let shared = Arc::new(Shared::default());
    let thread_shared = Arc::clone(&shared);
    master
        .set_timeout(Duration::from_millis(2))
        .map_err(std::io::Error::from)?;
    let thread = std::thread::Builder::new()
        .name("stage-emulator".into())
        .spawn(move || run(master, firmware, &thread_shared))?;
    Ok((
        Emulator {
            shared,
            thread: Some(thread),
            port_name,
        },
        slave,
    ))
}

fn run(mut master: TTYPort, mut fw: impl Firmware, shared: &Shared) {
    let mut buf = [0u8; 256];
    let mut out = Vec::new();
    while !shared.stop.load(Ordering::Relaxed) {
        match master.read(&mut buf) {
            Ok(n) => {
                let now = Instant::now();
                for &b in &buf[..n] {
                    fw.input(b, now, &mut out, shared);
                    if fw.vanished() {
                        // Dropping the master closes the pty: the host sees a hang-up.
                        return;
                    }
                }
            }
            Err(e) if e.kind() == ErrorKind::TimedOut => {}
            // No slave open (the host closed it, or has not opened it yet): wait.
            Err(_) => std::thread::sleep(Duration::from_millis(2)),
        }
        fw.tick(Instant::now(), &mut out, shared);
        if fw.vanished() {
            return;
        }
        if !out.is_empty() {
            if master.write_all(&out).is_err() {
                std::thread::sleep(Duration::from_millis(2));
            }
            out.clear();
        }
    }
}

/// Position along a linear move at constant speed, as firmware timing would give it.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Motion {
    pub from: f64,
    pub to: f64,
    pub start: Instant,
    /// Units per second (> 0).
    pub speed: f64,
}

impl Motion {
    pub(crate) fn at_rest(pos: f64, now: Instant) -> Self {
        Motion {
            from: pos,
            to: pos,
            start: now,
            speed: 1.0,
        }
    }
    pub(crate) fn pos(&self, now: Instant) -> f64 {
        let travelled = self.speed * now.saturating_duration_since(self.start).as_secs_f64();
        let dist = self.to - self.from;
        if travelled >= dist.abs() {
            self.to
        } else {
            self.from + dist.signum() * travelled
        }
    }
    pub(crate) fn done(&self, now: Instant) -> bool {
        self.pos(now) == self.to
    }
}
