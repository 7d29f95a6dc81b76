//! Unix domain and UDP datagram sockets, made as fast as they honestly go: one connected
//! socket per receiver (no address lookup per send), the message built once in a
//! pre-allocated send buffer and handed to the kernel once per receiver (the one copy a socket
//! needs), non-blocking sends (a full receiver queue drops that delivery, it never stalls the
//! loop), receives into a pre-allocated buffer. UDP carries at most 65,507 bytes per datagram,
//! so larger messages go as several datagrams, each with an 8-byte chunk header gathered by
//! `sendmsg` (no extra copy); Unix datagrams carry a whole message.

use super::{Hop, Publish, Receiver, SendStats, Subscribe, TransportError};
use crate::spec::{LoopSpec, TransportKind};
use nix::sys::socket::{recvmsg, sendmsg, setsockopt, sockopt, MsgFlags};
use std::io::{IoSlice, IoSliceMut};
use std::net::UdpSocket;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::time::Duration;

/// Payload bytes per UDP datagram (under the 65,507-byte limit with the chunk header).
const UDP_CHUNK: usize = 65_000;
/// How long a stage waits at start-up for the receivers it sends to.
const RENDEZVOUS: Duration = Duration::from_secs(10);

enum Sock {
    Unix(UnixDatagram),
    Udp(UdpSocket),
}

impl Sock {
    fn fd(&self) -> BorrowedFd<'_> {
        match self {
            Sock::Unix(s) => s.as_fd(),
            Sock::Udp(s) => s.as_fd(),
        }
    }
    fn set_read_timeout(&self, t: Option<Duration>) -> std::io::Result<()> {
        match self {
            Sock::Unix(s) => s.set_read_timeout(t),
            Sock::Udp(s) => s.set_read_timeout(t),
        }
    }
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> TransportError {
    let what = what.into();
    move |source| TransportError::Io { what, source }
}

fn endpoint(spec: &LoopSpec, hop: Hop, idx: usize, ext: &str) -> PathBuf {
    spec.rendezvous.join(format!("{}.{idx}.{ext}", hop.name()))
}

/// Chunks of a message: (count, bytes of chunk i).
fn chunking(kind: TransportKind, len: usize) -> usize {
    match kind {
        TransportKind::Udp => len.div_ceil(UDP_CHUNK),
        _ => 1,
    }
}

struct SockPub {
    peers: Vec<Sock>,
    buf: Vec<u8>,
    chunks: usize,
    msg_id: u32,
    stats: SendStats,
}

impl Publish for SockPub {
    #[inline]
    fn publish(&mut self, sample: &[u8], fill: u8) {
        crate::wire::write(&mut self.buf, sample, fill);
        self.msg_id = self.msg_id.wrapping_add(1);
        let len = self.buf.len();
        for p in &self.peers {
            let fd = p.fd().as_raw_fd();
            let mut ok = true;
            if self.chunks == 1 {
                ok = nix::sys::socket::send(fd, &self.buf, MsgFlags::MSG_DONTWAIT).is_ok();
            } else {
                for i in 0..self.chunks {
                    let a = i * UDP_CHUNK;
                    let b = (a + UDP_CHUNK).min(len);
                    let hdr = chunk_header(self.msg_id, i as u16, self.chunks as u16);
                    let iov = [IoSlice::new(&hdr), IoSlice::new(&self.buf[a..b])];
                    if sendmsg::<()>(fd, &iov, &[], MsgFlags::MSG_DONTWAIT, None).is_err() {
                        ok = false;
                        break;
                    }
                }
            }
            if ok {
                self.stats.sent += 1;
            } else {
                self.stats.dropped += 1;
            }
        }
    }
    fn stats(&self) -> SendStats {
        self.stats
    }
}

fn chunk_header(id: u32, index: u16, count: u16) -> [u8; 8] {
    let mut h = [0u8; 8];
    h[..4].copy_from_slice(&id.to_le_bytes());
    h[4..6].copy_from_slice(&index.to_le_bytes());
    h[6..].copy_from_slice(&count.to_le_bytes());
    h
}

fn parse_header(h: &[u8; 8]) -> (u32, u16, u16) {
    (
        u32::from_le_bytes([h[0], h[1], h[2], h[3]]),
        u16::from_le_bytes([h[4], h[5]]),
        u16::from_le_bytes([h[6], h[7]]),
    )
}

fn wait_for(p: &std::path::Path) -> Result<(), TransportError> {
    super::wait_for_file(p, RENDEZVOUS)
}

pub fn publisher(
    spec: &LoopSpec,
    hop: Hop,
    len: usize,
) -> Result<Box<dyn Publish>, TransportError> {
    let mut peers = Vec::new();
    for idx in 0..=spec.extra_subscribers {
        let s = match spec.transport {
            TransportKind::Uds => {
                let path = endpoint(spec, hop, idx, "sock");
                wait_for(&path)?;
                let s = UnixDatagram::unbound().map_err(io("unix socket"))?;
                s.connect(&path)
                    .map_err(io(format!("connect {}", path.display())))?;
                Sock::Unix(s)
            }
            _ => {
                let path = endpoint(spec, hop, idx, "port");
                wait_for(&path)?;
                let port: u16 = std::fs::read_to_string(&path)
                    .map_err(io(format!("read {}", path.display())))?
                    .trim()
                    .parse()
                    .map_err(|_| {
                        TransportError::Setup(format!("bad port in {}", path.display()))
                    })?;
                let s = UdpSocket::bind("127.0.0.1:0").map_err(io("bind udp"))?;
                s.connect(("127.0.0.1", port))
                    .map_err(io(format!("connect udp {port}")))?;
                Sock::Udp(s)
            }
        };
        // Room for a few whole messages in flight (the kernel caps this at wmem_max).
        let _ = setsockopt(&s.fd(), sockopt::SndBuf, &(4 * len + 65_536).max(262_144));
        peers.push(s);
    }
    Ok(Box::new(SockPub {
        peers,
        buf: vec![0u8; len],
        chunks: chunking(spec.transport, len),
        msg_id: 0,
        stats: SendStats::default(),
    }))
}

struct SockSub {
    s: Sock,
    buf: Vec<u8>,
    chunks: usize,
    timeout: Option<Duration>,
    /// The socket file to remove when done (Unix).
    path: Option<PathBuf>,
}

impl Drop for SockSub {
    fn drop(&mut self) {
        if let Some(p) = &self.path {
            let _ = std::fs::remove_file(p);
        }
    }
}

impl SockSub {
    /// One receive call. Ok(None): nothing there (non-blocking) or timed out.
    fn recv_once(&mut self, flags: MsgFlags) -> Result<Option<usize>, TransportError> {
        let fd = self.s.fd().as_raw_fd();
        if self.chunks == 1 {
            return match nix::sys::socket::recv(fd, &mut self.buf, flags | MsgFlags::MSG_TRUNC) {
                Ok(n) => Ok(Some(n)),
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => Ok(None),
                Err(e) => Err(TransportError::Io {
                    what: "recv".into(),
                    source: e.into(),
                }),
            };
        }
        // Chunked (UDP): chunk 0 with `flags`, the rest (already queued on loopback, or
        // moments away) waited for with a short bound. A chunk out of place ends the message
        // as incomplete (the reader refuses it, the seq gap counts it); the queue resyncs
        // on the next chunk 0.
        let len = self.buf.len();
        let mut id0 = None;
        let mut got = 0usize;
        let mut i = 0usize;
        while i < self.chunks {
            let a = i * UDP_CHUNK;
            let b = (a + UDP_CHUNK).min(len);
            let mut hdr = [0u8; 8];
            let f = if i == 0 { flags } else { MsgFlags::empty() };
            if i == 1 {
                let _ = self.s.set_read_timeout(Some(Duration::from_millis(5)));
            }
            let r = {
                let mut iov = [
                    IoSliceMut::new(&mut hdr),
                    IoSliceMut::new(&mut self.buf[a..b]),
                ];
                recvmsg::<()>(fd, &mut iov, None, f).map(|m| m.bytes)
            };
            let n = match r {
                Ok(n) => n,
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) if i == 0 => {
                    return Ok(None)
                }
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => break,
                Err(e) => {
                    return Err(TransportError::Io {
                        what: "recvmsg".into(),
                        source: e.into(),
                    })
                }
            };
            let (id, idx, count) = parse_header(&hdr);
            if count as usize != self.chunks || idx as usize != i || id0.is_some_and(|x| x != id) {
                break;
            }
            id0 = Some(id);
            got += n.saturating_sub(8);
            i += 1;
        }
        if self.chunks > 1 {
            let _ = self.s.set_read_timeout(self.timeout);
        }
        // A short message fails the length check of the reader.
        Ok(Some(if i == self.chunks {
            got
        } else {
            got.min(len - 1)
        }))
    }
}

impl Subscribe for SockSub {
    #[inline]
    fn try_receive(&mut self, f: &mut dyn FnMut(&[u8])) -> Result<bool, TransportError> {
        match self.recv_once(MsgFlags::MSG_DONTWAIT)? {
            Some(n) => {
                f(&self.buf[..n.min(self.buf.len())]);
                Ok(true)
            }
            None => Ok(false),
        }
    }
    fn receive_blocking(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&[u8]),
    ) -> Result<bool, TransportError> {
        // One blocking receive (the timeout is a socket option, set only when it changes).
        let t = Some(timeout.max(Duration::from_micros(1)));
        if t != self.timeout {
            self.s.set_read_timeout(t).map_err(io("SO_RCVTIMEO"))?;
            self.timeout = t;
        }
        match self.recv_once(MsgFlags::empty())? {
            Some(n) => {
                f(&self.buf[..n.min(self.buf.len())]);
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

pub fn subscriber(
    spec: &LoopSpec,
    hop: Hop,
    who: Receiver,
    len: usize,
) -> Result<Box<dyn Subscribe>, TransportError> {
    let idx = who.index();
    let (s, path) = match spec.transport {
        TransportKind::Uds => {
            let path = endpoint(spec, hop, idx, "sock");
            let _ = std::fs::remove_file(&path);
            let s = UnixDatagram::bind(&path).map_err(io(format!("bind {}", path.display())))?;
            (Sock::Unix(s), Some(path))
        }
        _ => {
            let s = UdpSocket::bind("127.0.0.1:0").map_err(io("bind udp"))?;
            let port = s.local_addr().map_err(io("udp address"))?.port();
            let path = endpoint(spec, hop, idx, "port");
            let tmp = path.with_extension("tmp");
            std::fs::write(&tmp, format!("{port}\n"))
                .and_then(|_| std::fs::rename(&tmp, &path))
                .map_err(io(format!("write {}", path.display())))?;
            (Sock::Udp(s), None)
        }
    };
    // Room for a burst of messages (a passive subscriber drains once a millisecond); the
    // kernel caps this at rmem_max, and the report counts what was dropped.
    let _ = setsockopt(&s.fd(), sockopt::RcvBuf, &(16 * len + 65_536).max(1 << 20));
    let chunks = chunking(spec.transport, len);
    let extra = if chunks > 1 { 0 } else { 1 };
    Ok(Box::new(SockSub {
        s,
        // One byte more than a message, so that an oversized datagram shows as too long.
        buf: vec![0u8; len + extra],
        chunks,
        timeout: None,
        path,
    }))
}
