//! What zero-copy buys: the one-way latency of handing a message of 64 B .. 1 MiB from one
//! process to another over each transport, with both processes busy-waiting (so no wake-up
//! is in the figure).
//!
//! The ping side publishes a measurement sample padded to the payload, the pong side answers
//! each with an estimate sample of the same size; both run the runtime's own transports. The
//! clock starts when the sender's message is complete in its loaned slot or send buffer (the
//! transport stamps `published_ns` then, after writing the padding) and stops when the
//! receiver holds the whole message and has checked its sequence number at its first bytes
//! (the sample header) and its last byte (the padding, derived from the same number): what
//! the receiver then does with the data is not transport. Both directions are recorded.

use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;
use thiserror::Error;
use trms_contract::samples::{EstimateV2, MeasurementV2, Sample, Stamp};
use trms_contract::stack::{StackConfig, Transport, Wait};
use trms_contract::summary::{self, LatencySummary, SummaryError};
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::latency::Latency;
use trms_runtime::transport::{
    Endpoint, Msg, Ports, Publish, Subscribe, TransportError, Wake, END_OF_RUN_PATIENCE,
};

/// The payloads of the README's table.
pub const PAYLOADS: [usize; 4] = [64, 4096, 65_536, 1 << 20];
/// Round trips before recording (page faults of fresh buffers, socket warm-up).
const WARMUP: u64 = 200;
/// How long either side waits for the other's message before it gives up.
const STALL: Duration = Duration::from_secs(5);

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PingSpec {
    pub transport: Transport,
    pub payload_bytes: usize,
    pub duration_s: f64,
}

/// `--json` of `trms bench pingpong`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PingResult {
    pub transport: Transport,
    pub payload: usize,
    pub one_way_us: OneWay,
    pub round_trips: u64,
    /// Messages whose first and last bytes did not carry the same sequence number.
    pub corrupt: u64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default)]
pub struct OneWay {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub count: u64,
}

impl From<LatencySummary> for OneWay {
    fn from(s: LatencySummary) -> Self {
        Self {
            p50: s.p50,
            p99: s.p99,
            p999: s.p999,
            max: s.max,
            count: s.count,
        }
    }
}

/// What the pong side hands back.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PongSummary {
    pub received: u64,
    pub corrupt: u64,
    pub histogram_v2: Vec<u8>,
}

pub const PONG_SUMMARY: &str = "pong.json";

#[derive(Debug, Error)]
pub enum PingError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Summary(#[from] SummaryError),
    #[error("the other side went silent for {0:?}")]
    Stalled(Duration),
    #[error("histogram: {0}")]
    Histogram(String),
}

/// The configuration both sides read: two endpoints, no logger, busy-waiting.
pub fn stack_config(spec: &PingSpec, tag: &str, dir: &Path) -> StackConfig {
    let mut c = StackConfig::default();
    let s = &mut c.stack;
    s.instance = format!("ping{tag}");
    s.iceoryx_prefix = format!("trmsp{tag}_");
    s.transport = spec.transport;
    s.wait = Wait::Spin;
    s.payload_bytes = spec.payload_bytes;
    s.logger = false;
    s.log_dir = dir.to_string_lossy().into_owned();
    s.socket_dir = dir.join("s").to_string_lossy().into_owned();
    c
}

/// Spins until `rx` yields a whole message with `seq`, recording its one-way latency.
fn await_seq<T: Sample>(
    rx: &mut dyn Subscribe<T>,
    seq: u64,
    lat: Option<&mut Latency>,
    corrupt: &mut u64,
) -> Result<(), PingError> {
    let give_up = now_ns() + STALL.as_nanos() as u64;
    loop {
        match rx.try_receive()? {
            Some(Msg::Whole(s)) if s.stamp().seq == seq => {
                let now = now_ns();
                if let Some(l) = lat {
                    l.record(now.saturating_sub(s.stamp().published_ns));
                }
                return Ok(());
            }
            Some(Msg::Whole(_)) => {}
            Some(Msg::Corrupt) => *corrupt += 1,
            None if now_ns() > give_up => return Err(PingError::Stalled(STALL)),
            None => std::hint::spin_loop(),
        }
    }
}

fn sample<T: Sample>(seq: u64) -> T {
    let mut s = T::default();
    *s.stamp_mut() = Stamp {
        seq,
        scheduled_ns: 0,
        published_ns: 0,
    };
    s
}

/// The pong side: answers every measurement with an estimate of the same seq until the
/// end-of-run marker; records the ping-to-pong direction.
pub fn pong(cfg: &StackConfig) -> Result<(), PingError> {
    let ports = Ports::open(cfg, Endpoint::Service(ServiceId::Observer))?;
    let mut rx = ports.subscriber::<MeasurementV2>(Wake::Polled, 16)?;
    let mut tx = ports.publisher::<EstimateV2>()?;
    ports.mark_ready()?;
    let mut lat = Latency::new(u64::MAX);
    let (mut received, mut corrupt) = (0u64, 0u64);
    let mut give_up = now_ns() + 3 * STALL.as_nanos() as u64;
    loop {
        match rx.try_receive()? {
            Some(Msg::Whole(m)) if m.stamp.is_end_of_run() => break,
            Some(Msg::Whole(m)) => {
                let now = now_ns();
                if m.stamp.seq >= WARMUP {
                    lat.record(now.saturating_sub(m.stamp.published_ns));
                }
                received += 1;
                tx.publish(&sample::<EstimateV2>(m.stamp.seq));
                give_up = now + STALL.as_nanos() as u64;
            }
            Some(Msg::Corrupt) => corrupt += 1,
            None if now_ns() > give_up => return Err(PingError::Stalled(STALL)),
            None => std::hint::spin_loop(),
        }
    }
    let s = PongSummary {
        received,
        corrupt,
        histogram_v2: lat.to_v2_bytes(),
    };
    summary::write_json(Path::new(&cfg.stack.log_dir), PONG_SUMMARY, &s)?;
    Ok(())
}

/// The ping side (this process): sends, spins for the answer, for `duration_s`; then the
/// end-of-run marker. Returns the pong-to-ping direction's histogram and the round trips.
pub fn ping(cfg: &StackConfig, duration_s: f64) -> Result<(Latency, u64, u64), PingError> {
    let ports = Ports::open(cfg, Endpoint::Service(ServiceId::Controller))?;
    let mut rx = ports.subscriber::<EstimateV2>(Wake::Polled, 16)?;
    let mut tx: Box<dyn Publish<MeasurementV2>> = ports.publisher()?;
    // The pong side is up once its ports are (sockets: its ready mark; iceoryx2: a
    // subscriber of ours), bounded.
    let up = ports.await_peers(
        Duration::from_secs(20),
        |p| p.receivers_present::<MeasurementV2>(),
        || {},
    );
    if !up {
        return Err(PingError::Stalled(Duration::from_secs(20)));
    }
    let mut lat = Latency::new(u64::MAX);
    let mut corrupt = 0;
    let end = now_ns() + (duration_s * 1e9) as u64;
    let mut seq = 0u64;
    while seq < WARMUP || now_ns() < end {
        tx.publish(&sample::<MeasurementV2>(seq));
        let rec = (seq >= WARMUP).then_some(&mut lat);
        await_seq(&mut *rx, seq, rec, &mut corrupt)?;
        seq += 1;
    }
    tx.publish_reliably(&MeasurementV2::end_of_run(0, 0), END_OF_RUN_PATIENCE);
    Ok((lat, seq - WARMUP, corrupt))
}

/// Joins both directions.
pub fn result(
    spec: &PingSpec,
    mut ping_side: Latency,
    round_trips: u64,
    corrupt: u64,
    dir: &Path,
) -> Result<PingResult, PingError> {
    let p: PongSummary = summary::read_json(&dir.join(PONG_SUMMARY))?;
    let h = Latency::from_v2_bytes(&p.histogram_v2, u64::MAX, 0, 0)
        .map_err(|e| PingError::Histogram(e.to_string()))?;
    ping_side.merge(&h);
    Ok(PingResult {
        transport: spec.transport,
        payload: spec.payload_bytes,
        one_way_us: ping_side.summary().into(),
        round_trips,
        corrupt: corrupt + p.corrupt,
    })
}

/// Runs one pair: the pong process (`trms bench pong`), the ping side in this process.
pub fn run(
    spec: &PingSpec,
    launcher: &crate::driver::Launcher,
) -> Result<PingResult, crate::driver::BenchError> {
    if !(spec.duration_s.is_finite() && spec.duration_s > 0.0 && spec.duration_s <= 600.0) {
        return Err(crate::spec::SpecError::Duration(spec.duration_s).into());
    }
    if spec.payload_bytes == 0 || spec.payload_bytes > crate::spec::MAX_PAYLOAD_BYTES {
        return Err(crate::spec::SpecError::Payload(spec.payload_bytes).into());
    }
    let mut run = crate::driver::Run::prepare("trmsp", &launcher.stop, |tag, dir| {
        stack_config(spec, tag, dir)
    })?;
    let args: Vec<String> = ["bench", "pong", "--config", &run.config_path()]
        .iter()
        .map(|s| s.to_string())
        .collect();
    run.spawn("pong", &launcher.trms, &args)?;
    let (lat, round_trips, corrupt) = ping(&run.cfg, spec.duration_s)?;
    run.wait("pong", Duration::from_secs(15), &mut || {})?;
    Ok(result(spec, lat, round_trips, corrupt, &run.dir)?)
}
