//! A snapshot as plain text (`trms monitor --once`).

use std::fmt::Write;
use trms_contract::monitor::{Snapshot, Stage};

fn axes(a: Option<trms_core::Axes<f64>>) -> String {
    a.map_or("-".into(), |a| format!("h {:+.4}  v {:+.4}", a.h, a.v))
}

pub fn render(s: &Snapshot, source: String) -> String {
    let mut o = String::new();
    let state = if s.ended {
        "ended"
    } else if s.safe_state {
        "SAFE STATE"
    } else {
        "running"
    };
    let _ = writeln!(
        o,
        "{} ({source}): tick {} (t {:.3} s), {state}",
        s.instance, s.tick, s.t_s
    );
    let _ = writeln!(o, "  angles    {}  rad", axes(s.angles));
    let _ = writeln!(o, "  reference {}  rad", axes(s.reference));
    let _ = writeln!(o, "  duty      {}", axes(s.duty));
    let _ = writeln!(
        o,
        "  latency (us, last {:.0} s)       p50       p99       max  over budget",
        s.latency_us.window_s
    );
    for st in Stage::ALL {
        let l = s.latency_us.get(st);
        let _ = writeln!(
            o,
            "    {:<24} {:>9.1} {:>9.1} {:>9.1}  {}",
            st.name(),
            l.p50,
            l.p99,
            l.max,
            l.over_budget
        );
    }
    let _ = writeln!(o, "  deadline misses (plant) {}", s.deadline_misses);
    for (id, h) in &s.services {
        let _ = writeln!(
            o,
            "  {:<10} {:<5} pid {:<8} last seq {:<8} restarts {} missing {}",
            id.name(),
            if h.alive { "alive" } else { "DOWN" },
            h.pid.map_or("-".into(), |p| p.to_string()),
            h.last_seq.map_or("-".into(), |p| p.to_string()),
            h.restarts,
            h.missing
        );
    }
    let _ = writeln!(o, "  episodes {}", s.episodes_total);
    o
}
