//! The layout of one benchmark message: the stack's own `#[repr(C)]` sample first, then
//! padding up to the requested payload size, refilled on every message with the low byte of
//! the tick's seq (so no transport can get away with sending a cached buffer, and the receiver
//! can check that the last byte arrived). A message is never smaller than its sample.

use bytemuck::Pod;
use std::mem::MaybeUninit;
use trms_ipc::stage::Stamped;

/// Bytes of a message carrying `T` for a requested payload size.
pub fn message_len<T: Pod>(payload_bytes: usize) -> usize {
    payload_bytes.max(std::mem::size_of::<T>())
}

/// The fill byte of tick `seq`.
#[inline]
pub fn fill_byte(seq: u64) -> u8 {
    (seq as u8) ^ 0xA5
}

/// Writes a sample's bytes `h` and the padding (`fill`) into `dst` (a socket buffer).
#[inline]
pub fn write(dst: &mut [u8], h: &[u8], fill: u8) {
    dst[..h.len()].copy_from_slice(h);
    dst[h.len()..].fill(fill);
}

/// Writes a sample's bytes `h` and the padding into a loaned, uninitialised shared-memory
/// slot.
#[inline]
pub fn write_uninit(dst: &mut [MaybeUninit<u8>], h: &[u8], fill: u8) {
    for (d, s) in dst.iter_mut().zip(h) {
        d.write(*s);
    }
    for d in &mut dst[h.len()..] {
        d.write(fill);
    }
}

/// Reads the sample at the start of a message and checks that the message is whole: long
/// enough and ending in the fill byte of the sample's own seq. `None` when it is not.
#[inline]
pub fn read<T: Pod + Stamped>(msg: &[u8], expected_len: usize) -> Option<T> {
    let n = std::mem::size_of::<T>();
    if msg.len() != expected_len || msg.len() < n {
        return None;
    }
    let s: T = bytemuck::pod_read_unaligned(&msg[..n]);
    if msg.len() > n && msg[msg.len() - 1] != fill_byte(s.stamp().seq) {
        return None;
    }
    Some(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_ipc::samples::{MeasurementV1, Stamp};

    fn sample(seq: u64) -> MeasurementV1 {
        MeasurementV1 {
            stamp: Stamp {
                seq,
                scheduled_ns: 7,
                published_ns: 9,
            },
            angle: [0.25, -0.5],
            ..Default::default()
        }
    }

    #[test]
    fn a_message_round_trips_and_is_never_smaller_than_its_sample() {
        assert_eq!(message_len::<MeasurementV1>(8), 128);
        let len = message_len::<MeasurementV1>(4096);
        let mut buf = vec![0u8; len];
        let s300 = sample(300);
        let h = bytemuck::bytes_of(&s300);
        write(&mut buf, h, fill_byte(300));
        let back: MeasurementV1 = read(&buf, len).unwrap();
        assert_eq!(back, sample(300));
        let mut un = vec![MaybeUninit::<u8>::uninit(); len];
        write_uninit(&mut un, h, fill_byte(300));
        // SAFETY: write_uninit initialised every byte.
        let un: Vec<u8> = un.iter().map(|b| unsafe { b.assume_init() }).collect();
        assert_eq!(un, buf);
    }

    #[test]
    fn truncated_or_stale_padding_is_detected() {
        let len = 1000;
        let mut buf = vec![0u8; len];
        write(&mut buf, bytemuck::bytes_of(&sample(5)), fill_byte(5));
        assert!(read::<MeasurementV1>(&buf[..999], len).is_none());
        buf[len - 1] = fill_byte(4);
        assert!(read::<MeasurementV1>(&buf, len).is_none());
    }
}
