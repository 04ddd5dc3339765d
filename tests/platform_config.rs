//! Rigid-platform configs: the shipped ones write every platform field and round-trip; bad
//! platforms (non-positive inertia, attachments that do not match the anchors, a structure matrix
//! rank-deficient everywhere in the start box, an unknown or unbuilt cable model) are refused
//! naming the field, and `cspr train` on them exits 2 with nothing written; the gpu backend is
//! accepted (env/gpu_platform).
use cspr::config::Config;
use std::process::Command;

fn path(name: &str) -> String {
    format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR"))
}

const SHIPPED: [&str; 4] = ["platform-kntu-planar.toml", "platform-ipanema2.toml", "platform-kntu-planar-elastic.toml", "platform-ipanema2-elastic.toml"];

/// `name`'s text with its first line `key = ...` replaced by `line` (a multi-line array's
/// continuation lines dropped with it).
fn with_line(name: &str, key: &str, line: &str) -> String {
    let text = std::fs::read_to_string(path(name)).unwrap();
    let (mut out, mut done, mut skipping) = (Vec::new(), false, false);
    for l in text.lines() {
        if skipping {
            skipping = !l.trim_start().starts_with(']');
            continue;
        }
        if !done && l.trim_start().starts_with(&format!("{key} =")) {
            done = true;
            skipping = l.split('#').next().unwrap().trim_end().ends_with('[');
            out.push(line.to_string());
        } else {
            out.push(l.to_string());
        }
    }
    assert!(done, "{name} has no `{key} =` line");
    out.join("\n")
}

#[test]
fn shipped_platforms_write_every_platform_field_and_round_trip() {
    for name in SHIPPED {
        let cfg = Config::from_file(std::path::Path::new(&path(name))).unwrap();
        assert!(cfg.robot.is_platform() && !cfg.robot.is_planar_two_cable());
        let table: toml::Table = toml::from_str(&std::fs::read_to_string(path(name)).unwrap()).unwrap();
        for key in ["attachments", "inertia", "cable"] {
            assert!(table["robot"].as_table().unwrap().contains_key(key), "{name}: robot.{key} not written");
        }
        if cfg.robot.cable == cspr::config::CableModel::Elastic {
            let written = toml::Value::try_from(cfg.robot.elastic.as_ref().expect("[robot.elastic] written")).unwrap();
            for key in written.as_table().unwrap().keys() {
                assert!(table["robot"]["elastic"].as_table().unwrap().contains_key(key), "{name}: robot.elastic.{key} not written");
            }
        }
        let written = toml::Value::try_from(&cfg.platform).unwrap();
        for key in written.as_table().unwrap().keys() {
            assert!(table["platform"].as_table().unwrap().contains_key(key), "{name}: platform.{key} not written");
        }
        let back = Config::from_toml(&cfg.to_toml(), "round trip").unwrap();
        assert_eq!(back, cfg, "{name}");
    }
    // The point-mass configs do not carry the platform's fields (the default is a point mass).
    let text = Config::default().to_toml();
    assert!(!text.contains("attachments") && !text.contains("[platform]"), "{text}");
}

fn refused(text: &str) -> String {
    match Config::from_toml(text, "test") {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_platforms_are_refused_naming_the_field() {
    let cases = [
        ("platform-ipanema2.toml", "inertia", "inertia = [1.0, 0.0, 1.0]", "robot.inertia"),
        ("platform-ipanema2.toml", "inertia", "inertia = [1.0, 1.0, 1.0, 2.0, 0.0, 0.0]", "positive definite"),
        ("platform-kntu-planar.toml", "inertia", "inertia = [-0.1]", "robot.inertia"),
        ("platform-kntu-planar.toml", "inertia", "inertia = [0.1, 0.1, 0.1]", "robot.inertia"),
        ("platform-kntu-planar.toml", "attachments", "attachments = [[0.0, -0.15], [0.0, 0.15]]", "robot.attachments"),
        ("platform-kntu-planar.toml", "attachments", "attachments = [[0.0, -0.15], [0.0, -0.15], [0.0, 0.15], [0.0, 0.15, 0.0]]", "robot.attachments"),
        // Every cable on the centre: no torque about the normal anywhere (rank 2 of 3).
        ("platform-kntu-planar.toml", "attachments", "attachments = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]", "robot.attachments"),
        // All on one point off the centre: still rank 3 of 6 in space.
        ("platform-ipanema2.toml", "attachments", "attachments = [[0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]", "robot.attachments"),
        ("platform-ipanema2.toml", "cable", "cable = \"rubber\"", "cable"),
        // Elastic cables: bad parameters name their field; a stiffness its step cannot integrate
        // names the sub-step count that would (2 at EA = 1e6 N, dt = 5 ms, RK4).
        ("platform-ipanema2-elastic.toml", "ea", "ea = -1.0", "robot.elastic.ea"),
        ("platform-ipanema2-elastic.toml", "ea", "ea = [1.0e5, 1.0e5]", "robot.elastic.ea"),
        ("platform-ipanema2-elastic.toml", "damping", "damping = -5.0", "robot.elastic.damping"),
        ("platform-ipanema2-elastic.toml", "winch_speed_max", "winch_speed_max = 0.0", "robot.elastic.winch_speed_max"),
        ("platform-ipanema2-elastic.toml", "substeps", "substeps = 0", "robot.elastic.substeps"),
        ("platform-ipanema2-elastic.toml", "ea", "ea = 1.0e6", "set `robot.elastic.substeps` = 2"),
        ("platform-kntu-planar-elastic.toml", "ea", "ea = 1.0e6", "robot.elastic.substeps"),
        ("platform-ipanema2-elastic.toml", "substeps", "sub_steps = 2", "sub_steps"),
        // The elastic section on an ideal-cable robot is refused, not ignored.
        ("platform-ipanema2-elastic.toml", "cable", "cable = \"ideal\"", "robot.elastic"),
        ("platform-ipanema2.toml", "action", "action = \"pd_accel_residual\"", "task.action"),
        // APG's exact Jacobians cover point masses only.
        ("platform-ipanema2.toml", "algorithm", "algorithm = \"apg\"", "train.algorithm"),
        ("platform-ipanema2.toml", "orientation_tolerance_deg", "orientation_tolerance_deg = 0.0", "platform.orientation_tolerance_deg"),
        ("platform-ipanema2.toml", "pd_saturation", "pd_saturation = \"scaling\"", "pd_saturation"),
        ("platform-kntu-planar.toml", "pd_bisections", "pd_bisections = 0", "platform.pd_bisections"),
        ("platform-kntu-planar.toml", "pd_bisections", "pd_bisections = 31", "platform.pd_bisections"),
        ("platform-kntu-planar.toml", "pd_bisections", "pd_bisections = -3", "pd_bisections"),
    ];
    for (name, key, line, field) in cases {
        let msg = refused(&with_line(name, key, line));
        assert!(msg.contains(field), "{name} with `{line}`: the message does not name {field}: {msg}");
    }
    // Rank-deficient attachments are accepted where some pose in the start box has full rank.
    assert!(Config::from_file(std::path::Path::new(&path("platform-kntu-planar.toml"))).is_ok());
    // A point mass with an inertia, or a [platform] section, is refused.
    let point = std::fs::read_to_string(path("spatial-8cable.toml")).unwrap();
    let msg = refused(&point.replace("mass = 0.5", "mass = 0.5\ninertia = [1.0, 1.0, 1.0]"));
    assert!(msg.contains("robot.inertia"), "{msg}");
    // Elastic cables are built for platforms only: a point mass with them is refused.
    let msg = refused(&point.replace("mass = 0.5", "mass = 0.5\ncable = \"elastic\""));
    assert!(msg.contains("robot.cable"), "{msg}");
    let msg = refused(&format!("{point}\n[platform]\norientation_tolerance_deg = 0.5\n"));
    assert!(msg.contains("platform"), "{msg}");
    // [randomize] perturbs point masses only: a platform with it is refused, not run nominal.
    let plat = std::fs::read_to_string(path("platform-ipanema2.toml")).unwrap();
    let msg = refused(&format!("{plat}\n[randomize]\nmass_scale = {{ dist = \"uniform\", spread = 0.2 }}\n"));
    assert!(msg.contains("[randomize]"), "{msg}");
}

#[test]
fn train_on_a_bad_platform_exits_2_and_writes_nothing() {
    let dir = std::env::temp_dir().join(format!("cspr-platform-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, with_line("platform-ipanema2.toml", "inertia", "inertia = [0.0, 1.0, 1.0]")).unwrap();
    let run = dir.join("run");
    let out = Command::new(env!("CARGO_BIN_EXE_cspr")).args(["train", "--config"]).arg(&bad).arg("--out").arg(&run).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("robot.inertia"), "{err}");
    assert!(!run.exists(), "the run directory was written");
    // `--set` reaches into the platform section (at its defaults, so not written out) and a bad
    // value there exits 2 naming the field; a good one runs.
    for (set, code, named) in [("platform.pd_saturation=bisection", 0, ""), ("platform.pd_bisections=0", 2, "platform.pd_bisections"), ("platform.pd_saturation=scaling", 2, "pd_saturation")] {
        let out = Command::new(env!("CARGO_BIN_EXE_cspr")).args(["eval", "--controller", "pd", "--episodes", "1", "--config", &path("platform-kntu-planar.toml"), "--set", set]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "--set {set}: {err}");
        assert!(err.contains(named), "--set {set}: {err}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
