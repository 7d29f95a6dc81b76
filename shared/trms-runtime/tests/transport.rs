//! Every transport carries samples whole, stamps them when they are complete, detects damaged
//! messages, and (sockets) reconnects to a receiver that came back. In-process, over real
//! shared memory and real sockets, each test with its own prefix and directory.

use std::time::Duration;
use trms_contract::samples::{MeasurementV1, Sample, Stamp};
use trms_contract::stack::{StackConfig, Transport};
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::transport::{cleanup, Endpoint, Msg, Ports, Subscribe, Wake};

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

fn sample(seq: u64) -> MeasurementV1 {
    MeasurementV1 {
        stamp: Stamp {
            seq,
            scheduled_ns: 7,
            published_ns: 0,
        },
        angle: [0.25, -0.5],
        ..Default::default()
    }
}

fn receive(rx: &mut dyn Subscribe<MeasurementV1>) -> Msg<MeasurementV1> {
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
        .subscriber::<MeasurementV1>(Wake::Woken, 16)
        .unwrap();
    rx_ports.mark_ready().unwrap();
    let tx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let mut tx = tx_ports.publisher::<MeasurementV1>().unwrap();
    assert!(tx_ports.receivers_present::<MeasurementV1>(), "{t:?}");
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
    let mut rx = ports.subscriber::<MeasurementV1>(Wake::Woken, 16).unwrap();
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
    let mut tx = tx_ports.publisher::<MeasurementV1>().unwrap();
    let rx_ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let rx = rx_ports
        .subscriber::<MeasurementV1>(Wake::Woken, 16)
        .unwrap();
    tx.publish(&sample(1));
    drop(rx);
    // The receiver is gone: deliveries fail (counted), nothing blocks.
    tx.publish(&sample(2));
    let mut rx = rx_ports
        .subscriber::<MeasurementV1>(Wake::Woken, 16)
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
    let sample_topic = MeasurementV1::TOPIC;
    assert_eq!(sample_topic.name(), "measurement");
}

#[test]
fn the_plants_wiring_never_counts_a_tool() {
    use trms_contract::samples::CommandV2;
    let cfg = config(Transport::Iceoryx2, "toolwiring", 0);
    let _clean = Clean(cfg.clone());
    let plant = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let _tx = plant.publisher::<MeasurementV1>().unwrap();
    // A monitor and a rogue command publisher attach first: the loop is still not wired.
    let tool = Ports::open(&cfg, Endpoint::Tool("monitor")).unwrap();
    let _mon = tool.subscriber::<MeasurementV1>(Wake::Polled, 64).unwrap();
    let _rogue = tool.publisher::<CommandV2>().unwrap();
    assert!(!plant.receivers_present::<MeasurementV1>());
    assert!(!plant.publisher_present::<CommandV2>());
    // The observer and the controller: now it is.
    let obs = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
    let _rx = obs.subscriber::<MeasurementV1>(Wake::Woken, 16).unwrap();
    let ctl = Ports::open(&cfg, Endpoint::Service(ServiceId::Controller)).unwrap();
    let _cmd = ctl.publisher::<CommandV2>().unwrap();
    assert!(plant.receivers_present::<MeasurementV1>());
    assert!(plant.publisher_present::<CommandV2>());
}
