//! The binary log of raw samples (`samples.bin`): append-only, framed and checksummed, so a
//! file cut short by a crash (or a full disk) is still readable up to its last whole frame,
//! and a damaged frame is skipped without losing the ones after it.
//!
//! File: a 16-byte header (`b"TRMSLOG\n"`, format version u32 LE, reserved u32), then frames:
//! `b"TRMS"` | kind (u8) | payload length (u16, LE) | payload (the sample's bytes, `#[repr(C)]`,
//! native endianness) | CRC-32 of kind, length and payload (u32, LE). A file without the
//! header is not a sample log, and says so.
//!
//! The reader streams (a log of an hour-long run is gigabytes): memory stays at one buffer.

use crate::samples::{CommandV2, EstimateV2, MeasurementV2, Sample, MEASUREMENT_V1_LEN};
use crate::topic::Topic;
use std::io::{self, Read, Write};
use std::ops::ControlFlow;
use thiserror::Error;

pub const FILE_MAGIC: [u8; 8] = *b"TRMSLOG\n";
pub const FORMAT_VERSION: u32 = 2;
pub const HEADER_LEN: usize = 16;
pub const FRAME_MAGIC: [u8; 4] = *b"TRMS";
/// Magic, kind, length before the payload; CRC after it.
const FRAME_OVERHEAD: usize = 4 + 1 + 2 + 4;

/// The samples a log holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Frame {
    Measurement(MeasurementV2),
    Estimate(EstimateV2),
    Command(CommandV2),
}

impl Frame {
    pub fn topic(&self) -> Topic {
        match self {
            Frame::Measurement(_) => Topic::Measurement,
            Frame::Estimate(_) => Topic::Estimate,
            Frame::Command(_) => Topic::Command,
        }
    }
    pub fn seq(&self) -> u64 {
        match self {
            Frame::Measurement(s) => s.stamp.seq,
            Frame::Estimate(s) => s.stamp.seq,
            Frame::Command(s) => s.stamp.seq,
        }
    }
}

/// The frame kinds. A sample type's new version gets a new kind, and the reader keeps
/// reading the old one: a run recorded by an older stack stays replayable.
const KIND_MEASUREMENT_V1: u8 = 1;
const KIND_ESTIMATE_V2: u8 = 2;
const KIND_COMMAND_V2: u8 = 3;
const KIND_MEASUREMENT_V2: u8 = 4;

fn kind_of(t: Topic) -> Option<u8> {
    match t {
        Topic::Measurement => Some(KIND_MEASUREMENT_V2),
        Topic::Estimate => Some(KIND_ESTIMATE_V2),
        Topic::Command => Some(KIND_COMMAND_V2),
        Topic::Health => None,
    }
}

/// The payload length of each kind (every sample has a fixed size).
fn sample_len(kind: u8) -> Option<usize> {
    match kind {
        KIND_MEASUREMENT_V1 => Some(MEASUREMENT_V1_LEN),
        KIND_MEASUREMENT_V2 => Some(std::mem::size_of::<MeasurementV2>()),
        KIND_ESTIMATE_V2 => Some(std::mem::size_of::<EstimateV2>()),
        KIND_COMMAND_V2 => Some(std::mem::size_of::<CommandV2>()),
        _ => None,
    }
}

fn decode(kind: u8, payload: &[u8]) -> Option<Frame> {
    Some(match kind {
        KIND_MEASUREMENT_V1 => {
            // V2's prefix (its added field, the command's e2e, reads 0: "none taken").
            let mut m = MeasurementV2::default();
            bytemuck::bytes_of_mut(&mut m)
                .get_mut(..MEASUREMENT_V1_LEN)?
                .copy_from_slice(payload.get(..MEASUREMENT_V1_LEN)?);
            Frame::Measurement(m)
        }
        KIND_MEASUREMENT_V2 => Frame::Measurement(bytemuck::try_pod_read_unaligned(payload).ok()?),
        KIND_ESTIMATE_V2 => Frame::Estimate(bytemuck::try_pod_read_unaligned(payload).ok()?),
        KIND_COMMAND_V2 => Frame::Command(bytemuck::try_pod_read_unaligned(payload).ok()?),
        _ => return None,
    })
}

/// The checksum of a frame's kind, length and payload, given in one or more pieces (the
/// reader has them in one, and one call is a third of the checking's cost on small frames).
fn crc(parts: &[&[u8]]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for p in parts {
        h.update(p);
    }
    h.finalize()
}

/// The file header every sample log starts with.
pub fn write_header(w: &mut impl Write) -> io::Result<()> {
    let mut h = [0u8; HEADER_LEN];
    h[..8].copy_from_slice(&FILE_MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    w.write_all(&h)
}

/// Appends one sample as a frame. Only the loop's topics are logged.
pub fn write_sample<T: Sample>(w: &mut impl Write, s: &T) -> io::Result<()> {
    let kind = kind_of(T::TOPIC).ok_or_else(|| io::Error::other("topic is not logged"))?;
    let payload = bytemuck::bytes_of(s);
    let len = u16::try_from(payload.len())
        .map_err(|_| io::Error::other("sample too large for a frame"))?;
    let mut head = [0u8; 7];
    head[..4].copy_from_slice(&FRAME_MAGIC);
    head[4] = kind;
    head[5..7].copy_from_slice(&len.to_le_bytes());
    w.write_all(&head)?;
    w.write_all(payload)?;
    w.write_all(&crc(&[&head[4..], payload]).to_le_bytes())
}

/// What the reader found.
#[derive(Debug, Default, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ReadReport {
    pub frames: u64,
    pub measurements: u64,
    pub estimates: u64,
    pub commands: u64,
    /// Frames whose checksum, kind or size was wrong (skipped by resynchronising on the
    /// next frame magic).
    pub corrupt: u64,
    /// Bytes skipped while resynchronising.
    pub skipped_bytes: u64,
    /// Bytes at the end that do not form a whole frame (a write cut short).
    pub truncated_tail_bytes: u64,
}

#[derive(Debug, Error)]
pub enum LogError {
    #[error("not a trms sample log (no `TRMSLOG` header)")]
    NotALog,
    #[error("sample log format version {0} (this build reads version {FORMAT_VERSION})")]
    Version(u32),
    #[error(transparent)]
    Io(#[from] io::Error),
}

/// Streams through a log, calling `f` for every whole, valid frame.
pub fn read_all(r: impl Read, mut f: impl FnMut(Frame)) -> Result<ReadReport, LogError> {
    read_until(r, |fr| {
        f(fr);
        ControlFlow::Continue(())
    })
}

/// [`read_all`] that stops where `f` says so (the report then counts what was read).
pub fn read_until(
    mut r: impl Read,
    mut f: impl FnMut(Frame) -> ControlFlow<()>,
) -> Result<ReadReport, LogError> {
    let mut header = [0u8; HEADER_LEN];
    let n = read_full(&mut r, &mut header)?;
    if n < HEADER_LEN || header[..8] != FILE_MAGIC {
        return Err(LogError::NotALog);
    }
    let version = u32::from_le_bytes([header[8], header[9], header[10], header[11]]);
    if version != FORMAT_VERSION {
        return Err(LogError::Version(version));
    }
    let mut rep = ReadReport::default();
    let mut buf = Window::new(r);
    loop {
        if buf.fill(FRAME_OVERHEAD)? < FRAME_OVERHEAD {
            rep.truncated_tail_bytes = buf.len() as u64;
            return Ok(rep);
        }
        if buf.peek(0, 4) != FRAME_MAGIC {
            // Resynchronise on the next magic.
            buf.consume(1);
            rep.skipped_bytes += 1;
            continue;
        }
        let h = buf.peek(0, 7);
        let (kind, len) = (h[4], u16::from_le_bytes([h[5], h[6]]));
        if sample_len(kind) != Some(len as usize) {
            // An unknown kind or a damaged length: skip the magic, resynchronise.
            rep.corrupt += 1;
            buf.consume(4);
            rep.skipped_bytes += 4;
            continue;
        }
        let total = FRAME_OVERHEAD + len as usize;
        if buf.fill(total)? < total {
            rep.truncated_tail_bytes = buf.len() as u64;
            return Ok(rep);
        }
        let payload = buf.peek(7, len as usize);
        let t = buf.peek(7 + len as usize, 4);
        let want = u32::from_le_bytes([t[0], t[1], t[2], t[3]]);
        let frame = (crc(&[buf.peek(4, 3 + len as usize)]) == want)
            .then(|| decode(kind, payload))
            .flatten();
        match frame {
            Some(fr) => {
                rep.frames += 1;
                match fr {
                    Frame::Measurement(_) => rep.measurements += 1,
                    Frame::Estimate(_) => rep.estimates += 1,
                    Frame::Command(_) => rep.commands += 1,
                }
                let flow = f(fr);
                buf.consume(total);
                if flow.is_break() {
                    return Ok(rep);
                }
            }
            None => {
                // Skip the magic only: the length may be the damaged part.
                rep.corrupt += 1;
                buf.consume(4);
                rep.skipped_bytes += 4;
            }
        }
    }
}

fn read_full(r: &mut impl Read, out: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < out.len() {
        match r.read(&mut out[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// A sliding read buffer: at most one frame plus one read's worth of bytes in memory, zeroed
/// once (a buffer zeroed before every read cost as much as the reading).
struct Window<R> {
    r: R,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    eof: bool,
}

impl<R: Read> Window<R> {
    fn new(r: R) -> Self {
        Self {
            r,
            buf: vec![0; 1 << 17],
            start: 0,
            end: 0,
            eof: false,
        }
    }
    fn len(&self) -> usize {
        self.end - self.start
    }
    /// Makes at least `n` bytes available if the file has them; returns how many are.
    fn fill(&mut self, n: usize) -> io::Result<usize> {
        while self.len() < n && !self.eof {
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            if self.buf.len() < n {
                self.buf.resize(n, 0);
            }
            let k = read_full(&mut self.r, &mut self.buf[self.end..])?;
            self.end += k;
            self.eof = k == 0;
        }
        Ok(self.len())
    }
    fn peek(&self, at: usize, n: usize) -> &[u8] {
        &self.buf[self.start + at..self.start + at + n]
    }
    fn consume(&mut self, n: usize) {
        self.start += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::samples::Stamp;

    fn log(n: u64) -> Vec<u8> {
        let mut buf = Vec::new();
        write_header(&mut buf).unwrap();
        for k in 0..n {
            let stamp = Stamp {
                seq: k,
                ..Default::default()
            };
            write_sample(
                &mut buf,
                &MeasurementV2 {
                    stamp,
                    ..Default::default()
                },
            )
            .unwrap();
            write_sample(
                &mut buf,
                &CommandV2 {
                    stamp,
                    duty: [0.1, 0.2],
                    ..Default::default()
                },
            )
            .unwrap();
        }
        buf
    }

    /// A reader told to stop reads no further, and its report counts what it read.
    #[test]
    fn read_until_stops_where_told() {
        let buf = log(10);
        let mut seen = 0;
        let rep = read_until(buf.as_slice(), |_| {
            seen += 1;
            if seen == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
        assert_eq!((seen, rep.frames), (3, 3));
        assert_eq!(read_all(buf.as_slice(), |_| {}).unwrap().frames, 20);
    }

    /// The frame layout on disk, built by hand: magic, kind, LE length, payload, and the
    /// CRC-32 of kind, length and payload (so a change of the writer and the reader together
    /// cannot change the format unseen).
    #[test]
    fn a_frame_is_magic_kind_length_payload_and_its_crc() {
        let c = CommandV2 {
            duty: [0.25, -0.5],
            ..Default::default()
        };
        let mut buf = Vec::new();
        write_sample(&mut buf, &c).unwrap();
        let payload = bytemuck::bytes_of(&c);
        let len = (payload.len() as u16).to_le_bytes();
        let mut want = b"TRMS".to_vec();
        want.push(3);
        want.extend_from_slice(&len);
        want.extend_from_slice(payload);
        let mut checked = vec![3u8];
        checked.extend_from_slice(&len);
        checked.extend_from_slice(payload);
        want.extend_from_slice(&crc32fast::hash(&checked).to_le_bytes());
        assert_eq!(buf, want);
    }

    /// A log an older stack recorded: its `MeasurementV1` frames (kind 1, 128 bytes) read
    /// as `MeasurementV2`s whose command e2e is 0, and a V1 frame of another length is damage.
    #[test]
    fn a_measurement_v1_frame_reads_as_v2_without_the_e2e() {
        let m = MeasurementV2 {
            angle: [0.5, -0.25],
            wake_late_ns: 7,
            command_e2e_ns: 99,
            ..Default::default()
        };
        let v1 = &bytemuck::bytes_of(&m)[..MEASUREMENT_V1_LEN];
        let frame = |payload: &[u8]| {
            let mut f = b"TRMS".to_vec();
            let mut checked = vec![KIND_MEASUREMENT_V1];
            checked.extend_from_slice(&(payload.len() as u16).to_le_bytes());
            checked.extend_from_slice(payload);
            f.extend_from_slice(&checked);
            f.extend_from_slice(&crc32fast::hash(&checked).to_le_bytes());
            f
        };
        let mut buf = Vec::new();
        write_header(&mut buf).unwrap();
        buf.extend(frame(v1));
        buf.extend(frame(bytemuck::bytes_of(&m)));
        write_sample(&mut buf, &m).unwrap();
        let mut got = Vec::new();
        let rep = read_all(buf.as_slice(), |f| got.push(f)).unwrap();
        let old = MeasurementV2 {
            command_e2e_ns: 0,
            ..m
        };
        assert_eq!(got, [Frame::Measurement(old), Frame::Measurement(m)]);
        assert_eq!((rep.measurements, rep.corrupt), (2, 1), "{rep:?}");
    }

    fn commands(buf: &[u8]) -> (ReadReport, Vec<u64>) {
        let mut seqs = Vec::new();
        let rep = read_all(buf, |f| {
            if let Frame::Command(c) = f {
                assert_eq!(c.duty, [0.1, 0.2]);
                seqs.push(c.stamp.seq);
            }
        })
        .unwrap();
        (rep, seqs)
    }

    #[test]
    fn roundtrip_survives_damage_and_truncation() {
        let mut buf = log(10);
        // Flip a byte inside the third frame's payload, and cut the last frame short.
        let third = buf
            .windows(4)
            .enumerate()
            .filter(|(i, w)| *i >= HEADER_LEN && *w == FRAME_MAGIC)
            .nth(2)
            .unwrap()
            .0;
        buf[third + 20] ^= 0xff;
        buf.truncate(buf.len() - 5);
        let (rep, seqs) = commands(&buf);
        assert_eq!(rep.corrupt, 1);
        assert!(rep.truncated_tail_bytes > 0);
        assert_eq!(rep.frames, 18, "{rep:?}");
        assert_eq!(seqs, (0..9).collect::<Vec<_>>());
    }

    #[test]
    fn a_damaged_length_costs_one_frame() {
        let mut buf = log(5);
        // The length field of the first frame (header 16 + magic 4 + kind 1).
        buf[HEADER_LEN + 5] = 0xff;
        buf[HEADER_LEN + 6] = 0x7f;
        let (rep, seqs) = commands(&buf);
        assert_eq!(rep.corrupt, 1, "{rep:?}");
        assert_eq!(rep.frames, 9);
        assert_eq!(seqs, (0..5).collect::<Vec<_>>());
    }

    #[test]
    fn a_file_that_is_not_a_log_says_so() {
        for text in [&b""[..], b"t,U_h,U_v\n0,0,0\n", b"TRMSLOG"] {
            assert!(matches!(read_all(text, |_| {}), Err(LogError::NotALog)));
        }
        let mut buf = log(1);
        buf[8] = 9;
        assert!(matches!(
            read_all(&buf[..], |_| {}),
            Err(LogError::Version(9))
        ));
    }

    #[test]
    fn a_log_larger_than_the_read_buffer_streams_through() {
        let buf = log(3000);
        assert!(buf.len() > 3 << 16);
        let (rep, seqs) = commands(&buf);
        assert_eq!(rep.frames, 6000);
        assert_eq!(seqs.len(), 3000);
        assert_eq!((rep.corrupt, rep.truncated_tail_bytes), (0, 0));
    }
}
