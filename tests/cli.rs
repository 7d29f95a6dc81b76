//! The `trms` command-line tool, end to end: outputs, file formats, and errors for bad input.

use trms_system_tests::{bin, trms, Scratch};

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}
fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failure must be one clear line and a non-zero exit, never a panic.
fn assert_clean_failure(o: &std::process::Output, needle: &str) {
    let err = stderr(o);
    assert!(!o.status.success(), "should fail: {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert_eq!(err.trim().lines().count(), 1, "one line expected: {err}");
    assert!(err.contains(needle), "`{needle}` not in: {err}");
}

#[test]
fn sim_json_summary_has_the_documented_fields() {
    let o = trms(&["sim", "--scenario", "square", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("JSON on stdout");
    assert_eq!(v["scenario"], "square");
    assert_eq!(v["controller"], "smdo-smc");
    assert_eq!(v["cycles"], 50_001);
    for key in ["error_index", "control_index", "chattering"] {
        for ax in ["h", "v"] {
            let x = v[key][ax]
                .as_f64()
                .unwrap_or_else(|| panic!("{key}.{ax} missing"));
            assert!(x.is_finite() && x >= 0.0, "{key}.{ax} = {x}");
        }
    }
    assert_eq!(v["index_samples"], 1001);
}

#[test]
fn sim_out_writes_trajectory_summary_and_plots() {
    let dir = Scratch::new("simout");
    let out = dir.path("run");
    let o = trms(&[
        "sim",
        "--scenario",
        "sine",
        "--controller",
        "pid",
        "--duration",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut rd = csv::Reader::from_path(out.join("trajectory.csv")).unwrap();
    let headers: Vec<String> = rd.headers().unwrap().iter().map(String::from).collect();
    for col in [
        "t",
        "seq",
        "ref_h",
        "ref_v",
        "a_h",
        "a_v",
        "omega_h_true",
        "omega_h_est",
        "u_hh_est",
        "dist_v",
        "delta1_h",
        "U_h",
        "U_v",
    ] {
        assert!(
            headers.iter().any(|h| h == col),
            "column {col} missing from {headers:?}"
        );
    }
    let rows = rd.records().count();
    assert_eq!(rows, 2001, "one row per tick including t = 2 s");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["controller"], "pid");
    for png in ["angles.png", "controls.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
            "{png} is not a PNG"
        );
        assert!(
            bytes.len() > 10_000,
            "{png} is suspiciously small ({} bytes)",
            bytes.len()
        );
    }
}

#[test]
fn open_loop_replays_inputs_at_the_given_times() {
    let dir = Scratch::new("openloop");
    let inputs = dir.path("in.csv");
    // 0.7 main-rotor duty from the rest pitch for 900 s: settles at the closed-form pitch -0.083.
    let mut s = String::from("t,U_h,U_v\n");
    for i in 0..=900 {
        s += &format!("{i},0,0.7\n");
    }
    std::fs::write(&inputs, s).unwrap();
    let out = dir.path("out.csv");
    let o = trms(&[
        "sim",
        "--open-loop",
        inputs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--x0",
        "0,-0.9326,0,0,0,0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut rd = csv::Reader::from_path(&out).unwrap();
    assert_eq!(
        rd.headers().unwrap().iter().collect::<Vec<_>>(),
        ["t", "a_h", "a_v", "Omega_h", "Omega_v", "u_hh", "u_vv"]
    );
    let rows: Vec<Vec<f64>> = rd
        .records()
        .map(|r| r.unwrap().iter().map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 901);
    assert_eq!(rows[0][0], 0.0);
    assert_eq!(rows[0][2], -0.9326);
    assert_eq!(rows[900][0], 900.0);
    assert!(
        (rows[900][2] - (-0.083)).abs() < 2e-3,
        "final pitch {}",
        rows[900][2]
    );
    assert!((rows[900][6] - 0.7).abs() < 1e-6);
}

#[test]
fn tables_json_has_every_cell() {
    let o = trms(&["tables", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let rows = v["rows"].as_array().unwrap();
    // Five cases (the paper's two, three held out from tuning) x four controllers x two axes.
    assert_eq!(rows.len(), 40);
    for r in ["square", "sine", "steps", "sine-fast", "square-noise"] {
        for ax in ["h", "v"] {
            for c in ["smdo-smc", "smdo-smc-paper", "pid", "smc"] {
                let row = rows
                    .iter()
                    .find(|x| x["reference"] == r && x["axis"] == ax && x["controller"] == c)
                    .unwrap_or_else(|| panic!("{r}/{ax}/{c} missing"));
                assert!(row["error_index"].as_f64().unwrap().is_finite());
                assert!(row["control_index"].as_f64().unwrap().is_finite());
                assert!(row["chattering"].as_f64().unwrap().is_finite());
                assert_eq!(row["held_out"], !matches!(r, "square" | "sine"));
            }
        }
    }
    // The human table mentions the paper's figures beside ours.
    let human = stdout(&trms(&["tables"]));
    assert!(
        human.contains("80.60") && human.contains("optimal"),
        "{human}"
    );
}

#[test]
fn bad_input_is_one_clear_line() {
    let dir = Scratch::new("badinput");
    assert_clean_failure(
        &trms(&["sim", "--scenario", "nope"]),
        "invalid value 'nope' for '--scenario <SCENARIO>'; [possible values: square, sine,",
    );
    assert_clean_failure(
        &trms(&["sim", "--scenario", "square", "--controller", "lqr"]),
        "[possible values: smdo-smc, pid, smc]",
    );
    assert_clean_failure(
        &trms(&[
            "sim",
            "--scenario",
            "square",
            "--config",
            "/nonexistent/x.toml",
        ]),
        "cannot read config",
    );
    let bad = dir.path("bad.toml");
    std::fs::write(&bad, "[plant]\nl_mm = 1\n").unwrap();
    assert_clean_failure(
        &trms(&[
            "sim",
            "--scenario",
            "square",
            "--config",
            bad.to_str().unwrap(),
        ]),
        "l_mm",
    );
    std::fs::write(&bad, "[plant]\nt_mr = -1\n").unwrap();
    assert_clean_failure(
        &trms(&["tables", "--config", bad.to_str().unwrap()]),
        "t_mr",
    );
    std::fs::write(&bad, "[plant\n").unwrap();
    assert_clean_failure(
        &trms(&[
            "sim",
            "--scenario",
            "square",
            "--config",
            bad.to_str().unwrap(),
        ]),
        "bad config",
    );
    let csv = dir.path("in.csv");
    let out = dir.path("out.csv");
    let (c, o) = (csv.to_str().unwrap(), out.to_str().unwrap());
    std::fs::write(&csv, "t,U_h\n0,0\n").unwrap();
    assert_clean_failure(
        &trms(&["sim", "--open-loop", c, "--out", o]),
        "missing column `U_v`",
    );
    std::fs::write(&csv, "t,U_h,U_v\n0,0,abc\n").unwrap();
    assert_clean_failure(&trms(&["sim", "--open-loop", c, "--out", o]), "line 2");
    std::fs::write(&csv, "t,U_h,U_v\n1,0,0\n0.5,0,0\n").unwrap();
    assert_clean_failure(
        &trms(&["sim", "--open-loop", c, "--out", o]),
        "does not increase",
    );
    std::fs::write(&csv, "t,U_h,U_v\n").unwrap();
    assert_clean_failure(
        &trms(&["sim", "--open-loop", c, "--out", o]),
        "no input rows",
    );
    std::fs::write(&csv, "t,U_h,U_v\n0,0,0\n").unwrap();
    assert_clean_failure(
        &trms(&["sim", "--open-loop", c, "--out", o, "--x0", "1,2,3"]),
        "--x0 needs 6",
    );
    assert_clean_failure(
        &trms(&["sim", "--open-loop", "/nonexistent.csv", "--out", o]),
        "cannot read",
    );
    assert_clean_failure(
        &trms(&["sim", "--scenario", "square", "--duration", "-1"]),
        "duration",
    );
}

/// A reader that goes away before the output comes (`trms tables | head -0`) ends the
/// command as it ends any Unix filter, by SIGPIPE, not with a panic on stderr.
#[test]
fn a_pipe_closed_early_is_no_panic() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::{Command, Stdio};
    let mut child = Command::new(bin("trms"))
        .arg("tables")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The tables take a while to compute: the pipe is closed before their first line.
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "stderr: {err}");
    assert_eq!(
        o.status.signal(),
        Some(13),
        "ended by SIGPIPE: {:?}",
        o.status
    );
}

#[test]
fn config_prints_a_loadable_default() {
    let dir = Scratch::new("config");
    let o = trms(&["config"]);
    assert!(o.status.success());
    let p = dir.path("default.toml");
    std::fs::write(&p, &o.stdout).unwrap();
    let a = trms(&[
        "sim",
        "--scenario",
        "sine",
        "--duration",
        "3",
        "--json",
        "--config",
        p.to_str().unwrap(),
    ]);
    let b = trms(&["sim", "--scenario", "sine", "--duration", "3", "--json"]);
    let strip = |o: &std::process::Output| {
        let mut v: serde_json::Value = serde_json::from_str(&stdout(o)).unwrap();
        v.as_object_mut().unwrap().remove("wall_time_ms");
        v
    };
    assert_eq!(
        strip(&a),
        strip(&b),
        "the printed default config must reproduce the built-in run"
    );
}

/// One `trms robust --samples N --out DIR --json` run: what it printed and its samples.csv.
struct RobustRun {
    printed: serde_json::Value,
    out: std::path::PathBuf,
    headers: csv::StringRecord,
    rows: Vec<csv::StringRecord>,
}

impl RobustRun {
    fn new(dir: &Scratch, samples: usize) -> Self {
        let out = dir.path("robust");
        let n = samples.to_string();
        let o = trms(&[
            "robust",
            "--samples",
            &n,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let mut rd = csv::Reader::from_path(out.join("samples.csv")).unwrap();
        Self {
            printed: serde_json::from_str(&stdout(&o)).unwrap(),
            headers: rd.headers().unwrap().clone(),
            rows: rd.records().map(Result::unwrap).collect(),
            out,
        }
    }

    /// Sample `i`'s value in column `name`.
    fn get(&self, i: usize, name: &str) -> &str {
        let col = self.headers.iter().position(|h| h == name).unwrap();
        &self.rows[i][col]
    }
}

/// `trms robust --sample-config i` written to a file in `dir`.
fn robust_sample_config(dir: &Scratch, i: usize) -> std::path::PathBuf {
    let o = trms(&["robust", "--sample-config", &i.to_string()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("[plant]") && text.contains("[model]"),
        "{text}"
    );
    let cfg = dir.path(&format!("sample-{i}.toml"));
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// `trms robust --sample-config N` prints sample N's configuration (its truth in `[plant]`,
/// the nominal model in `[model]`): `trms sim` on it gives that sample's figures in
/// `trms robust --out`'s samples.csv, so a failing sample can be looked at run by run.
#[test]
fn a_robust_sample_reproduces_with_sim() {
    let dir = Scratch::new("robust-sample");
    let run = RobustRun::new(&dir, 3);
    // --out keeps the summary --json prints (all but its own wall time).
    let kept: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.out.join("summary.json")).unwrap())
            .unwrap();
    let without_wall = |mut v: serde_json::Value| {
        v.as_object_mut().unwrap().remove("wall_time_s");
        v
    };
    assert_eq!(without_wall(run.printed.clone()), without_wall(kept));
    let cfg = robust_sample_config(&dir, 2);
    let o = trms(&[
        "sim",
        "--scenario",
        "square",
        "--config",
        cfg.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    for (ax, name) in [("h", "law_square_h"), ("v", "law_square_v")] {
        let want: f64 = run.get(2, name).parse().unwrap();
        let got = v["error_index"][ax].as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-3,
            "{name}: sim {got}, robust {want}"
        );
    }
    // The thrust gain the law estimated by the end, and the truth's over the model's beside
    // it: thrust per unit of the polynomial (`kbal`) times arm over inertia at level.
    let c =
        trms_core::config::Config::from_toml_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    let gain = |p: &trms_core::params::Params| {
        let m = trms_core::model::Model::new(*p).unwrap();
        // J_h at level is E + F (D sin^2 vanishes).
        trms_core::Axes::new(p.kbal * p.l_t / (m.e + m.f), p.kbal * p.l_m / m.j_v)
    };
    let (t, b) = (gain(&c.plant), gain(&c.controller_params()));
    for (ax, truth) in [("h", t.h / b.h), ("v", t.v / b.v)] {
        let col = |name: &str| -> f64 { run.get(2, &format!("{name}_{ax}")).parse().unwrap() };
        let got = v["thrust_gain"][ax].as_f64().unwrap();
        assert!(
            (col("law_square_thrust_gain") - got).abs() < 1e-3,
            "{ax}: sim {got}"
        );
        assert!(
            (col("truth_thrust_gain") - truth).abs() < 1e-3,
            "{ax}: {truth}"
        );
        assert!(
            (truth - 1.0).abs() > 1e-3,
            "sample 2's truth is not the model ({ax}: {truth})"
        );
    }
}

/// `--model truth` gives the controller each sample's truth: the same truth as the mismatch
/// run's sample, now also in `[model]`.
#[test]
fn robust_model_truth_gives_the_controller_the_truth() {
    let parse = |args: &[&str]| {
        let o = trms(args);
        assert!(o.status.success(), "{}", stderr(&o));
        trms_core::config::Config::from_toml_str(&stdout(&o)).unwrap()
    };
    let mismatch = parse(&["robust", "--sample-config", "2"]);
    let truth = parse(&["robust", "--sample-config", "2", "--model", "truth"]);
    assert_eq!(truth.plant, mismatch.plant);
    assert_eq!(truth.controller_params(), truth.plant);
    assert_ne!(mismatch.controller_params(), mismatch.plant);
    assert_clean_failure(
        &trms(&["robust", "--model", "exact"]),
        "[possible values: nominal, truth]",
    );
}

/// Pitch every 10 ms for 50 s of constant main duty `duty` (tail off) from `x0`, by `trms sim
/// --open-loop` on `cfg`'s truth.
fn open_loop_pitch(dir: &Scratch, cfg: &std::path::Path, duty: f64, x0: &str) -> Vec<f64> {
    let tag = format!("{}-{duty}-{x0}", cfg.file_stem().unwrap().to_string_lossy());
    let inputs = dir.path(&format!("duty-{tag}.csv"));
    let mut text = String::from("t,U_h,U_v\n");
    for k in 0..=5000 {
        text += &format!("{},0,{duty}\n", k as f64 * 0.01);
    }
    std::fs::write(&inputs, text).unwrap();
    let states = dir.path(&format!("states-{tag}.csv"));
    let o = trms(&[
        "sim",
        "--config",
        cfg.to_str().unwrap(),
        "--open-loop",
        inputs.to_str().unwrap(),
        "--x0",
        x0,
        "--out",
        states.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut rd = csv::Reader::from_path(&states).unwrap();
    rd.records()
        .map(|r| r.unwrap()[2].parse().unwrap())
        .collect()
}

/// The `level_duty` column is the main duty that rests the truth's beam level: held from a
/// level start with the rotor already there, the beam stays level; where the column is empty,
/// no duty in [-1, 1] does.
#[test]
fn robust_level_duty_rests_the_truth_level() {
    let dir = Scratch::new("robust-level");
    let run = RobustRun::new(&dir, 3);
    // Seed 1: sample 2 needs the main rotor reversed, sample 1 more than full duty.
    let duty: f64 = run.get(2, "level_duty").parse().unwrap();
    assert!((-1.0..0.0).contains(&duty), "{duty}");
    let cfg = robust_sample_config(&dir, 2);
    let pitch = open_loop_pitch(&dir, &cfg, duty, &format!("0,0,0,0,0,{duty}"));
    let drift = pitch.iter().fold(0.0_f64, |m, a| m.max(a.abs()));
    assert!(drift < 0.01, "sample 2 drifts {drift} rad from level");
    assert_eq!(run.get(1, "level_duty"), "");
    let cfg = robust_sample_config(&dir, 1);
    // Where the beam settles under a constant duty: the mean of the last 10 s.
    let settled = |duty: f64| {
        let pitch = open_loop_pitch(&dir, &cfg, duty, &format!("0,0,0,0,0,{duty}"));
        let tail = &pitch[pitch.len() - 1000..];
        tail.iter().sum::<f64>() / tail.len() as f64
    };
    // No duty in [-1, 1] rests it: it settles above level even under full reverse duty (a
    // tail-heavy beam) or below even under full duty.
    let (reversed, full) = (settled(-1.0), settled(1.0));
    assert!(
        reversed > 0.0 || full < 0.0,
        "sample 1 settles at {reversed} and {full}"
    );
    // The JSON's bands count every sample once.
    let bands = run.printed["feasible"]["by_level_duty"].as_array().unwrap();
    let counted: u64 = bands.iter().map(|b| b["samples"].as_u64().unwrap()).sum();
    assert_eq!(counted, 3);
    // The nominal model's own, beside them (the spec's U_v ~ 0.80 holds the beam level).
    let nominal = run.printed["feasible"]["nominal_level_duty"]
        .as_f64()
        .unwrap();
    assert!((0.78..0.83).contains(&nominal), "{nominal}");
}

/// `trms robust` tells the truths its physics probes cannot keep within the stops from those
/// a controller is to blame for, and counts the feasible ones apart. Checked here against
/// `trms sim --open-loop`: full main duty against the swing from the first tick (tail off)
/// keeps a "main-rotor" sample inside and leaves +-1.2 rad on the others.
#[test]
fn robust_tells_what_physics_forbids_from_what_the_law_failed() {
    let dir = Scratch::new("robust-reach");
    let run = RobustRun::new(&dir, 5);
    let flag = |i: usize, name: &str| run.get(i, name).parse::<bool>().unwrap();
    // The extremes of sample i's pitch under full main duty up and down, from the start.
    let extremes = |i: usize| -> (f64, f64) {
        let cfg = robust_sample_config(&dir, i);
        let run = |duty: f64| open_loop_pitch(&dir, &cfg, duty, "0,-0.5,0,0,0,0");
        let lowest = run(1.0).into_iter().fold(f64::MAX, f64::min);
        let highest = run(-1.0).into_iter().fold(f64::MIN, f64::max);
        (lowest, highest)
    };
    // Seed 1: sample 2 is kept inside by the main rotor, sample 3 only with a tail kick,
    // sample 4 by nothing.
    assert_eq!(
        [2, 3, 4].map(|i| run.get(i, "reach")),
        ["main-rotor", "tail-kick", "beyond"]
    );
    let (lo, hi) = extremes(2);
    assert!(lo >= -1.2 && hi <= 1.2, "sample 2: {lo} {hi}");
    for i in [3, 4] {
        let (lo, hi) = extremes(i);
        assert!(lo < -1.2 || hi > 1.2, "sample {i}: {lo} {hi}");
    }
    // This truth beyond the probes' reach is not bounded by the law either.
    assert!(!flag(4, "bounded"));
    let feasible: Vec<usize> = (0..5)
        .filter(|&i| run.get(i, "reach") != "beyond" && flag(i, "holds_reference"))
        .collect();
    let got = run.printed["feasible"]["fraction"].as_f64().unwrap();
    assert!((got - feasible.len() as f64 / 5.0).abs() < 1e-12, "{got}");
    // The feasible samples' error indices, from the same rows.
    let square = |i: usize| -> f64 {
        ["law_square_h", "law_square_v"]
            .map(|c| run.get(i, c).parse::<f64>().unwrap())
            .iter()
            .sum()
    };
    let worst = feasible.iter().map(|&i| square(i)).fold(f64::MIN, f64::max);
    let max = run.printed["feasible"]["sum"]["square"]["max"]
        .as_f64()
        .unwrap();
    assert!((max - worst).abs() < 1e-3, "{max} {worst}");
}
