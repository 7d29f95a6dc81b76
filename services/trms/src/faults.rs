//! The fault report of a run (`faults.md`, `faults.png`, `summary.json` `faults`): per
//! safe-state episode, how fast it was detected, how long it lasted, and how long the loop
//! took after it to bring the error back inside the band it held before the fault.
//!
//! The band is the episode's largest error over [`BAND_WINDOW_S`] before the fault, never
//! reaching back into the previous episode, plus [`BAND_MARGIN_RAD`]; an episode less than a
//! second after the previous one keeps that one's band (the loop was still recovering).

use crate::plot::Curve;
use trms_contract::run::{EpisodeReport, RecoveryStats, Spread};
use trms_contract::summary::Episode;
use trms_core::gate::SafeCause;
use trms_core::sim::TrajectoryRow;

/// How far back the pre-fault band looks. The loop's slowest mode near hover is a pitch swing
/// of ~2.3 s period (measured on `stabilize`, 5-15 s); a shorter window taken in its trough
/// gives a band the fault-free loop itself leaves (a 1 s window did, and reported 1.19 s of
/// "recovery" that was the swing).
pub const BAND_WINDOW_S: f64 = 3.0;
pub const BAND_MARGIN_RAD: f64 = 0.02;
/// How long after an exit the report looks for the return into the band.
const HORIZON_S: u64 = 30;

pub struct FaultReport {
    pub markdown: String,
    pub per_episode: Vec<EpisodeReport>,
    pub detection: Spread,
    pub recovery: RecoveryStats,
    /// Error minus band around the deepest episodes (the report's plot), time since exit.
    pub curves: Vec<Curve>,
}

/// The run's trajectory, by seq.
struct Log<'a> {
    rows: &'a [TrajectoryRow],
    ticks_per_s: u64,
}

impl Log<'_> {
    fn at(&self, k: u64) -> Option<&TrajectoryRow> {
        self.rows
            .binary_search_by_key(&k, |r| r.seq)
            .ok()
            .map(|i| &self.rows[i])
    }
    /// The tracking error of tick k: true angles where the plant knows them (simulator),
    /// the measured ones on a rig.
    fn err(&self, k: u64) -> Option<f64> {
        let r = self.at(k)?;
        let (h, v) = if r.a_h_true.is_finite() && r.a_v_true.is_finite() {
            (r.a_h_true, r.a_v_true)
        } else {
            (r.a_h, r.a_v)
        };
        Some((r.ref_raw_h - h).abs().max((r.ref_raw_v - v).abs()))
    }
    fn max_err(&self, ks: std::ops::Range<u64>) -> f64 {
        ks.filter_map(|k| self.err(k)).fold(0.0, f64::max)
    }
    fn end(&self) -> u64 {
        self.rows.last().map_or(0, |r| r.seq + 1)
    }
}

/// Judges one episode against its band; `hold_end`: where settling must end at the latest
/// (the next episode's fault, or the end of the log).
fn judge(log: &Log<'_>, e: &Episode, band: f64, from: u64, hold_end: u64) -> EpisodeReport {
    let tps = log.ticks_per_s;
    let dt = 1.0 / tps as f64;
    let recovery = e.exit_tick.and_then(|x| {
        (x..x + HORIZON_S * tps)
            .find(|k| log.err(*k).is_some_and(|v| v <= band))
            .map(|k| (k - x) as f64 * dt)
    });
    // Back and staying back: the first tick from which the error stays inside the band for a
    // second (or until the next episode, or the end of the log).
    let settled = e.exit_tick.and_then(|x| {
        let limit = (x + HORIZON_S * tps).min(hold_end);
        let mut streak = x;
        for k in x..limit {
            if log.err(k).is_some_and(|v| v > band) {
                streak = k + 1;
            } else if k + 1 - streak >= tps {
                return Some((streak - x) as f64 * dt);
            }
        }
        // The next episode (or the log's end) came first: inside the band until then.
        (limit == hold_end && streak < limit).then(|| (streak - x) as f64 * dt)
    });
    // Not settled because the next episode came first (a VM stall right after a restart) is
    // not the same finding as not settled within the horizon.
    let cut = settled.is_none() && e.exit_tick.is_some_and(|x| hold_end < x + HORIZON_S * tps);
    let last = e.last_valid_tick;
    EpisodeReport {
        cause: e.cause,
        entry_tick: e.entry_tick,
        last_valid_tick: last,
        detection_ticks: e.detection_ticks,
        exit_tick: e.exit_tick,
        band_rad: band,
        band_from_tick: from,
        // The largest error from the fault to one second after the exit: how far it went.
        worst_error_rad: log.max_err(last..e.exit_tick.map_or(last, |x| x + tps)),
        recovery_s: recovery,
        settled_s: settled,
        settling_cut_by_next_episode: cut,
    }
}

fn percentile(v: &mut [f64], p: f64) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    (!v.is_empty()).then(|| v[((v.len() - 1) as f64 * p).round() as usize])
}

/// The report of `episodes` over the run's trajectory (`rows` sorted by seq, `dt` the period).
pub fn report(episodes: &[Episode], rows: &[TrajectoryRow], dt: f64) -> FaultReport {
    let log = Log {
        rows,
        ticks_per_s: (1.0 / dt).round() as u64,
    };
    let window = (BAND_WINDOW_S / dt).round() as u64;
    let (mut prev_end, mut prev_band) = (0u64, 0.0f64);
    let mut per_episode = Vec::with_capacity(episodes.len());
    for (n, e) in episodes.iter().enumerate() {
        let last = e.last_valid_tick;
        let from = last.saturating_sub(window).max(prev_end).min(last);
        let own = log.max_err(from..last) + BAND_MARGIN_RAD;
        let band = if n > 0 && last - from < log.ticks_per_s {
            prev_band
        } else {
            own
        };
        prev_band = band;
        prev_end = e.exit_tick.unwrap_or(e.entry_tick);
        let hold_end = episodes
            .get(n + 1)
            .map_or(u64::MAX, |e| e.last_valid_tick)
            .min(log.end());
        per_episode.push(judge(&log, e, band, from, hold_end));
    }
    let curves = curves(&log, &per_episode, dt);
    FaultReport {
        markdown: markdown(&per_episode, curves.len()),
        detection: {
            let mut d: Vec<f64> = per_episode
                .iter()
                .map(|e| e.detection_ticks as f64)
                .collect();
            Spread {
                p50: percentile(&mut d, 0.5),
                max: percentile(&mut d, 1.0),
            }
        },
        recovery: recovery_stats(&per_episode),
        per_episode,
        curves,
    }
}

fn recovery_stats(eps: &[EpisodeReport]) -> RecoveryStats {
    let mut rec: Vec<f64> = eps.iter().filter_map(|e| e.recovery_s).collect();
    let mut set: Vec<f64> = eps.iter().filter_map(|e| e.settled_s).collect();
    RecoveryStats {
        p50: percentile(&mut rec, 0.5),
        max: percentile(&mut rec, 1.0),
        unrecovered: eps.iter().filter(|e| e.recovery_s.is_none()).count(),
        settled_p50: percentile(&mut set, 0.5),
        settled_max: percentile(&mut set, 1.0),
        unsettled: eps
            .iter()
            .filter(|e| e.settled_s.is_none() && !e.settling_cut_by_next_episode)
            .count(),
        settling_cut_by_next_episode: eps
            .iter()
            .filter(|e| e.settling_cut_by_next_episode)
            .count(),
    }
}

/// Error minus band around the deepest episodes, to 3 s after the exit, every 10th tick.
fn curves(log: &Log<'_>, eps: &[EpisodeReport], dt: f64) -> Vec<Curve> {
    let mut c: Vec<(f64, Curve)> = eps
        .iter()
        .enumerate()
        .filter_map(|(n, e)| {
            let x = e.exit_tick?;
            let pts = (e.last_valid_tick..x + 3 * log.ticks_per_s)
                .step_by(10)
                .filter_map(|k| Some(((k as f64 - x as f64) * dt, log.err(k)? - e.band_rad)))
                .collect();
            let cause = match e.cause {
                SafeCause::Commands => String::new(),
                c => format!(" {}", c.name()),
            };
            let name = format!(
                "#{} at {:.1} s{cause}",
                n + 1,
                e.last_valid_tick as f64 * dt
            );
            Some((e.worst_error_rad - e.band_rad, (name, pts)))
        })
        .collect();
    c.sort_by(|a, b| b.0.total_cmp(&a.0));
    c.into_iter()
        .take(crate::plot::RECOVERY_CURVES)
        .map(|(_, c)| c)
        .collect()
}

fn markdown(eps: &[EpisodeReport], shown: usize) -> String {
    let mut md = String::from("# Fault report\n\n| # | cause | last valid tick | detection [ticks] | safe state [ticks] | band [rad] | worst after [rad] | recovery [s] | settled [s] |\n|---|---|---|---|---|---|---|---|---|\n");
    let secs = |v: Option<f64>| v.map_or("not within 30 s".to_string(), |r| format!("{r:.3}"));
    for (n, e) in eps.iter().enumerate() {
        let safe = e
            .exit_tick
            .map_or("to the end".to_string(), |x| (x - e.entry_tick).to_string());
        let st = if e.settling_cut_by_next_episode {
            "next episode first".to_string()
        } else {
            secs(e.settled_s)
        };
        md += &format!(
            "| {} | {} | {} | {} | {safe} | {:.3} | {:.3} | {} | {st} |\n",
            n + 1,
            e.cause.name(),
            e.last_valid_tick,
            e.detection_ticks,
            e.band_rad,
            e.worst_error_rad,
            secs(e.recovery_s),
        );
    }
    let mut d: Vec<f64> = eps.iter().map(|e| e.detection_ticks as f64).collect();
    let r = recovery_stats(eps);
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.3}"));
    md += &format!(
        "\nDetection: p50 {} ticks, max {} ticks. Recovery (first back in the band): p50 {} s, max {} s, {} episode(s) not recovered. Settled (back and staying for 1 s): p50 {} s, max {} s, {} not settled within 30 s, {} cut short by the next episode.\n",
        percentile(&mut d, 0.5).map_or("n/a".into(), |x| format!("{x}")),
        percentile(&mut d, 1.0).map_or("n/a".into(), |x| format!("{x}")),
        f(r.p50), f(r.max), r.unrecovered, f(r.settled_p50), f(r.settled_max), r.unsettled, r.settling_cut_by_next_episode
    );
    if shown > 0 {
        md += &format!(
            "\n![recoveries](faults.png)\n\nThe plot: error minus band around the {shown} deepest of {} episodes (below zero: inside the band).\n",
            eps.len()
        );
    }
    md
}

#[cfg(test)]
mod outage;

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1 kHz log with pitch error `e(k)` on every tick (yaw on target).
    fn rows(n: u64, e: impl Fn(u64) -> f64) -> Vec<TrajectoryRow> {
        let header = "t,seq,ref_raw_h,ref_raw_v,ref_h,ref_v,a_h,a_v,a_h_true,a_v_true,omega_h_true,omega_v_true,omega_h_est,omega_v_est,u_hh_est,u_vv_est,dist_h,dist_v,delta1_h,delta1_v,U_h,U_v,cmd_h,cmd_v";
        let zeros = vec!["0"; 24].join(",");
        let text = format!("{header}\n{zeros}\n");
        let mut r = csv::Reader::from_reader(text.as_bytes());
        let base: TrajectoryRow = r.deserialize().next().unwrap().unwrap();
        (0..n)
            .map(|k| TrajectoryRow {
                seq: k,
                t: k as f64 * 1e-3,
                a_v: e(k),
                a_v_true: e(k),
                ..base
            })
            .collect()
    }

    fn eps(eps: &[(u64, u64)]) -> Vec<Episode> {
        eps.iter()
            .map(|&(last, exit)| Episode {
                last_valid_tick: last,
                entry_tick: last + 3,
                detection_ticks: 3,
                exit_tick: Some(exit),
                cause: SafeCause::Commands,
            })
            .collect()
    }

    /// A slow swing the fault-free loop makes (error 0-0.08 rad, 2.3 s period): a kill just
    /// after its trough has nothing to recover from, but the error rises to the peak within
    /// the next second. A band over the last second alone (0.073 rad here) would call that
    /// rise an unsettled recovery.
    #[test]
    fn the_band_spans_the_slow_swing() {
        let swing = |k: u64| 0.04 * (1.0 + (2.0 * std::f64::consts::PI * k as f64 / 2300.0).sin());
        let log = rows(20_000, swing);
        let trough = 1725 + 4 * 2300;
        let rep = report(&eps(&[(trough + 300, trough + 350)]), &log, 1e-3);
        let e = &rep.per_episode[0];
        assert!((e.band_rad - 0.10).abs() < 1e-3, "{e:?}");
        assert_eq!(e.recovery_s, Some(0.0), "{e:?}");
        assert_eq!(e.settled_s, Some(0.0), "{e:?}");
    }

    #[test]
    fn recovery_is_first_return_and_settling_is_staying() {
        // Steady 0.01 rad; after the fault 0.2 rad until 1.5 s past the exit, then back, with
        // one excursion at +0.3 s in between that already re-enters the band.
        let exit = 8_000;
        let log = rows(20_000, |k| {
            if (exit..exit + 1500).contains(&k) && k != exit + 300 {
                0.2
            } else {
                0.01
            }
        });
        let rep = report(&eps(&[(7_900, exit)]), &log, 1e-3);
        let e = &rep.per_episode[0];
        assert!((e.band_rad - 0.03).abs() < 1e-9, "{e:?}");
        assert!((e.recovery_s.unwrap() - 0.3).abs() < 1e-9, "{e:?}");
        assert!((e.settled_s.unwrap() - 1.5).abs() < 1e-9, "{e:?}");
        assert!((e.worst_error_rad - 0.2).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn the_next_episode_cuts_settling_short_and_inherits_the_band() {
        let log = rows(20_000, |k| {
            if (8_000..8_400).contains(&k) {
                0.2
            } else {
                0.01
            }
        });
        // The second episode starts 200 ticks after the first one's exit, inside its sag.
        let rep = report(&eps(&[(7_900, 8_000), (8_200, 8_250)]), &log, 1e-3);
        let (a, b) = (&rep.per_episode[0], &rep.per_episode[1]);
        assert_eq!(a.settled_s, None, "{a:?}");
        assert!(a.settling_cut_by_next_episode, "{a:?}");
        // Its own window (8000..8200) is all sag; it keeps the first one's band instead.
        assert_eq!(b.band_rad, a.band_rad, "{b:?}");
        assert!((b.settled_s.unwrap() - 0.15).abs() < 1e-9, "{b:?}");
        assert!(rep.markdown.contains("next episode first"));
        assert_eq!(rep.recovery.settling_cut_by_next_episode, 1);
    }

    #[test]
    fn measured_angles_stand_in_for_truth_on_a_rig() {
        let mut log = rows(12_000, |k| {
            if (8_000..8_500).contains(&k) {
                0.2
            } else {
                0.01
            }
        });
        for r in &mut log {
            (r.a_h_true, r.a_v_true) = (f64::NAN, f64::NAN);
        }
        let rep = report(&eps(&[(7_900, 8_000)]), &log, 1e-3);
        assert!((rep.per_episode[0].recovery_s.unwrap() - 0.5).abs() < 1e-9);
    }

    #[test]
    fn no_episodes_no_figures() {
        let rep = report(&[], &rows(10, |_| 0.0), 1e-3);
        assert_eq!(rep.detection, Spread::default());
        assert!(rep.per_episode.is_empty() && rep.curves.is_empty());
    }
}
