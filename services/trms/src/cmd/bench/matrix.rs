//! `trms bench matrix`: every variant (transports x waits x {0, 8} passive subscribers x
//! payloads {64 B, 4 KiB, 64 KiB}) at 1 kHz, then the best variant and the blocking iceoryx2
//! chain at 5 kHz; percentile plots and one Markdown report.

use super::{launcher, spec};
use crate::plot;
use anyhow::{bail, Context};
use clap::Args;
use std::path::{Path, PathBuf};
use trms_bench::driver::{run_loop, BenchError, Launcher, LoopResult, LoopRun};
use trms_bench::report::{self, Machine, MatrixReport};
use trms_bench::spec::LoopSpec;
use trms_contract::stack::{Transport, Wait};

#[derive(Args)]
pub struct MatrixArgs {
    /// Short cells (finishes in under two minutes): a smoke test of the whole matrix, too
    /// short for trustworthy tails.
    #[arg(long)]
    quick: bool,
    /// Seconds per cell (default 10, or 0.4 with --quick); the raw timer runs as long again.
    #[arg(long)]
    duration: Option<f64>,
    /// Report directory (default runs/bench-matrix-<pid>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Reuse the cells already measured in --out (their summary.json), run only the missing
    /// ones: continues an interrupted matrix.
    #[arg(long)]
    resume: bool,
}

const PAYLOADS: [usize; 3] = [64, 4096, 65536];
const SUBSCRIBERS: [usize; 2] = [0, 8];

/// Where the matrix keeps one cell's files (also how `--resume` finds it).
fn cell_dir(out: &Path, c: &LoopSpec) -> PathBuf {
    out.join("cells").join(format!(
        "{}-{}-{}B-{}subs-{}Hz",
        c.transport.name(),
        c.wait.name(),
        c.payload_bytes,
        c.extra_subscribers,
        c.rate_hz
    ))
}

fn cell_dir_of(out: &Path, r: &LoopResult) -> PathBuf {
    cell_dir(
        out,
        &spec(
            r.transport,
            r.wait,
            r.rate,
            r.duration_s,
            r.extra_subscribers,
            r.payload_bytes,
            50,
        ),
    )
}

/// Runs the cells one by one (or takes them from a resumed directory).
struct Cells<'a> {
    out: &'a Path,
    dur: f64,
    resume: bool,
    launcher: Launcher,
    bar: indicatif::ProgressBar,
    done: Vec<LoopResult>,
}

impl Cells<'_> {
    fn one(&mut self, s: LoopSpec) -> anyhow::Result<()> {
        self.bar.set_message(format!(
            "{} {} B +{} @{} Hz",
            s.label(),
            s.payload_bytes,
            s.extra_subscribers,
            s.rate_hz
        ));
        let dir = cell_dir(self.out, &s);
        if self.resume {
            // Only a cell measured with this run's duration counts as done.
            let done = trms_contract::summary::read_json::<LoopResult>(&dir.join("summary.json"))
                .ok()
                .filter(|r| r.duration_s == self.dur);
            if let Some(r) = done {
                self.done.push(r);
                self.bar.inc(1);
                return Ok(());
            }
        }
        // A cell that fails is measured once more: on an overloaded machine a stage can starve
        // long enough to miss the end of a UDP run, which says nothing about the other cells.
        // The first failure is reported, never hidden.
        let first = match run_loop(s.clone(), &self.launcher, &mut |_| {}) {
            Err(e) if !matches!(e, BenchError::Interrupted) => {
                self.bar.suspend(|| {
                    eprintln!(
                        "warning: cell {} failed ({e}); measuring it once more",
                        dir.display()
                    )
                });
                run_loop(s, &self.launcher, &mut |_| {})
            }
            done => done,
        };
        let run: LoopRun = first.with_context(|| {
            format!(
                "cell {} (the cells measured so far are kept in {}: the same command with \
                 --resume runs only the missing ones)",
                dir.display(),
                self.out.display()
            )
        })?;
        run.write(&dir)?;
        self.done.push(run.result);
        self.bar.inc(1);
        Ok(())
    }
}

pub fn run(a: MatrixArgs) -> anyhow::Result<()> {
    let dur = a.duration.unwrap_or(if a.quick { 0.4 } else { 10.0 });
    if !(dur.is_finite() && dur > 0.0) {
        bail!("--duration must be positive, got {dur}");
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/bench-matrix-{}", std::process::id())));
    std::fs::create_dir_all(&out).with_context(|| format!("create {}", out.display()))?;
    let mut plan: Vec<LoopSpec> = Vec::new();
    for &subs in &SUBSCRIBERS {
        for &p in &PAYLOADS {
            for t in Transport::ALL {
                for w in Wait::ALL {
                    plan.push(spec(t, w, 1000.0, dur, subs, p, 50));
                }
            }
        }
    }
    // + 2 rate cells, chosen once the 1 kHz cells are in.
    let bar = indicatif::ProgressBar::new(plan.len() as u64 + 2);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut cells = Cells {
        out: &out,
        dur,
        resume: a.resume,
        launcher: launcher()?,
        bar,
        done: Vec::new(),
    };
    // A discarded warm-up cell first: the first processes of a session pay for page cache
    // and CPU-frequency effects that would otherwise land on the matrix's first cell.
    cells.bar.set_message("warm-up (discarded)");
    let warm = spec(
        Transport::Iceoryx2,
        Wait::Block,
        1000.0,
        dur.min(1.0),
        0,
        64,
        50,
    );
    run_loop(warm, &cells.launcher, &mut |_| {}).context("warm-up cell")?;
    for s in plan {
        cells.one(s)?;
    }
    // 5 kHz: the best variant (lowest e2e p50 at 64 B) and the blocking iceoryx2 chain as
    // the reference (or, if that is the best, the runner-up).
    let ranked: Vec<(Transport, Wait)> = report::ranked(&cells.done, PAYLOADS[0])
        .iter()
        .map(|c| (c.transport, c.wait))
        .collect();
    let best = *ranked.first().context("no 1 kHz cells")?;
    let reference = (Transport::Iceoryx2, Wait::Block);
    let second = if best == reference {
        ranked.get(1).copied().unwrap_or(reference)
    } else {
        reference
    };
    for (t, w) in [best, second] {
        cells.one(spec(t, w, 5000.0, dur, 0, PAYLOADS[0], 50))?;
    }
    cells.bar.finish_and_clear();
    let done = std::mem::take(&mut cells.done);
    let plots = plots(&out, &done)?;
    write_report(&out, &a, dur, &done, &plots)
}

/// One plot per (payload, subscribers): e2e of every variant, and the raw timer.
fn plots(out: &Path, cells: &[LoopResult]) -> anyhow::Result<Vec<(String, String)>> {
    let mut plots = Vec::new();
    for &subs in &SUBSCRIBERS {
        for &p in &PAYLOADS {
            let here: Vec<&LoopResult> = cells
                .iter()
                .filter(|c| c.payload_bytes == p && c.extra_subscribers == subs && c.rate == 1000.0)
                .collect();
            let mut series: Vec<plot::Curve> = here
                .iter()
                .map(|c| {
                    (
                        format!("{}/{}", c.transport.name(), c.wait.name()),
                        plot::read_hgrm(&cell_dir_of(out, c).join("e2e.hgrm")),
                    )
                })
                .collect();
            if let Some(t) = here.first() {
                series.push((
                    "raw timer".into(),
                    plot::read_hgrm(&cell_dir_of(out, t).join("raw_timer.hgrm")),
                ));
            }
            let file = format!("e2e-{p}B-{subs}subs.png");
            plot::latency(
                &out.join(&file),
                &format!("end-to-end at 1 kHz, {p} B payload, {subs} passive subscribers"),
                &series,
            )?;
            plots.push((format!("{p} B, {subs} passive subscribers"), file));
        }
    }
    Ok(plots)
}

fn write_report(
    out: &Path,
    a: &MatrixArgs,
    dur: f64,
    cells: &[LoopResult],
    plots: &[(String, String)],
) -> anyhow::Result<()> {
    let machine = Machine::here();
    let micro = report::criterion_results(Path::new("target/criterion"));
    let command = format!(
        "trms bench matrix{} --duration {dur}",
        if a.quick { " --quick" } else { "" }
    );
    let md = report::matrix_markdown(&MatrixReport {
        machine: &machine,
        command: &command,
        cell_duration_s: dur,
        cells,
        plots,
        micro: &micro,
        payloads: &PAYLOADS,
        subscribers: &SUBSCRIBERS,
    });
    std::fs::write(out.join("report.md"), &md)?;
    trms_contract::summary::write_json(
        out,
        "results.json",
        &serde_json::json!({"machine": machine, "cells": cells}),
    )?;
    println!(
        "{} cells; report: {}",
        cells.len(),
        out.join("report.md").display()
    );
    Ok(())
}
