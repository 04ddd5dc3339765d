//! `cspr config --print`: the resolved config as TOML, every field, parsing back to the same
//! config; bad input exits 2 naming the field and prints nothing.
use cspr::config::Config;
use std::process::Command;

fn print(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cspr")).args(["config", "--print"]).args(args).output().unwrap()
}

/// Every key path of a TOML table, `section.field`.
fn keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in t {
        let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(sub) => keys(sub, &path, out),
            _ => out.push(path),
        }
    }
}

#[test]
fn the_printed_config_parses_back_to_the_resolved_one() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let sets = ["train.total_env_steps=12345", "task.integrator=euler", "sac.actor_hidden=[64, 32]", "sac.target_entropy=-1.5"];
    let cases: Vec<(Vec<&str>, Config)> = vec![
        (vec![], Config::embedded_default().unwrap()),
        (vec!["--config", "configs/paper-r3.toml"], Config::from_file(&root.join("configs/paper-r3.toml")).unwrap()),
        (
            sets.iter().flat_map(|s| ["--set", s]).collect(),
            Config::embedded_default().unwrap().with_overrides(&sets.map(String::from), "test").unwrap(),
        ),
    ];
    for (args, want) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_cspr")).current_dir(root).args(["config", "--print"]).args(&args).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8(out.stdout).unwrap();
        let back = Config::from_toml(&text, "printed").unwrap_or_else(|e| panic!("{args:?}: {e}\n{text}"));
        assert_eq!(back, want, "{args:?}: the printed config is not the resolved one");
        // Every field is written: the keys are those of the full config.
        let mut printed = Vec::new();
        keys(&toml::from_str(&text).unwrap(), "", &mut printed);
        let mut full = Vec::new();
        keys(&toml::Table::try_from(Config::default()).unwrap(), "", &mut full);
        let missing: Vec<_> = full.iter().filter(|k| !printed.contains(k)).collect();
        assert!(missing.is_empty(), "{args:?}: fields not printed: {missing:?}");
    }
    // The overrides reach the text (not only the parsed value).
    let text = String::from_utf8(print(&["--set", "train.total_env_steps=12345"]).stdout).unwrap();
    assert!(text.contains("total_env_steps = 12345"), "{text}");
}

#[test]
fn bad_input_exits_2_names_the_field_and_prints_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[train]\nnum_envz = 4\n").unwrap();
    let bad_s = bad.display().to_string();
    for (args, names) in [
        (vec!["--set", "train.bogus=1"], vec!["train.bogus"]),
        (vec!["--set", "task.dt=-0.1"], vec!["task.dt"]),
        (vec!["--set", "nokeyvalue"], vec!["nokeyvalue"]),
        (vec!["--config", bad_s.as_str()], vec!["num_envz", "bad.toml"]),
        (vec!["--config", "/nonexistent/cspr.toml"], vec!["/nonexistent/cspr.toml"]),
    ] {
        let out = print(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(out.stdout.is_empty(), "{args:?}: printed something");
        for n in names {
            assert!(err.contains(n), "{args:?}: the message names {n}: {err}");
        }
    }
    let before: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(before.len(), 1, "nothing written beside the input");
    // Without --print there is nothing to do: exit 2, not a silent success.
    let out = Command::new(env!("CARGO_BIN_EXE_cspr")).arg("config").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}
