//! Every transport carries samples whole, stamps them when they are complete, detects damaged
//! messages, and (sockets) reconnects to a receiver that came back. In-process, over real
//! shared memory and real sockets, each test with its own prefix and directory.

use std::time::Duration;
use trms_contract::samples::{MeasurementV2, Sample, Stamp};
use trms_contract::stack::{StackConfig, Transport};
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::transport::{cleanup, Endpoint, Msg, Ports, Publish, Subscribe, Wake};

fn config(t: Transport, tag: &str, payload: usize) -> StackConfig {
    let mut c = StackConfig::default();
    let id = format!("{tag}{}", std::process::id());
    c.stack.transport = t;
    c.stack.instance = format!("tt{id}");
    c.stack.iceoryx_prefix = format!("trmstt{id}_");
    c.stack.socket_dir = format!("/tmp/trms-tt-{id}");
    c.stack.payload_bytes = payload;
    c.stack.logger = false;
    c
}

/// Removes the test's shared memory and sockets, also when it fails.
struct Clean(StackConfig);
impl Drop for Clean {
    fn drop(&mut self) {
        cleanup(&self.0);
    }
}

fn sample(seq: u64) -> MeasurementV2 {
    MeasurementV2 {
        stamp: Stamp {
            seq,
            scheduled_ns: 7,
            published_ns: 0,
        },
        angle: [0.25, -0.5],
        ..Default::default()
    }
}

fn receive(rx: &mut dyn Subscribe<MeasurementV2>) -> Msg<MeasurementV2> {
    let end = now_ns() + 2_000_000_000;
    while now_ns() < end {
        if let Some(m) = rx.receive_blocking(Duration::from_millis(50)).unwrap() {
            return m;
        }
    }
    panic!("nothing received within 2 s");
}

fn round_trip(t: Transport, payload: usize) {
    let cfg = config(t, &format!("{}{payload}", t.name()), payload);
    let _clean = Clean(cfg.clone());
    let rx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let mut rx = rx_ports
        .subscriber::<MeasurementV2>(Wake::Woken, 16)
        .unwrap();
    rx_ports.mark_ready().unwrap();
    let tx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let mut tx = tx_ports.publisher::<MeasurementV2>().unwrap();
    assert!(tx_ports.receivers_present::<MeasurementV2>(), "{t:?}");
    for seq in 0..5 {
        let before = now_ns();
        tx.publish(&sample(seq));
        match receive(&mut *rx) {
            Msg::Whole(m) => {
                assert_eq!(m.stamp.seq, seq, "{t:?}");
                assert_eq!(m.angle, [0.25, -0.5]);
                assert!(m.stamp.published_ns >= before, "stamped when complete");
            }
            Msg::Corrupt => panic!("{t:?} {payload} B: corrupt"),
        }
    }
    assert_eq!(tx.stats().sent, 5, "{t:?}");
    assert_eq!(tx.stats().failed, 0, "{t:?}");
}

#[test]
fn every_transport_carries_small_and_large_messages_whole() {
    for t in Transport::ALL {
        round_trip(t, 0);
        round_trip(t, 4096);
        // More than one datagram for both socket kinds.
        round_trip(t, 1 << 20);
    }
}

#[test]
fn a_cut_datagram_is_corrupt_not_a_sample() {
    let cfg = config(Transport::Uds, "cut", 0);
    let _clean = Clean(cfg.clone());
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let mut rx = ports.subscriber::<MeasurementV2>(Wake::Woken, 16).unwrap();
    let addr = cfg.stack.socket_dir().join("measurement.observer.sock");
    let s = std::os::unix::net::UnixDatagram::unbound().unwrap();
    s.send_to(&[1u8; 40], &addr).unwrap();
    assert_eq!(receive(&mut *rx), Msg::Corrupt);
    // Whole length, stale padding: the last byte does not belong to the seq in the header.
    let mut buf = bytemuck::bytes_of(&sample(9)).to_vec();
    buf.push(0);
    s.send_to(&buf, &addr).unwrap();
    assert_eq!(receive(&mut *rx), Msg::Corrupt);
}

#[test]
fn a_socket_publisher_reconnects_to_a_receiver_that_came_back() {
    let cfg = config(Transport::Uds, "re", 0);
    let _clean = Clean(cfg.clone());
    let tx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let mut tx = tx_ports.publisher::<MeasurementV2>().unwrap();
    let rx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let rx = rx_ports
        .subscriber::<MeasurementV2>(Wake::Woken, 16)
        .unwrap();
    tx.publish(&sample(1));
    drop(rx);
    // The receiver is gone: deliveries fail (counted), nothing blocks.
    tx.publish(&sample(2));
    let mut rx = rx_ports
        .subscriber::<MeasurementV2>(Wake::Woken, 16)
        .unwrap();
    std::thread::sleep(trms_runtime::transport::socket_reconnect_interval() * 2);
    tx.publish(&sample(3));
    match receive(&mut *rx) {
        Msg::Whole(m) => assert_eq!(m.stamp.seq, 3),
        Msg::Corrupt => panic!("corrupt"),
    }
    assert!(tx.stats().failed >= 1);
}

#[test]
fn tools_attach_over_iceoryx2_only() {
    let cfg = config(Transport::Udp, "tool", 0);
    let _clean = Clean(cfg.clone());
    let e = Ports::open(&cfg, Endpoint::Tool("monitor"))
        .err()
        .expect("refused");
    assert!(e.to_string().contains("udp"), "{e}");
    let sample_topic = MeasurementV2::TOPIC;
    assert_eq!(sample_topic.name(), "measurement");
}

#[test]
fn the_plants_wiring_never_counts_a_tool() {
    use trms_contract::samples::CommandV2;
    let cfg = config(Transport::Iceoryx2, "toolwiring", 0);
    let _clean = Clean(cfg.clone());
    let plant = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let _tx = plant.publisher::<MeasurementV2>().unwrap();
    // A monitor and a rogue command publisher attach first: the loop is still not wired.
    let tool = Ports::open(&cfg, Endpoint::Tool("monitor")).unwrap();
    let _mon = tool.subscriber::<MeasurementV2>(Wake::Polled, 64).unwrap();
    let _rogue = tool.publisher::<CommandV2>().unwrap();
    assert!(!plant.receivers_present::<MeasurementV2>());
    assert!(!plant.publisher_present::<CommandV2>());
    // The observer and the controller: now it is.
    let obs = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let _rx = obs.subscriber::<MeasurementV2>(Wake::Woken, 16).unwrap();
    let ctl = Ports::open(&cfg, Endpoint::Service(ServiceId::Controller)).unwrap();
    let _cmd = ctl.publisher::<CommandV2>().unwrap();
    assert!(plant.receivers_present::<MeasurementV2>());
    assert!(plant.publisher_present::<CommandV2>());
}

/// Publishes until one more delivery fails: the receiver's queue is full.
fn fill_the_queue(tx: &mut dyn Publish<MeasurementV2>) {
    let failed = tx.stats().failed;
    for seq in 0..100_000 {
        tx.publish(&sample(seq));
        if tx.stats().failed > failed {
            return;
        }
    }
    panic!("the queue never filled");
}

/// Drains the queue; how many end-of-run markers were in it.
fn markers_in(rx: &mut dyn Subscribe<MeasurementV2>) -> usize {
    let mut n = 0;
    while let Some(m) = rx.try_receive().unwrap() {
        n += usize::from(matches!(m, Msg::Whole(s) if s.stamp.is_end_of_run()));
    }
    n
}

#[test]
fn the_end_of_run_marker_waits_for_a_receiver_that_is_behind() {
    let cfg = config(Transport::Uds, "eor", 4096);
    let _clean = Clean(cfg.clone());
    // The receiver: a bare socket at the observer's address, so that it can catch up on
    // another thread (the trait objects stay on theirs).
    std::fs::create_dir_all(cfg.stack.socket_dir()).unwrap();
    let addr = cfg.stack.socket_dir().join("measurement.observer.sock");
    let rx = std::os::unix::net::UnixDatagram::bind(&addr).unwrap();
    rx.set_nonblocking(true).unwrap();
    let markers_in = |rx: &std::os::unix::net::UnixDatagram| {
        let (mut n, mut buf) = (0, vec![0u8; 8192]);
        while let Ok(len) = rx.recv(&mut buf) {
            let size = std::mem::size_of::<MeasurementV2>();
            let m: MeasurementV2 = bytemuck::pod_read_unaligned(&buf[..len.min(size)]);
            n += usize::from(len == 4096 && m.stamp.is_end_of_run());
        }
        n
    };
    let tx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let mut tx = tx_ports.publisher::<MeasurementV2>().unwrap();
    // A plain publish into a full queue is lost: the failure the retry is for.
    fill_the_queue(&mut *tx);
    tx.publish(&MeasurementV2::end_of_run(1, 1));
    assert_eq!(markers_in(&rx), 0, "the queue was not full");
    fill_the_queue(&mut *tx);
    // The receiver catches up 100 ms later, while the marker is being retried.
    let catching_up = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(100));
        let end = now_ns() + 10_000_000_000;
        let mut n = 0;
        while n == 0 && now_ns() < end {
            n = markers_in(&rx);
            std::thread::sleep(Duration::from_millis(1));
        }
        n
    });
    tx.publish_reliably(&MeasurementV2::end_of_run(2, 2), Duration::from_secs(10));
    assert_eq!(catching_up.join().unwrap(), 1, "the marker was lost");
    // The two fills and the plain marker failed; the retries of the marker count once, as sent.
    assert_eq!(tx.stats().failed, 3);
}

/// The plant's measurements to the observer over UDP, 4 KiB messages.
struct UdpLink {
    tx: Box<dyn Publish<MeasurementV2>>,
    rx: Box<dyn Subscribe<MeasurementV2>>,
    tx_ports: Ports,
    _rx_ports: Ports,
    _clean: Clean,
}

impl UdpLink {
    fn open(tag: &str) -> Self {
        let cfg = config(Transport::Udp, tag, 4096);
        let clean = Clean(cfg.clone());
        let rx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
        let rx = rx_ports.subscriber(Wake::Polled, 16).unwrap();
        let tx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
        let tx = tx_ports.publisher().unwrap();
        Self {
            tx,
            rx,
            tx_ports,
            _rx_ports: rx_ports,
            _clean: clean,
        }
    }
}

#[test]
fn over_udp_the_end_of_run_marker_goes_several_times() {
    // UDP drops a datagram a full receiver cannot take without a word to the sender, so a
    // retry cannot know; copies are what gets the marker through.
    let mut l = UdpLink::open("eor");
    let (tx, rx) = (&mut l.tx, &mut l.rx);
    tx.publish_reliably(&MeasurementV2::end_of_run(2, 2), Duration::from_secs(1));
    std::thread::sleep(Duration::from_millis(20));
    assert!(markers_in(&mut **rx) > 1);
    assert_eq!((tx.stats().sent, tx.stats().failed), (1, 0));
}

#[test]
fn a_message_after_a_cut_chunked_one_arrives_whole() {
    // 100 kB over UDP: two datagrams per message, each behind an 8-byte chunk header
    // (id, index, count; little-endian). A sender's queue ran full after the first chunk of
    // message 1, and it sent message 2 right after.
    let cfg = config(Transport::Udp, "cut", 100_000);
    let _clean = Clean(cfg.clone());
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let mut rx = ports.subscriber::<MeasurementV2>(Wake::Polled, 16).unwrap();
    let port: u16 =
        std::fs::read_to_string(cfg.stack.socket_dir().join("measurement.observer.port"))
            .unwrap()
            .trim()
            .parse()
            .unwrap();
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.connect(("127.0.0.1", port)).unwrap();
    let m = sample(4);
    let mut msg = bytemuck::bytes_of(&m).to_vec();
    msg.resize(100_000, trms_runtime::transport::fill_byte(4));
    let chunk = |id: u32, i: u16| {
        let mut d = id.to_le_bytes().to_vec();
        d.extend(i.to_le_bytes());
        d.extend(2u16.to_le_bytes());
        d.extend(&msg[usize::from(i) * 65_000..(usize::from(i + 1) * 65_000).min(msg.len())]);
        d
    };
    for d in [chunk(1, 0), chunk(2, 0), chunk(2, 1)] {
        s.send(&d).unwrap();
    }
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(rx.try_receive().unwrap(), Some(Msg::Corrupt));
    match rx.try_receive().unwrap() {
        Some(Msg::Whole(got)) => assert_eq!(got.stamp.seq, 4),
        other => panic!("message 2 was lost: {other:?}"),
    }
}

#[test]
fn over_udp_a_receiver_that_lost_every_copy_of_the_marker_still_learns_of_the_end() {
    let mut l = UdpLink::open("oob");
    let (tx, rx) = (&mut l.tx, &mut l.rx);
    assert!(!rx.ended_out_of_band());
    // A receiver that reads nothing while the marker goes: its queue is full throughout
    // (16 MB against a receive buffer of at most a few MB), so every copy is dropped.
    for seq in 0..4000 {
        tx.publish(&sample(seq));
    }
    tx.publish_reliably(&MeasurementV2::end_of_run(2, 2), Duration::from_millis(50));
    assert_eq!(
        markers_in(&mut **rx),
        0,
        "a copy got through: the queue was not full"
    );
    assert!(rx.ended_out_of_band(), "no mark outside the datagrams");
    // The next publisher of the topic (a new run, a restarted plant) removes the old mark.
    l.tx = l.tx_ports.publisher::<MeasurementV2>().unwrap();
    let rx = &mut l.rx;
    assert!(
        !rx.ended_out_of_band(),
        "an old mark would end the next run"
    );
}
