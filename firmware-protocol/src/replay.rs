//! The device's memory of recent replies, so a resent line is answered without acting twice.
//!
//! Device side only. For each verified request with a seq the firmware calls [`ReplayCache::lookup`]
//! first: `Repeat` -> send the stored bytes and do nothing else; `Reused` -> answer
//! `ERR 12 SEQ_REUSED` (not stored); `New` -> act, encode the reply, send it and
//! [`ReplayCache::store`] it. `HELLO` skips the lookup, is always executed, and calls
//! [`ReplayCache::clear`] before storing its own reply (a new host session starts clean).

use crate::crc::crc16;
use crate::message::{MAX_DEVICE_LINE, REPLAY_DEPTH};

/// What the cache knows about a (seq, line) pair.
#[derive(Debug, PartialEq, Eq)]
pub enum Lookup<'a> {
    /// Seq not remembered: execute the command.
    New,
    /// Same seq, same line: resend these reply bytes (LF included) byte for byte, do not act.
    Repeat(&'a [u8]),
    /// Same seq, different line: answer `ERR 12 SEQ_REUSED`.
    Reused,
    /// A seq not remembered but not newer than the newest one acted on (hosts count up): a
    /// mangled line, e.g. `4235 TRIG` that lost its first bytes and reads `5 TRIG` with a
    /// valid checksum. Answer `ERR 12 SEQ_REUSED`, do not act.
    Stale,
}

/// Whether `a` comes after `b` in the seq order `1..=65535` (wrapping to 1), within half the
/// space.
pub fn seq_after(a: u16, b: u16) -> bool {
    let d = (i32::from(a) - i32::from(b)).rem_euclid(65535);
    (1..32768).contains(&d)
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    /// Whether the slot holds an entry.
    used: bool,
    /// The request's seq.
    seq: u16,
    /// CRC-16 of the whole request line (checksum included), to tell a resend from a reuse.
    line_crc: u16,
    /// Length of the request line, a second cheap discriminator.
    line_len: u8,
    /// Bytes of `reply` in use.
    reply_len: u8,
    /// The encoded reply, LF included.
    reply: [u8; MAX_DEVICE_LINE + 1],
}

const EMPTY: Slot = Slot {
    used: false,
    seq: 0,
    line_crc: 0,
    line_len: 0,
    reply_len: 0,
    reply: [0; MAX_DEVICE_LINE + 1],
};

/// The last [`REPLAY_DEPTH`] (seq, line checksum, reply) triples, oldest replaced first.
#[derive(Debug, Clone)]
pub struct ReplayCache {
    slots: [Slot; REPLAY_DEPTH],
    /// Slot to overwrite next.
    next: usize,
    /// The newest seq acted on since the last clear (0: none).
    newest: u16,
}

impl Default for ReplayCache {
    fn default() -> Self {
        Self::new()
    }
}

fn fingerprint(line: &[u8]) -> (u16, u8) {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    (crc16(line), u8::try_from(line.len()).unwrap_or(u8::MAX))
}

impl ReplayCache {
    /// An empty cache.
    pub const fn new() -> Self {
        ReplayCache {
            slots: [EMPTY; REPLAY_DEPTH],
            next: 0,
            newest: 0,
        }
    }

    /// Forgets everything (on `HELLO` and power-on).
    pub fn clear(&mut self) {
        *self = Self::new();
    }

    /// Looks up `seq` with the request `line` it arrived in (without LF).
    pub fn lookup(&self, seq: u16, line: &[u8]) -> Lookup<'_> {
        let fp = fingerprint(line);
        match self.slots.iter().find(|s| s.used && s.seq == seq) {
            None if self.newest != 0 && !seq_after(seq, self.newest) => Lookup::Stale,
            None => Lookup::New,
            Some(s) if (s.line_crc, s.line_len) == fp => {
                Lookup::Repeat(&s.reply[..usize::from(s.reply_len)])
            }
            Some(_) => Lookup::Reused,
        }
    }

    /// Remembers the reply sent for (`seq`, `line`); replaces an entry with the same seq, else
    /// the oldest. Returns false (and stores nothing) if `reply` is longer than a device line.
    pub fn store(&mut self, seq: u16, line: &[u8], reply: &[u8]) -> bool {
        let Ok(reply_len) = u8::try_from(reply.len()) else {
            return false;
        };
        if reply.len() > MAX_DEVICE_LINE + 1 {
            return false;
        }
        let (line_crc, line_len) = fingerprint(line);
        let idx = match self.slots.iter().position(|s| s.used && s.seq == seq) {
            Some(i) => i,
            None => {
                let i = self.next;
                self.next = (self.next + 1) % REPLAY_DEPTH;
                i
            }
        };
        if self.newest == 0 || seq_after(seq, self.newest) {
            self.newest = seq;
        }
        let slot = &mut self.slots[idx];
        slot.used = true;
        slot.seq = seq;
        slot.line_crc = line_crc;
        slot.line_len = line_len;
        slot.reply_len = reply_len;
        slot.reply[..reply.len()].copy_from_slice(reply);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeat_reuse_and_eviction() {
        let mut c = ReplayCache::new();
        assert_eq!(c.lookup(5, b"5 HOME *AA"), Lookup::New);
        assert!(c.store(5, b"5 HOME *AA", b"5 OK HOME *BB\n"));
        assert_eq!(
            c.lookup(5, b"5 HOME *AA\r"),
            Lookup::Repeat(b"5 OK HOME *BB\n")
        );
        assert_eq!(c.lookup(5, b"5 STAT *CC"), Lookup::Reused);
        // Eight more seqs push seq 5 out; it is then older than the newest, so still refused.
        for seq in 6..14u16 {
            assert!(c.store(seq, b"x", b"y\n"));
        }
        assert_eq!(c.lookup(5, b"5 HOME *AA"), Lookup::Stale);
        assert_eq!(c.lookup(14, b"14 HOME *AA"), Lookup::New);
        assert_eq!(c.lookup(6, b"x"), Lookup::Repeat(b"y\n"));
        c.clear();
        assert_eq!(c.lookup(6, b"x"), Lookup::New);
        assert!(!c.store(1, b"x", &[b'a'; MAX_DEVICE_LINE + 2]));
    }
}
