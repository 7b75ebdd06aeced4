//! A line-oriented serial link with deadlines, shared by the PTU and GRBL backends.
//!
//! Both firmwares end their reply lines with CR LF; the link splits on LF and drops a CR
//! before it, so a controller that sends bare LF works too. Timeouts are deadlines for a
//! whole reply, not per byte, so a trickle of noise cannot stretch a wait without bound.

use std::io::{ErrorKind, Read, Write};
use std::time::{Duration, Instant};

use serialport::SerialPort;

use crate::error::hex_excerpt;
use crate::{Error, Result};

/// Lines longer than this without a terminator are noise, not a reply.
const MAX_LINE: usize = 512;

pub(crate) struct Link {
    port: Box<dyn SerialPort>,
    name: String,
    /// Bytes received but not yet returned as a line.
    pending: Vec<u8>,
}

impl Link {
    pub(crate) fn new(port: Box<dyn SerialPort>, name: String) -> Self {
        Link {
            port,
            name,
            pending: Vec::new(),
        }
    }

    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    fn io_err(&self, command: &str, e: std::io::Error) -> Error {
        Error::Io {
            port: self.name.clone(),
            command: command.to_string(),
            source: e,
        }
    }

    /// Writes `bytes` (the command `command` with its terminator).
    pub(crate) fn send(&mut self, bytes: &[u8], command: &str) -> Result<()> {
        self.port
            .write_all(bytes)
            .and_then(|()| self.port.flush())
            .map_err(|e| self.io_err(command, e))
    }

    /// Reads whatever arrives before `deadline` into `pending`; returns false on timeout.
    fn fill(&mut self, deadline: Instant, command: &str) -> Result<bool> {
        let now = Instant::now();
        if now >= deadline {
            return Ok(false);
        }
        let wait = (deadline - now).max(Duration::from_millis(1));
        self.port.set_timeout(wait).map_err(|e| Error::Io {
            port: self.name.clone(),
            command: command.to_string(),
            source: e.into(),
        })?;
        let mut buf = [0u8; 256];
        match self.port.read(&mut buf) {
            Ok(0) => Err(Error::Disconnected {
                port: self.name.clone(),
                command: command.to_string(),
            }),
            Ok(n) => {
                self.pending.extend_from_slice(&buf[..n]);
                Ok(true)
            }
            Err(e) if e.kind() == ErrorKind::TimedOut => Ok(false),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(true),
            Err(e) => Err(self.io_err(command, e)),
        }
    }

    /// Takes one complete line (without CR LF) out of `pending`, if there is one.
    fn take_line(&mut self, command: &str) -> Result<Option<Vec<u8>>> {
        if let Some(i) = self.pending.iter().position(|&b| b == b'\n') {
            let mut line: Vec<u8> = self.pending.drain(..=i).collect();
            line.pop();
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            return Ok(Some(line));
        }
        if self.pending.len() > MAX_LINE {
            let bytes = std::mem::take(&mut self.pending);
            return Err(self.garbage(command, &bytes));
        }
        Ok(None)
    }

    /// A `Garbage` error for `bytes` received in reply to `command`.
    pub(crate) fn garbage(&self, command: &str, bytes: &[u8]) -> Error {
        Error::Garbage {
            port: self.name.clone(),
            command: command.to_string(),
            excerpt: hex_excerpt(bytes),
        }
    }

    /// The next line, waiting until `deadline`; a `Timeout` naming `command` (and the
    /// `timeout` it was given) otherwise. Lines with bytes outside printable ASCII are
    /// `Garbage`: neither firmware sends them, so they mean a wrong baud rate or device.
    pub(crate) fn read_line(
        &mut self,
        deadline: Instant,
        command: &str,
        timeout: Duration,
    ) -> Result<Vec<u8>> {
        loop {
            if let Some(line) = self.take_line(command)? {
                if line
                    .iter()
                    .any(|&b| !(b == b'\t' || (0x20..0x7f).contains(&b)))
                {
                    // Keep the terminator in the excerpt: it is part of what arrived.
                    let mut shown = line.clone();
                    shown.extend_from_slice(b"\r\n");
                    return Err(self.garbage(command, &shown));
                }
                return Ok(line);
            }
            if !self.fill(deadline, command)? {
                return Err(Error::Timeout {
                    port: self.name.clone(),
                    command: command.to_string(),
                    timeout,
                });
            }
        }
    }

    /// Complete lines that have already arrived (stale replies, asynchronous reports),
    /// without waiting. Undecodable lines are returned as they are.
    pub(crate) fn drain_lines(&mut self, command: &str) -> Result<Vec<Vec<u8>>> {
        let available = self.port.bytes_to_read().map_err(|e| Error::Io {
            port: self.name.clone(),
            command: command.to_string(),
            source: e.into(),
        })?;
        if available > 0 {
            let mut buf = vec![0u8; available as usize];
            let n = self
                .port
                .read(&mut buf)
                .map_err(|e| self.io_err(command, e))?;
            self.pending.extend_from_slice(&buf[..n]);
        }
        let mut lines = Vec::new();
        while let Some(i) = self.pending.iter().position(|&b| b == b'\n') {
            let mut line: Vec<u8> = self.pending.drain(..=i).collect();
            line.pop();
            if line.last() == Some(&b'\r') {
                line.pop();
            }
            lines.push(line);
        }
        Ok(lines)
    }

    /// Forgets everything received so far, including a partial line.
    pub(crate) fn discard_pending(&mut self) {
        self.pending.clear();
    }
}
