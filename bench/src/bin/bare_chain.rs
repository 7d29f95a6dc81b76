//! The baseline the stack is measured against: the same three hops (plant -> observer ->
//! controller -> plant) over iceoryx2, separate processes, samples of the same types and
//! sizes, the same port opening and blocking waits as the services, but no computation, no
//! logger and no histograms beyond the plant's. Whatever the stack costs beyond this is its
//! own overhead.
//!
//!     trms-bare-chain --rate 1000 --duration 60     # end-to-end from the schedule at 1 kHz
//!     trms-bare-chain --rate 0 --duration 10        # back-to-back throughput
//!     trms-bare-chain --role timer --duration 60    # the raw timer: empty absolute-time loop
//!
//! Prints one JSON object: cycles, cycles_per_s, e2e_us and wake_us percentiles, misses.

use std::process::{Command, Stdio};
use std::time::Duration;
use trms_ipc::ports::{node, open, send, Topic};
use trms_ipc::samples::{CommandV1, EstimateV1, MeasurementV1, Stamp, END_OF_RUN};
use trms_ipc::timing::{now_ns, sleep_until, Latency};

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.windows(2)
        .find(|w| w[0] == name)
        .map(|w| w[1].clone())
        .unwrap_or_else(|| default.to_string())
}

fn ice(prefix: &str) -> iceoryx2::config::Config {
    use iceoryx2::prelude::{FileName, SemanticString};
    let mut c = iceoryx2::config::Config::default();
    c.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix");
    c
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let prefix = arg(&args, "--prefix", &format!("bare{}_", std::process::id()));
    match arg(&args, "--role", "driver").as_str() {
        "observer" => {
            relay::<MeasurementV1, EstimateV1>(&prefix, Topic::Measurement, Topic::Estimate, |m| {
                EstimateV1 {
                    stamp: m.stamp,
                    ..Default::default()
                }
            })
        }
        "controller" => {
            relay::<EstimateV1, CommandV1>(&prefix, Topic::Estimate, Topic::Command, |e| {
                CommandV1 {
                    stamp: e.stamp,
                    ..Default::default()
                }
            })
        }
        "plant" => plant(
            &prefix,
            arg(&args, "--rate", "1000").parse().expect("--rate"),
            arg(&args, "--duration", "10").parse().expect("--duration"),
        ),
        "timer" => timer(
            arg(&args, "--rate", "1000").parse().expect("--rate"),
            arg(&args, "--duration", "10").parse().expect("--duration"),
        ),
        _ => {
            let me = std::env::current_exe().expect("exe");
            let spawn = |role: &str| {
                Command::new(&me)
                    .args(["--role", role, "--prefix", &prefix])
                    .stdin(Stdio::null())
                    .spawn()
                    .expect("spawn")
            };
            let mut o = spawn("observer");
            let mut c = spawn("controller");
            let p = Command::new(&me)
                .args([
                    "--role",
                    "plant",
                    "--prefix",
                    &prefix,
                    "--rate",
                    &arg(&args, "--rate", "1000"),
                    "--duration",
                    &arg(&args, "--duration", "10"),
                ])
                .stdin(Stdio::null())
                .status()
                .expect("plant");
            let _ = o.wait();
            let _ = c.wait();
            trms_ipc::ports::remove_run_leftovers(&ice(&prefix));
            std::process::exit(p.code().unwrap_or(1));
        }
    }
}

fn relay<I, O>(prefix: &str, input: Topic, output: Topic, f: impl Fn(&I) -> O)
where
    I: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static + HasStamp,
    O: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static,
{
    let cfg = ice(prefix);
    let n = node(&cfg, "bare").expect("node");
    let (sub, lis) = open::<I>(&n, "bare", input)
        .and_then(|c| c.subscriber(16))
        .expect("sub");
    let (p, no) = open::<O>(&n, "bare", output)
        .and_then(|c| c.publisher())
        .expect("pub");
    let mut idle = 0;
    loop {
        let _ = lis.timed_wait(|_| {}, Duration::from_millis(100));
        let mut any = false;
        while let Ok(Some(s)) = sub.receive() {
            any = true;
            let v = *s.payload();
            send(&p, &no, f(&v));
            if v.seq() == END_OF_RUN {
                std::thread::sleep(Duration::from_millis(100));
                return;
            }
        }
        idle = if any { 0 } else { idle + 1 };
        if idle > 100 {
            return;
        }
    }
}

trait HasStamp {
    fn seq(&self) -> u64;
}
impl HasStamp for MeasurementV1 {
    fn seq(&self) -> u64 {
        self.stamp.seq
    }
}
impl HasStamp for EstimateV1 {
    fn seq(&self) -> u64 {
        self.stamp.seq
    }
}

/// The raw timer: an empty loop of absolute-time sleeps, the floor under every loop figure.
fn timer(rate: f64, duration: f64) {
    let _rt = trms_ipc::rt::setup(0, -1);
    let period = (1e9 / rate) as u64;
    let ticks = (duration * rate) as u64;
    let mut wake = Latency::new(period);
    let t0 = now_ns() + 10_000_000;
    for k in 0..ticks {
        let sched = t0 + k * period;
        sleep_until(sched);
        wake.record(now_ns().saturating_sub(sched));
    }
    println!(
        "{}",
        serde_json::json!({"transport": "none", "rate": rate, "cycles": ticks, "wake_us": wake.summary()})
    );
}

fn plant(prefix: &str, rate: f64, duration: f64) {
    // The same timer slack as the stack's plant, so the comparison is fair.
    let _rt = trms_ipc::rt::setup(0, -1);
    let cfg = ice(prefix);
    let n = node(&cfg, "bareplant").expect("node");
    let mch = open::<MeasurementV1>(&n, "bare", Topic::Measurement).expect("m");
    let cch = open::<CommandV1>(&n, "bare", Topic::Command).expect("c");
    let (mp, mn) = mch.publisher().expect("pub");
    let (cs, cl) = cch.subscriber(16).expect("sub");
    use iceoryx2::prelude::PortFactory;
    while mch.pubsub.dynamic_config().number_of_subscribers() < 1
        || cch.pubsub.dynamic_config().number_of_publishers() < 1
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    let lockstep = rate <= 0.0;
    let period = if lockstep { 0 } else { (1e9 / rate) as u64 };
    let ticks = if lockstep {
        (duration * 1000.0 * 20.0) as u64
    } else {
        (duration * rate) as u64
    };
    let (mut e2e, mut wake) = (Latency::new(1_000_000), Latency::new(1_000_000));
    let t0 = now_ns() + 20_000_000;
    let start = now_ns();
    let mut missing = 0u64;
    let end_at = start + (duration * 1e9) as u64;
    let mut k = 0u64;
    while k < ticks && now_ns() < end_at + 5_000_000_000 {
        let sched = if lockstep { now_ns() } else { t0 + k * period };
        if !lockstep {
            sleep_until(sched);
            wake.record(now_ns().saturating_sub(sched));
        }
        send(
            &mp,
            &mn,
            MeasurementV1 {
                stamp: Stamp {
                    seq: k,
                    scheduled_ns: sched,
                    published_ns: now_ns(),
                },
                ..Default::default()
            },
        );
        // Wait for command k (blocking on the event, as the services do).
        let give_up = sched
            + if lockstep {
                1_000_000_000
            } else {
                period.saturating_sub(100_000)
            };
        let mut got = false;
        while !got && now_ns() < give_up {
            while let Ok(Some(s)) = cs.receive() {
                if s.payload().stamp.seq == k {
                    e2e.record(now_ns().saturating_sub(sched));
                    got = true;
                }
            }
            if !got {
                let _ = cl.timed_wait(
                    |_| {},
                    Duration::from_nanos(give_up.saturating_sub(now_ns()).max(1000)),
                );
            }
        }
        if !got {
            missing += 1;
        }
        k += 1;
        if lockstep && now_ns() >= end_at {
            break;
        }
    }
    let elapsed = (now_ns() - start) as f64 / 1e9;
    send(
        &mp,
        &mn,
        MeasurementV1 {
            stamp: Stamp {
                seq: END_OF_RUN,
                ..Default::default()
            },
            ..Default::default()
        },
    );
    std::thread::sleep(Duration::from_millis(200));
    let out = serde_json::json!({
        "transport": "iceoryx2", "rate": rate, "cycles": k, "cycles_per_s": k as f64 / elapsed,
        "missing": missing, "e2e_us": e2e.summary(), "wake_us": wake.summary(),
    });
    println!("{out}");
}
