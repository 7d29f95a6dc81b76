//! Unix domain and UDP datagram sockets, made as fast as they honestly go: one connected
//! socket per receiver (no address lookup per send), the message built once in a
//! pre-allocated send buffer and handed to the kernel once per receiver (the one copy a socket
//! needs), non-blocking sends (a full receiver queue drops that delivery, it never stalls the
//! loop), receives into a pre-allocated buffer. A message larger than one datagram may carry
//! (UDP: 65,507 bytes) goes as several, each with an 8-byte chunk header gathered by
//! `sendmsg` (no extra copy).
//!
//! The receivers of each topic are known from the configuration: each binds
//! `<socket_dir>/<topic>.<receiver>.sock` (UDS) or writes its port into `....port` (UDP).
//! A publisher connects to each lazily and again after a failed send (a receiver that
//! restarted rebinds its address), at most every [`RECONNECT`].

use super::TransportError;
use super::{fill_byte, io_err, padding, receivers, Endpoint, Msg, Publish, Subscribe};
use crate::clock::now_ns;
use nix::sys::socket::{recvmsg, sendmsg, setsockopt, sockopt, MsgFlags};
use std::io::{IoSlice, IoSliceMut};
use std::net::UdpSocket;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd};
use std::os::unix::fs::DirBuilderExt;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::Duration;
use trms_contract::samples::Sample;
use trms_contract::stack::{StackConfig, Transport};
use trms_contract::summary::SendStats;
use trms_contract::topic::Topic;

/// Payload bytes per datagram: UDP's limit is 65,507 with the chunk header; a Unix datagram
/// is bounded by the send buffer (these stay under the default 208 KiB).
const UDP_CHUNK: usize = 65_000;
const UDS_CHUNK: usize = 131_072;
/// The first gap between the copies of a message no receiver may miss, over UDP (the gaps
/// double from there).
const UDP_FIRST_GAP: Duration = Duration::from_millis(10);
/// How often a publisher retries a receiver it cannot reach.
pub const RECONNECT: Duration = Duration::from_millis(10);

fn chunk_size(kind: Transport) -> usize {
    match kind {
        Transport::Udp => UDP_CHUNK,
        _ => UDS_CHUNK,
    }
}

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

/// A stack's meeting place.
pub struct Dir {
    path: PathBuf,
    kind: Transport,
}

fn address(dir: &Path, topic: Topic, who: &Endpoint, kind: Transport) -> PathBuf {
    let ext = if kind == Transport::Udp {
        "port"
    } else {
        "sock"
    };
    dir.join(format!("{}.{}.{ext}", topic.name(), who.name()))
}

/// The file a publisher of `topic` leaves when it ends the run: the end-of-run mark outside
/// the datagrams, which UDP may drop (see [`Subscribe::ended_out_of_band`]).
fn ended_mark(dir: &Path, topic: Topic) -> PathBuf {
    dir.join(format!("{}.ended", topic.name()))
}

impl Dir {
    pub fn new(cfg: &StackConfig) -> Result<Self, TransportError> {
        let path = cfg.stack.socket_dir();
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&path)
            .map_err(io_err(format!("create {}", path.display())))?;
        Ok(Self {
            path,
            kind: cfg.stack.transport,
        })
    }

    pub fn publisher<T: Sample>(
        &self,
        cfg: &StackConfig,
    ) -> Result<Box<dyn Publish<T>>, TransportError> {
        let len = super::message_len::<T>(cfg);
        let peers = receivers(cfg, T::TOPIC)
            .iter()
            .map(|r| Peer {
                addr: address(&self.path, T::TOPIC, r, self.kind),
                sock: None,
                retry_at_ns: 0,
            })
            .collect();
        // A mark an earlier run (or process) left must not end this one.
        let ended = ended_mark(&self.path, T::TOPIC);
        let _ = std::fs::remove_file(&ended);
        Ok(Box::new(SockPub {
            kind: self.kind,
            ended,
            peers,
            buf: vec![0u8; len],
            chunks: len.div_ceil(chunk_size(self.kind)),
            msg_id: 0,
            stats: SendStats::default(),
        }))
    }

    pub fn subscriber<T: Sample>(
        &self,
        cfg: &StackConfig,
        me: &Endpoint,
    ) -> Result<Box<dyn Subscribe<T>>, TransportError> {
        if !receivers(cfg, T::TOPIC).contains(me) {
            return Err(TransportError::Setup(format!(
                "{} is not a receiver of {} in this stack's configuration",
                me.name(),
                T::TOPIC.name()
            )));
        }
        let len = super::message_len::<T>(cfg);
        let path = address(&self.path, T::TOPIC, me, self.kind);
        let s = match self.kind {
            Transport::Udp => {
                let s = UdpSocket::bind("127.0.0.1:0").map_err(io_err("bind udp"))?;
                let port = s.local_addr().map_err(io_err("udp address"))?.port();
                let tmp = path.with_extension("tmp");
                std::fs::write(&tmp, format!("{port}\n"))
                    .and_then(|_| std::fs::rename(&tmp, &path))
                    .map_err(io_err(format!("write {}", path.display())))?;
                Sock::Udp(s)
            }
            _ => {
                let _ = std::fs::remove_file(&path);
                let s = UnixDatagram::bind(&path)
                    .map_err(io_err(format!("bind {}", path.display())))?;
                Sock::Unix(s)
            }
        };
        // Room for a burst of messages (a polling subscriber drains every few ms); the kernel
        // caps this at rmem_max, and the senders count what was dropped.
        let _ = setsockopt(&s.fd(), sockopt::RcvBuf, &(16 * len + 65_536).max(1 << 20));
        let chunks = len.div_ceil(chunk_size(self.kind));
        Ok(Box::new(SockSub {
            s,
            // One byte more than a message, so that an oversized datagram shows as too long;
            // chunked, a whole chunk's room at every place, so that any chunk lands whole.
            buf: vec![
                0u8;
                if chunks == 1 {
                    len + 1
                } else {
                    chunks * chunk_size(self.kind)
                }
            ],
            len,
            chunks,
            chunk: chunk_size(self.kind),
            pad: padding(cfg.stack.payload_bytes, std::mem::size_of::<T>()),
            timeout: None,
            carried: None,
            ended: ended_mark(&self.path, T::TOPIC),
            path,
            _t: std::marker::PhantomData,
        }))
    }

    pub fn mark_ready(&self, me: &Endpoint) -> Result<(), TransportError> {
        let p = self.path.join(format!("ready.{}", me.name()));
        let tmp = self.path.join(format!(".ready.{}.tmp", me.name()));
        std::fs::write(&tmp, b"1")
            .and_then(|_| std::fs::rename(&tmp, &p))
            .map_err(io_err(format!("write {}", p.display())))
    }

    /// Whether `e` marked its ports ready.
    pub fn is_ready(&self, e: &Endpoint) -> bool {
        self.path.join(format!("ready.{}", e.name())).exists()
    }
}

/// Removes a socket directory and everything in it; returns how many entries it held.
pub fn remove_dir(dir: &Path) -> usize {
    let n = std::fs::read_dir(dir).map_or(0, |rd| rd.count());
    let _ = std::fs::remove_dir_all(dir);
    n
}

struct Peer {
    addr: PathBuf,
    sock: Option<Sock>,
    retry_at_ns: u64,
}

impl Peer {
    fn connect(&mut self, kind: Transport, len: usize) -> Option<&Sock> {
        if self.sock.is_none() {
            let now = now_ns();
            if now < self.retry_at_ns {
                return None;
            }
            self.retry_at_ns = now + RECONNECT.as_nanos() as u64;
            self.sock = match kind {
                Transport::Udp => connect_udp(&self.addr),
                _ => connect_unix(&self.addr),
            };
            if let Some(s) = &self.sock {
                // Room for a few whole messages in flight (the kernel caps this at wmem_max).
                let _ = setsockopt(&s.fd(), sockopt::SndBuf, &(4 * len + 65_536).max(262_144));
            }
        }
        self.sock.as_ref()
    }
}

fn connect_unix(p: &Path) -> Option<Sock> {
    let s = UnixDatagram::unbound().ok()?;
    s.connect(p).ok()?;
    s.set_nonblocking(true).ok()?;
    Some(Sock::Unix(s))
}

fn connect_udp(p: &Path) -> Option<Sock> {
    let port: u16 = std::fs::read_to_string(p).ok()?.trim().parse().ok()?;
    let s = UdpSocket::bind("127.0.0.1:0").ok()?;
    s.connect(("127.0.0.1", port)).ok()?;
    s.set_nonblocking(true).ok()?;
    Some(Sock::Udp(s))
}

struct SockPub {
    kind: Transport,
    /// The end-of-run mark this publisher leaves ([`ended_mark`]).
    ended: PathBuf,
    peers: Vec<Peer>,
    buf: Vec<u8>,
    chunks: usize,
    msg_id: u32,
    stats: SendStats,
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

impl SockPub {
    /// Sends the message in the buffer to one connected socket.
    fn send_to(
        buf: &[u8],
        chunks: usize,
        chunk: usize,
        id: u32,
        s: &Sock,
    ) -> Result<(), nix::errno::Errno> {
        let fd = s.fd().as_raw_fd();
        if chunks == 1 {
            return nix::sys::socket::send(fd, buf, MsgFlags::MSG_DONTWAIT).map(|_| ());
        }
        for i in 0..chunks {
            let a = i * chunk;
            let b = (a + chunk).min(buf.len());
            let hdr = chunk_header(id, i as u16, chunks as u16);
            let iov = [IoSlice::new(&hdr), IoSlice::new(&buf[a..b])];
            sendmsg::<()>(fd, &iov, &[], MsgFlags::MSG_DONTWAIT, None)?;
        }
        Ok(())
    }

    /// Builds the message of `sample` in the send buffer, stamped now, under a fresh id.
    fn fill<T: Sample>(&mut self, sample: &T) {
        let n = std::mem::size_of::<T>();
        self.buf[n..].fill(fill_byte(sample.stamp().seq));
        let mut s = *sample;
        s.stamp_mut().published_ns = now_ns();
        self.buf[..n].copy_from_slice(bytemuck::bytes_of(&s));
        self.msg_id = self.msg_id.wrapping_add(1);
    }

    /// Sends the message in the buffer to peer `i`, connecting first if need be.
    fn send_peer(&mut self, i: usize) -> Result<(), nix::errno::Errno> {
        use nix::errno::Errno;
        let (len, kind) = (self.buf.len(), self.kind);
        let p = &mut self.peers[i];
        let r = match p.connect(kind, len) {
            Some(s) => Self::send_to(&self.buf, self.chunks, chunk_size(kind), self.msg_id, s),
            None => Err(Errno::ENOTCONN),
        };
        // A queue that is merely full keeps its connection; a receiver that is gone
        // (refused, not connected) is reconnected on a later message.
        if let Err(Errno::ECONNREFUSED | Errno::ENOTCONN | Errno::ENOENT | Errno::EPIPE) = r {
            p.sock = None;
        }
        r
    }

    /// Sends `sample` to every receiver, again every millisecond to those whose queue is
    /// full, for at most `within`; each receiver counts once in the stats.
    fn deliver_to_all<T: Sample>(&mut self, sample: &T, within: Duration) {
        let give_up = now_ns() + within.as_nanos() as u64;
        // Off the real-time path (the end of a run): a list of who still waits is fine.
        let mut pending: Vec<usize> = (0..self.peers.len()).collect();
        loop {
            // A fresh id per round: a receiver drops the cut message of the last one.
            self.fill(sample);
            let mut behind = Vec::with_capacity(pending.len());
            for i in pending {
                match self.send_peer(i) {
                    Ok(()) => self.stats.sent += 1,
                    Err(e) if queue_full(e) && now_ns() < give_up => behind.push(i),
                    Err(_) => self.stats.failed += 1,
                }
            }
            if behind.is_empty() {
                return;
            }
            pending = behind;
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// A receiver's queue is full (it is behind): worth trying again in a moment.
fn queue_full(e: nix::errno::Errno) -> bool {
    matches!(e, nix::errno::Errno::EAGAIN | nix::errno::Errno::ENOBUFS)
}

impl<T: Sample> Publish<T> for SockPub {
    #[inline]
    fn publish(&mut self, sample: &T) {
        self.fill(sample);
        for i in 0..self.peers.len() {
            match self.send_peer(i) {
                Ok(()) => self.stats.sent += 1,
                Err(_) => self.stats.failed += 1,
            }
        }
    }

    fn publish_reliably(&mut self, sample: &T, within: Duration) {
        // The mark first: a receiver starved past every copy below finds it once it has
        // drained its queue and heard nothing more for a while.
        if sample.stamp().is_end_of_run() {
            if let Err(e) = std::fs::write(&self.ended, b"") {
                eprintln!("warning: cannot write {}: {e}", self.ended.display());
            }
        }
        self.deliver_to_all(sample, within);
        // UDP drops a datagram a full receiver cannot take without telling the sender, so
        // no retry can know: copies are what gets through, at doubling gaps until `within`
        // (0, 10, 30, 70 ... ms, the last at `within`), so that a receiver stalled for up to
        // `within` still finds one (it ends at the first; the stats count the first). The
        // copies stop early once no receiver is left to take them.
        if self.kind == Transport::Udp {
            let (start, mut gap) = (now_ns(), UDP_FIRST_GAP.as_nanos() as u64);
            let end = start + within.as_nanos() as u64;
            let mut at = start + gap;
            while at <= end {
                crate::clock::sleep_until(at);
                self.fill(sample);
                let reached = (0..self.peers.len())
                    .filter(|&i| self.send_peer(i).is_ok())
                    .count();
                if reached == 0 || at == end {
                    break;
                }
                gap *= 2;
                at = (at + gap).min(end);
            }
        }
    }

    fn stats(&self) -> SendStats {
        self.stats
    }
}

struct SockSub<T> {
    s: Sock,
    buf: Vec<u8>,
    len: usize,
    chunks: usize,
    chunk: usize,
    pad: usize,
    timeout: Option<Duration>,
    /// A chunk 0 that came in the middle of a message (id, bytes), already at the start of
    /// `buf`: the next message begins with it.
    carried: Option<(u32, usize)>,
    /// The socket or port file to remove when done.
    path: PathBuf,
    /// The publisher's end-of-run mark ([`ended_mark`]).
    ended: PathBuf,
    _t: std::marker::PhantomData<T>,
}

impl<T> Drop for SockSub<T> {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

impl<T: Sample> SockSub<T> {
    /// One receive call. Ok(None): nothing there (non-blocking) or timed out.
    fn recv_once(&mut self, flags: MsgFlags) -> Result<Option<usize>, TransportError> {
        let fd = self.s.fd().as_raw_fd();
        if self.chunks == 1 {
            return match nix::sys::socket::recv(fd, &mut self.buf, flags | MsgFlags::MSG_TRUNC) {
                Ok(n) => Ok(Some(n)),
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => Ok(None),
                Err(e) => Err(TransportError::Io {
                    what: "recv".into(),
                    cause: e.into(),
                }),
            };
        }
        // Chunked: chunk 0 with `flags`, the rest (already queued on loopback, or moments
        // away) waited for with a short bound. A chunk out of place ends the message as
        // incomplete (counted corrupt); the queue resyncs on the next chunk 0, which may be
        // that very chunk.
        let (mut id0, mut got, mut i) = match self.carried.take() {
            Some((id, n)) => (Some(id), n, 1),
            None => (None, 0usize, 0usize),
        };
        while i < self.chunks {
            let a = i * self.chunk;
            let b = a + self.chunk;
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
                        cause: e.into(),
                    })
                }
            };
            let (id, idx, count) = parse_header(&hdr);
            if count as usize != self.chunks || idx as usize != i || id0.is_some_and(|x| x != id) {
                if count as usize == self.chunks && idx == 0 && i > 0 {
                    // The start of the next message (a sender's retry after a cut one): kept
                    // for the next call, so that only the cut message is lost.
                    let len = n.saturating_sub(8);
                    self.buf.copy_within(a..a + len, 0);
                    self.carried = Some((id, len));
                }
                break;
            }
            id0 = Some(id);
            got += n.saturating_sub(8);
            i += 1;
        }
        let _ = self.s.set_read_timeout(self.timeout);
        // A short message fails the length check below.
        Ok(Some(if i == self.chunks {
            got
        } else {
            got.min(self.len - 1)
        }))
    }

    /// Checks and decodes `n` received bytes.
    fn decode(&self, n: usize) -> Msg<T> {
        let size = std::mem::size_of::<T>();
        if n != self.len || n != size + self.pad {
            return Msg::Corrupt;
        }
        let s: T = bytemuck::pod_read_unaligned(&self.buf[..size]);
        if self.buf[n - 1] != fill_byte(s.stamp().seq) {
            return Msg::Corrupt;
        }
        Msg::Whole(s)
    }
}

impl<T: Sample> Subscribe<T> for SockSub<T> {
    fn ended_out_of_band(&self) -> bool {
        self.ended.exists()
    }

    #[inline]
    fn try_receive(&mut self) -> Result<Option<Msg<T>>, TransportError> {
        Ok(self
            .recv_once(MsgFlags::MSG_DONTWAIT)?
            .map(|n| self.decode(n)))
    }

    fn receive_blocking(&mut self, timeout: Duration) -> Result<Option<Msg<T>>, TransportError> {
        // One blocking receive (the timeout is a socket option, set only when it changes).
        let t = Some(timeout.max(Duration::from_micros(1)));
        if t != self.timeout {
            self.s.set_read_timeout(t).map_err(io_err("SO_RCVTIMEO"))?;
            self.timeout = t;
        }
        Ok(self.recv_once(MsgFlags::empty())?.map(|n| self.decode(n)))
    }
}
