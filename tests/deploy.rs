//! The systemd deployment (deploy/): units verify clean and stay within their exposure
//! targets, the install script builds the documented tree into a prefix (idempotently, and
//! not at all with --dry-run), uninstall removes it, and the units' policy agrees with the
//! stack's own configuration.

use std::path::{Path, PathBuf};
use std::process::Command;
use trms_system_tests::{bin, Scratch};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repository root")
        .to_path_buf()
}

fn sh(cmd: &mut Command) -> (bool, String) {
    let o = cmd.output().expect("run command");
    let mut s = String::from_utf8_lossy(&o.stdout).into_owned();
    s.push_str(&String::from_utf8_lossy(&o.stderr));
    (o.status.success(), s)
}

/// systemd-analyze, installed from Debian's packages if this machine lacks it.
fn ensure_systemd_tools() {
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok()
    {
        return;
    }
    let (ok, out) = sh(&mut Command::new(repo().join("deploy/test-deps.sh")));
    assert!(ok, "cannot install systemd-analyze: {out}");
}

const UNITS: [&str; 6] = [
    "trms.target",
    "trms-plant.service",
    "trms-observer.service",
    "trms-controller.service",
    "trms-logger.service",
    "trms-bridge.service",
];
const SERVICES: [&str; 4] = ["plant", "observer", "controller", "logger"];

/// Installs into a fresh prefix with the binaries of this build.
fn install(prefix: &Path, extra: &[&str]) -> (bool, String) {
    let bins = bin("trms");
    let bindir = bins.parent().unwrap();
    sh(Command::new(repo().join("deploy/install.sh"))
        .arg("--prefix")
        .arg(prefix)
        .arg("--bin-dir")
        .arg(bindir)
        .args(extra))
}

#[test]
fn install_builds_the_documented_tree_idempotently() {
    let s = Scratch::new("deploy-install");
    let root = s.path("root");
    let (ok, out) = install(&root, &[]);
    assert!(ok, "{out}");
    for f in [
        "usr/local/bin/trms",
        "usr/local/bin/trms-plant",
        "usr/local/bin/trms-observer",
        "usr/local/bin/trms-controller",
        "usr/local/bin/trms-logger",
        "usr/local/bin/trms-bridge",
        "etc/trms/stack.toml",
        "etc/trms/iceoryx2.toml",
        "etc/trms/trms.env",
        "usr/lib/tmpfiles.d/trms.conf",
        "usr/lib/sysusers.d/trms.conf",
        "usr/local/share/doc/trms/deploy/README.md",
    ] {
        assert!(root.join(f).is_file(), "{f} not installed:\n{out}");
    }
    for u in UNITS {
        assert!(root.join("etc/systemd/system").join(u).is_file(), "{u}");
    }
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(root.join("usr/local/bin/trms-plant"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o755);
    if Command::new("systemd-sysusers")
        .arg("--version")
        .output()
        .is_ok()
    {
        let passwd = std::fs::read_to_string(root.join("etc/passwd")).expect("etc/passwd");
        assert!(passwd.lines().any(|l| l.starts_with("trms:")), "{passwd}");
        assert!(
            root.join("run/trms/iceoryx2").is_dir(),
            "tmpfiles did not run"
        );
        assert!(root.join("var/lib/trms/run").is_dir());
    }
    // Again: nothing to do.
    let (ok, again) = install(&root, &[]);
    assert!(ok, "{again}");
    assert!(
        !again.contains("installed "),
        "second run reinstalled:\n{again}"
    );
    // An edited config is kept; the new default goes beside it.
    let env = root.join("etc/trms/trms.env");
    std::fs::write(&env, "TRMS_SCENARIO=square\n").unwrap();
    let (ok, out) = install(&root, &[]);
    assert!(ok, "{out}");
    assert_eq!(
        std::fs::read_to_string(&env).unwrap(),
        "TRMS_SCENARIO=square\n"
    );
    assert!(root.join("etc/trms/trms.env.dist").is_file());

    // Uninstall keeps configuration and logs; --purge removes them.
    let un = |extra: &[&str]| {
        sh(Command::new(repo().join("deploy/uninstall.sh"))
            .arg("--prefix")
            .arg(&root)
            .args(extra))
    };
    let (ok, out) = un(&[]);
    assert!(ok, "{out}");
    assert!(!root.join("usr/local/bin/trms-plant").exists());
    assert!(!root.join("etc/systemd/system/trms.target").exists());
    assert!(
        root.join("etc/trms/stack.toml").exists(),
        "config must be kept"
    );
    let (ok, out) = un(&["--purge"]);
    assert!(ok, "{out}");
    assert!(!root.join("etc/trms").exists());
}

#[test]
fn dry_run_changes_nothing() {
    let s = Scratch::new("deploy-dry");
    let root = s.path("root");
    let (ok, out) = install(&root, &["--dry-run"]);
    assert!(ok, "{out}");
    assert!(out.contains("would run: install"), "{out}");
    // It changed nothing, so it must not say it did.
    assert!(
        !out.contains("installed "),
        "dry run claims to install:\n{out}"
    );
    assert!(!root.exists(), "dry run created {}", root.display());
    let (ok, out) = sh(Command::new(repo().join("deploy/install.sh")).arg("--bogus"));
    assert!(!ok && out.contains("unknown option --bogus"), "{out}");
}

#[test]
fn units_verify_clean_and_stay_within_their_exposure_targets() {
    ensure_systemd_tools();
    let s = Scratch::new("deploy-verify");
    let root = s.path("root");
    let (ok, out) = install(&root, &[]);
    assert!(ok, "{out}");
    // verify resolves dependencies (sysinit.target, ...) inside the root: give it the
    // host's own units.
    let sys = root.join("usr/lib/systemd");
    std::fs::create_dir_all(&sys).unwrap();
    let (ok, out) = sh(Command::new("cp")
        .arg("-a")
        .arg("/usr/lib/systemd/system")
        .arg(&sys));
    assert!(ok, "{out}");
    let units: Vec<PathBuf> = UNITS
        .iter()
        .map(|u| root.join("etc/systemd/system").join(u))
        .collect();
    let (ok, out) = sh(Command::new("systemd-analyze")
        .arg("verify")
        .arg(format!("--root={}", root.display()))
        .arg("--man=no")
        .args(&units));
    assert!(
        ok && out.trim().is_empty(),
        "systemd-analyze verify:\n{out}"
    );

    let mut figures = Vec::new();
    for svc in SERVICES {
        let (ok, out) = sh(Command::new("systemd-analyze")
            .args(["security", "--offline=true", "--no-pager"])
            .arg(format!("--root={}", root.display()))
            .arg(format!("trms-{svc}.service")));
        assert!(ok, "{out}");
        let level: f64 = out
            .lines()
            .find_map(|l| l.split("Overall exposure level for ").nth(1))
            .and_then(|l| l.split(':').nth(1))
            .and_then(|l| l.split_whitespace().next())
            .and_then(|x| x.parse().ok())
            .unwrap_or_else(|| panic!("no exposure level in:\n{out}"));
        let target = if svc == "plant" { 4.0 } else { 3.0 };
        assert!(
            level <= target,
            "trms-{svc}: exposure {level} > {target}\n{out}"
        );
        figures.push(format!("trms-{svc} {level}"));
    }
    println!(
        "systemd-analyze security --offline=true: {}",
        figures.join(", ")
    );
}

fn unit(name: &str) -> String {
    std::fs::read_to_string(repo().join("deploy/systemd").join(name)).expect("unit file")
}

fn value<'a>(text: &'a str, key: &str) -> &'a str {
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("{key}= missing"))
}

#[test]
fn units_apply_the_stacks_supervision_policy_and_share_one_sandbox() {
    let d = trms_contract::stack::StackSection::default().supervision;
    let hardening = |t: &str| -> String {
        t.lines()
            .skip_while(|l| !l.starts_with("# --- identity"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    let first = hardening(&unit("trms-plant.service"));
    assert!(first.contains("RemoveIPC=no") && first.contains("PrivateNetwork=yes"));
    for svc in SERVICES {
        let t = unit(&format!("trms-{svc}.service"));
        assert_eq!(value(&t, "Type"), "notify", "{svc}");
        assert_eq!(value(&t, "Restart"), "on-failure", "{svc}");
        assert_eq!(
            value(&t, "RestartPreventExitStatus"),
            "2",
            "{svc}: config errors"
        );
        assert_eq!(
            value(&t, "StartLimitBurst"),
            d.max_restarts.to_string(),
            "{svc}"
        );
        assert_eq!(
            value(&t, "StartLimitIntervalSec"),
            d.window_s.to_string(),
            "{svc}"
        );
        assert_eq!(
            value(&t, "RestartSec"),
            format!("{}ms", d.backoff_ms),
            "{svc}"
        );
        assert_eq!(value(&t, "PartOf"), "trms.target", "{svc}");
        assert!(value(&t, "WatchdogSec").ends_with('s'));
        if svc != "plant" {
            assert_eq!(
                value(&t, "After"),
                "trms-plant.service",
                "{svc} must start after the plant"
            );
        }
        assert_eq!(
            hardening(&t),
            first,
            "trms-{svc}: sandbox differs from the plant's"
        );
    }
    let target = unit("trms.target");
    for svc in SERVICES {
        assert!(value(&target, "Wants").contains(&format!("trms-{svc}.service")));
    }
}

#[test]
fn the_bridge_is_wanted_by_the_stack_never_required_and_may_use_the_network() {
    let b = unit("trms-bridge.service");
    let target = unit("trms.target");
    assert_eq!(value(&b, "WantedBy"), "trms.target");
    assert_eq!(value(&b, "PartOf"), "trms.target");
    assert!(
        !target.contains("trms-bridge"),
        "trms.target must not pull the bridge in: it is enabled on its own"
    );
    for u in ["plant", "observer", "controller", "logger"] {
        let t = unit(&format!("trms-{u}.service"));
        assert!(
            !t.contains("trms-bridge"),
            "trms-{u} must not depend on the bridge"
        );
    }
    assert!(
        !b.lines().any(|l| l.trim() == "PrivateNetwork=yes")
            && value(&b, "RestrictAddressFamilies").contains("AF_INET")
    );
    assert_eq!(value(&b, "Restart"), "on-failure");
    assert_eq!(value(&b, "RestartPreventExitStatus"), "2");
}

#[test]
fn shipped_configuration_loads_and_puts_iceoryx2_under_run() {
    let etc = repo().join("deploy/etc/trms");
    let ice = etc.join("iceoryx2.toml");
    let text = std::fs::read_to_string(etc.join("stack.toml")).unwrap();
    // As installed, the stack names /etc/trms/iceoryx2.toml: point it at the shipped copy.
    let text = text.replace("/etc/trms/iceoryx2.toml", ice.to_str().unwrap());
    let cfg = trms_contract::stack::StackConfig::from_toml_str(&text).expect("stack.toml");
    cfg.validate().expect("stack.toml validates");
    assert!(cfg.stack.log_dir.starts_with("/var/lib/trms"));
    assert!(
        cfg.stack.rt_priority > 0 && cfg.stack.rt_priority < 90,
        "within LimitRTPRIO=90"
    );
    let ice = cfg.iceoryx().expect("iceoryx2 config");
    assert!(ice.global.root_path().to_string().starts_with("/run/trms/"));
    assert_eq!(ice.global.prefix.to_string(), cfg.stack.iceoryx_prefix);
    // Every key of the defaults is spelled out in the shipped file (it is the lab's reference).
    let defaults = trms_contract::stack::StackConfig::default().to_toml_string();
    let shipped = std::fs::read_to_string(etc.join("stack.toml")).unwrap();
    for l in defaults.lines() {
        if let Some((k, _)) = l.split_once(" = ") {
            assert!(
                shipped.lines().any(|s| s.starts_with(&format!("{k} = "))),
                "deploy/etc/trms/stack.toml lacks `{k}` (regenerate from `trms config --stack`)"
            );
        } else if l.starts_with('[') {
            assert!(shipped.lines().any(|s| s == l), "section {l} missing");
        }
    }
    let env = std::fs::read_to_string(etc.join("trms.env")).unwrap();
    for k in ["TRMS_SCENARIO", "TRMS_CONTROLLER", "TRMS_DURATION"] {
        assert!(env.contains(&format!("{k}=")), "{k}");
    }
}
