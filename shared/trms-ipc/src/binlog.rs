//! The compact binary log of raw samples: append-only, framed and checksummed, so a file cut
//! short by a crash (or a full disk) is still readable up to its last whole frame, and a
//! damaged frame is skipped without losing the ones after it.
//!
//! Frame: `b"TRMS"` | kind (u8) | payload length (u16, LE) | payload (the sample's bytes,
//! `#[repr(C)]`, native endianness) | CRC-32 of kind, length and payload (u32, LE).

use std::io::{self, Read, Write};

pub const MAGIC: [u8; 4] = *b"TRMS";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Measurement = 1,
    Estimate = 2,
    Command = 3,
}

impl Kind {
    pub fn from_u8(x: u8) -> Option<Kind> {
        match x {
            1 => Some(Kind::Measurement),
            2 => Some(Kind::Estimate),
            3 => Some(Kind::Command),
            _ => None,
        }
    }
}

/// The bytes of a plain `#[repr(C)]` sample.
pub fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is Copy plain data (the IPC samples: integers and floats, no padding-sensitive
    // invariants); viewing it as bytes for writing is sound.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// Reads a sample back from its bytes; `None` when the size does not match.
pub fn from_bytes<T: Copy + Default>(b: &[u8]) -> Option<T> {
    if b.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length matches and every bit pattern is a valid value of the sample types
    // (integers and floats only); read_unaligned copes with the buffer's alignment.
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

fn crc(kind: u8, len: u16, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&[kind]);
    h.update(&len.to_le_bytes());
    h.update(payload);
    h.finalize()
}

pub fn write_frame(w: &mut impl Write, kind: Kind, payload: &[u8]) -> io::Result<()> {
    let len = u16::try_from(payload.len())
        .map_err(|_| io::Error::other("sample too large for a frame"))?;
    w.write_all(&MAGIC)?;
    w.write_all(&[kind as u8])?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(payload)?;
    w.write_all(&crc(kind as u8, len, payload).to_le_bytes())
}

/// What the reader found.
#[derive(Debug, Default, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ReadReport {
    pub frames: u64,
    pub measurements: u64,
    pub estimates: u64,
    pub commands: u64,
    /// Frames whose checksum or kind was wrong (skipped by resynchronising on the magic).
    pub corrupt: u64,
    /// Bytes at the end that do not form a whole frame (a write cut short).
    pub truncated_tail_bytes: u64,
}

/// Reads every whole, valid frame, calling `f(kind, payload)`.
pub fn read_all(mut r: impl Read, mut f: impl FnMut(Kind, &[u8])) -> io::Result<ReadReport> {
    let mut buf = Vec::new();
    r.read_to_end(&mut buf)?;
    let mut rep = ReadReport::default();
    let mut i = 0usize;
    while i < buf.len() {
        if buf.len() - i < 11 {
            rep.truncated_tail_bytes = (buf.len() - i) as u64;
            break;
        }
        if buf[i..i + 4] != MAGIC {
            // Resynchronise on the next magic.
            match buf[i + 1..].windows(4).position(|w| w == MAGIC) {
                Some(p) => {
                    i += 1 + p;
                    continue;
                }
                None => {
                    rep.truncated_tail_bytes = (buf.len() - i) as u64;
                    break;
                }
            }
        }
        let kind = buf[i + 4];
        let len = u16::from_le_bytes([buf[i + 5], buf[i + 6]]) as usize;
        let end = i + 7 + len + 4;
        if end > buf.len() {
            rep.truncated_tail_bytes = (buf.len() - i) as u64;
            break;
        }
        let payload = &buf[i + 7..i + 7 + len];
        let want = u32::from_le_bytes([buf[end - 4], buf[end - 3], buf[end - 2], buf[end - 1]]);
        match Kind::from_u8(kind) {
            Some(k) if crc(kind, len as u16, payload) == want => {
                rep.frames += 1;
                match k {
                    Kind::Measurement => rep.measurements += 1,
                    Kind::Estimate => rep.estimates += 1,
                    Kind::Command => rep.commands += 1,
                }
                f(k, payload);
                i = end;
            }
            _ => {
                rep.corrupt += 1;
                i += 4;
            }
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::samples::{CommandV1, MeasurementV1, Stamp};

    #[test]
    fn roundtrip_survives_damage_and_truncation() {
        let mut buf = Vec::new();
        for k in 0..10u64 {
            let m = MeasurementV1 {
                stamp: Stamp {
                    seq: k,
                    ..Default::default()
                },
                ..Default::default()
            };
            write_frame(&mut buf, Kind::Measurement, bytes_of(&m)).unwrap();
            let c = CommandV1 {
                stamp: Stamp {
                    seq: k,
                    ..Default::default()
                },
                duty: [0.1, 0.2],
                ..Default::default()
            };
            write_frame(&mut buf, Kind::Command, bytes_of(&c)).unwrap();
        }
        // Flip a byte inside the third frame's payload, and cut the last frame short.
        let third = buf
            .windows(4)
            .enumerate()
            .filter(|(_, w)| *w == MAGIC)
            .nth(2)
            .unwrap()
            .0;
        buf[third + 20] ^= 0xff;
        buf.truncate(buf.len() - 5);
        let mut seqs = Vec::new();
        let rep = read_all(&buf[..], |k, p| {
            if k == Kind::Command {
                let c: CommandV1 = from_bytes(p).unwrap();
                assert_eq!(c.duty, [0.1, 0.2]);
                seqs.push(c.stamp.seq);
            }
        })
        .unwrap();
        assert_eq!(rep.corrupt, 1);
        assert!(rep.truncated_tail_bytes > 0);
        assert_eq!(rep.frames, 18, "{rep:?}");
        assert_eq!(seqs, (0..9).collect::<Vec<_>>());
    }
}
