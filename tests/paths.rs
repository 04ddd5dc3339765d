//! Paths (`task.reference`, `[path]`, `env/reference.rs`): the generators against their closed
//! forms and their own finite differences, the spline through its knots with continuous
//! velocity and acceleration, the waypoint cursor, the cpu env's observation and error on a
//! path, snapshot and restore of a drawn path, the PD's feed-forward, bad input, and the
//! evaluation's tracking columns and waypoint arrivals against the env's own cursor (the gpu
//! backend's paths: tests/gpu_paths.rs).
use cspr::config::{Config, PathKind};
use cspr::env::reference::{plane_basis, Cursor, Path, PathSpec, RefPoint, Spline, V3};
use cspr::env::robot::{self, Robot};
use cspr::env::{BatchedEnv, Input, RobotEnv};
use std::process::Command;

fn config(name: &str) -> Config {
    let path = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs")).join(format!("{name}.toml"));
    Config::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn with_path(name: &str, kind: &str, sets: &[&str]) -> Config {
    let mut all = vec![format!("task.reference=\"{kind}\"")];
    all.extend(sets.iter().map(|s| s.to_string()));
    config(name).with_overrides(&all, "test").unwrap_or_else(|e| panic!("{e}"))
}

fn spec(cfg: &Config) -> PathSpec {
    PathSpec::from_config(cfg).unwrap().expect("a path")
}

/// Central differences of p and v against v and a, at several times.
fn assert_derivatives(path: &Path, times: &[f64], tol: f64, what: &str) {
    let h = 1e-5;
    let c = Cursor::default();
    for &t in times {
        let (lo, mid, hi): (RefPoint, RefPoint, RefPoint) = (path.at(t - h, &c), path.at(t, &c), path.at(t + h, &c));
        let dv = (hi.p - lo.p) / (2.0 * h);
        let da = (hi.v - lo.v) / (2.0 * h);
        assert!((dv - mid.v).norm() < tol * (1.0 + mid.v.norm()), "{what} t = {t}: dp/dt {dv:?} vs v {:?}", mid.v);
        assert!((da - mid.a).norm() < tol * (1.0 + mid.a.norm()), "{what} t = {t}: dv/dt {da:?} vs a {:?}", mid.a);
    }
}

#[test]
fn circle_helix_and_figure8_match_their_closed_forms() {
    let times: Vec<f64> = (0..40).map(|k| 0.137 * k as f64 + 0.01).collect();
    for normal in ["[1.0, 0.0, 0.0]", "[0.3, -1.0, 0.5]"] {
        let n = format!("path.normal={normal}");
        let cfg = with_path("spatial-4cable", "circle", &[&n, "path.radius=0.2", "path.speed=0.4", "path.centre=[0.6, 0.05, -0.1]"]);
        let s = spec(&cfg);
        let path = s.episode_path(0, 0, 0, V3::zeros());
        let (_, _, nn) = plane_basis(&cfg.path.normal, 3);
        let c = V3::new(0.6, 0.05, -0.1);
        for &t in &times {
            let q = path.at(t, &Cursor::default());
            assert!(((q.p - c).norm() - 0.2).abs() < 1e-12, "|p - c| = r");
            assert!((q.p - c).dot(&nn).abs() < 1e-12, "in the plane");
            assert!((q.v.norm() - 0.4).abs() < 1e-12, "|v| = speed");
            assert!((q.a.norm() - 0.4 * 0.4 / 0.2).abs() < 1e-12, "|a| = v^2 / r");
        }
        assert_derivatives(&path, &times, 1e-6, "circle");
        let cfg = with_path("spatial-4cable", "helix", &[&n, "path.radius=0.2", "path.speed=0.4", "path.pitch=0.05", "path.centre=[0.6, 0.0, 0.0]"]);
        let path = spec(&cfg).episode_path(0, 0, 0, V3::zeros());
        for &t in &times {
            let q = path.at(t, &Cursor::default());
            let along = (q.p - V3::new(0.6, 0.0, 0.0)).dot(&nn);
            // Rise = pitch x revolutions = pitch (speed / r) t / (2 pi).
            assert!((along - 0.05 * 2.0 * t / std::f64::consts::TAU).abs() < 1e-12, "helix rise");
        }
        assert_derivatives(&path, &times, 1e-6, "helix");
        let cfg = with_path("spatial-4cable", "figure8", &[&n, "path.size=0.25", "path.speed=0.5"]);
        let path = spec(&cfg).episode_path(0, 0, 0, V3::zeros());
        // Returns through its centre twice a period (th = 0, pi) and reaches +-size along u.
        let c0 = path.at(0.0, &Cursor::default()).p;
        let period = std::f64::consts::TAU * 0.25 / 0.5;
        assert!((path.at(period / 2.0, &Cursor::default()).p - c0).norm() < 1e-12);
        assert!(((path.at(period / 4.0, &Cursor::default()).p - c0).norm() - 0.25).abs() < 1e-12);
        assert_derivatives(&path, &times, 1e-6, "figure8");
    }
}

#[test]
fn spline_passes_through_its_knots_with_continuous_velocity_and_acceleration() {
    let t = vec![0.0, 0.7, 1.1, 2.0, 3.5, 3.9];
    let p: Vec<V3> = t.iter().map(|&x: &f64| V3::new(0.6 + 0.1 * x.sin(), 0.2 * (1.3 * x).cos(), 0.05 * x)).collect();
    let s = Spline::new(t.clone(), p.clone());
    for (ti, pi) in t.iter().zip(&p) {
        assert!((s.at(*ti).p - pi).norm() < 1e-12, "through the knot at t = {ti}");
    }
    let h = 1e-7;
    for &ti in &t[1..t.len() - 1] {
        let (l, r) = (s.at(ti - h), s.at(ti + h));
        assert!((l.v - r.v).norm() < 1e-5, "velocity continuous at {ti}: {:?} {:?}", l.v, r.v);
        assert!((l.a - r.a).norm() < 1e-4, "acceleration continuous at {ti}");
    }
    // Natural ends: no acceleration at the first and last knot; held outside.
    assert!(s.at(t[0] + 1e-9).a.norm() < 1e-6 && s.at(t[5] - 1e-9).a.norm() < 1e-6);
    assert_eq!(s.at(-1.0), RefPoint::at_rest(p[0]));
    assert_eq!(s.at(10.0), RefPoint::at_rest(p[5]));
    let times: Vec<f64> = (0..50).map(|k| 0.0771 * k as f64 + 0.003).filter(|x| !t.iter().any(|k| (k - x).abs() < 1e-4)).collect();
    assert_derivatives(&Path::Spline(s), &times, 1e-5, "spline");
}

#[test]
fn waypoints_advance_when_reached_or_held_long_enough() {
    let pts = vec![V3::new(0.5, 0.0, 0.0), V3::new(0.6, 0.1, 0.0), V3::new(0.7, 0.0, 0.1)];
    let path = Path::Waypoints { points: pts.clone(), tolerance: 0.001, hold_steps: 3 };
    let mut c = Cursor::default();
    path.advance_cursor(V3::new(0.5, 0.0, 0.002), &mut c);
    assert_eq!(c.index, 0, "2 mm away: not reached");
    path.advance_cursor(V3::new(0.5, 0.0, 0.0005), &mut c);
    assert_eq!((c.index, c.held), (1, 0), "within 1 mm: the next");
    assert_eq!(path.at(0.0, &c).p, pts[1]);
    for _ in 0..3 {
        path.advance_cursor(V3::zeros(), &mut c);
    }
    assert_eq!(c.index, 2, "held 3 steps: the next");
    for _ in 0..10 {
        path.advance_cursor(pts[2], &mut c);
    }
    assert_eq!(c.index, 2, "the last one stays");
}

#[test]
fn the_cpu_env_observes_and_scores_the_reference() {
    let cfg = with_path("spatial-4cable", "circle", &[]);
    let mut env = RobotEnv::new(&cfg, 2).unwrap();
    assert_eq!(env.obs_dim(), 15, "4d + the reference's velocity");
    let obs = env.reset(3).unwrap();
    let path = env.paths()[0].clone();
    let q0 = path.at(0.0, &Cursor::default());
    for k in 0..3 {
        assert!((obs[12 + k] as f64 - q0.v[k]).abs() < 1e-6, "v_ref at the end of the observation");
    }
    assert!((env.states()[0].p - q0.p).norm() < 1e-12, "starts on the path");
    let out = env.step(Input::Actions(&[0.0; 8])).unwrap().clone();
    let q1 = path.at(cfg.task.dt, &Cursor::default());
    let e = (env.states()[0].p - q1.p).norm();
    assert!((out.error[0] as f64 - e).abs() < 1e-6, "the error is to the reference at the new time");
    // The point task keeps its 4d layout.
    assert_eq!(RobotEnv::new(&config("spatial-4cable"), 1).unwrap().obs_dim(), 12);
}

#[test]
fn a_drawn_path_resumes_from_a_snapshot_bit_for_bit() {
    let cfg = with_path(
        "spatial-4cable",
        "circle",
        &["path.random=true", "path.radius_range=[0.05, 0.1]", "path.speed_range=[0.2, 0.4]", "task.target_box={ x = [0.5, 0.8], y = [-0.2, 0.2], z = [-0.2, 0.2] }", "task.episode_steps=50"],
    );
    let mut a = RobotEnv::new(&cfg, 3).unwrap();
    a.reset(11).unwrap();
    // Drawn: the environments' paths differ.
    assert_ne!(a.paths()[0], a.paths()[1]);
    let act: Vec<f32> = (0..12).map(|i| 0.1 * (i as f32 - 6.0) / 6.0).collect();
    for _ in 0..70 {
        a.step(Input::Actions(&act)).unwrap();
    }
    let snap = a.snapshot().unwrap();
    let mut b = RobotEnv::new(&cfg, 3).unwrap();
    b.restore(&snap).unwrap();
    for _ in 0..60 {
        let oa = a.step(Input::Actions(&act)).unwrap().clone();
        let ob = b.step(Input::Actions(&act)).unwrap().clone();
        assert_eq!(oa.obs, ob.obs);
        assert_eq!(oa.reward, ob.reward);
    }
}

/// RMS distance to a 0.3 m circle at 0.5 m/s after 1 s under the computed-tension PD, with or
/// without the reference's acceleration as feed-forward.
fn pd_rms_on_circle(feed_forward: bool) -> f64 {
    let cfg = with_path("spatial-4cable", "circle", &["path.radius=0.3", "path.speed=0.5"]);
    let r = Robot::from_config(&cfg).unwrap();
    let path = spec(&cfg).episode_path(0, 0, 0, V3::zeros());
    let c = Cursor::default();
    let set = |s: &mut robot::RState| {
        let q = path.at(s.step as f64 * r.base.dt, &c);
        (s.target, s.target_v, s.target_a) = (q.p, q.v, if feed_forward { q.a } else { V3::zeros() });
    };
    let p0 = path.at(0.0, &c).p;
    let mut s = robot::start_state(p0, p0, 0, &r);
    set(&mut s);
    let (mut sq, mut n) = (0.0, 0);
    for _ in 0..2000 {
        let al = robot::pd_tensions(&s, &r, &cfg.control);
        let res = robot::advance_with(&mut s, &al.t, &r, &mut |s| set(s));
        if s.step as f64 * r.base.dt >= 1.0 {
            sq += res.error * res.error;
            n += 1;
        }
    }
    (sq / n as f64).sqrt()
}

#[test]
fn feed_forward_makes_the_pd_track_a_circle() {
    let (ff, plain) = (pd_rms_on_circle(true), pd_rms_on_circle(false));
    println!("PD RMS on a 0.3 m circle at 0.5 m/s: {:.4} mm with feed-forward, {:.4} mm without", ff * 1e3, plain * 1e3);
    // Without it the PD lags by |a| / omega_n^2 = 0.83 / 144 m, about 6 mm.
    assert!(ff < 0.2 * plain, "feed-forward {ff} vs without {plain}");
    assert!(ff < 1e-3, "{ff}");
}

#[test]
fn bad_paths_exit_2_naming_the_field_or_line_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cfgf = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/spatial-4cable.toml");
    let bad_row = dir.path().join("bad.csv");
    std::fs::write(&bad_row, "t,x,y,z\n0,0.6,0,0\n# a comment\n1,0.6,0.1\n").unwrap();
    let bad_time = dir.path().join("time.csv");
    std::fs::write(&bad_time, "0,0.6,0,0\n1,0.6,0.1,0\n1,0.6,0.2,0\n").unwrap();
    let far = dir.path().join("far.csv");
    std::fs::write(&far, "0.6,0,0\n0.6,0.9,0\n").unwrap();
    let good = dir.path().join("good.csv");
    std::fs::write(&good, "0.6,0,0\n0.6,0.1,0\n").unwrap();
    let f = |p: &std::path::Path| format!("path.file=\"{}\"", p.display());
    let cases: Vec<(Vec<String>, String)> = vec![
        (vec!["task.reference=\"circle\"".into(), "path.radius=0.5".into()], "`path.radius`".into()),
        (vec!["task.reference=\"circle\"".into(), "path.radius=0.0".into()], "`path.radius`".into()),
        (vec!["task.reference=\"circle\"".into(), "path.speed=-0.5".into()], "`path.speed`".into()),
        (vec!["task.reference=\"helix\"".into(), "path.pitch=1.0".into()], "`path.pitch`".into()),
        (vec!["task.reference=\"circle\"".into(), "path.centre=[1.3, 0.0, 0.0]".into()], "`path.centre`".into()),
        (vec!["task.reference=\"figure8\"".into(), "path.random=true".into()], "`path.radius_range`".into()),
        (vec!["task.reference=\"csv\"".into(), f(&bad_row)], "line 4: 3 fields".into()),
        (vec!["task.reference=\"csv\"".into(), f(&bad_time)], "line 3: time 1".into()),
        (vec!["task.reference=\"waypoints\"".into(), f(&far)], "waypoint 2".into()),
        (vec!["task.reference=\"csv\"".into()], "`path.file`".into()),
        // APG differentiates the periodic paths only (tests/apg_paths.rs trains on circles).
        (vec!["task.reference=\"waypoints\"".into(), f(&good), "train.algorithm=\"apg\"".into()], "`train.algorithm`".into()),
    ];
    for (sets, want) in cases {
        let out_dir = dir.path().join("run");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_cspr"));
        cmd.args(["train", "--config", cfgf, "--out"]).arg(&out_dir);
        for s in &sets {
            cmd.args(["--set", s]);
        }
        let o = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{sets:?}: {err}");
        assert!(err.contains(&want), "{sets:?}: wanted {want} in {err}");
        assert!(!out_dir.exists(), "{sets:?}: something was written");
    }
    assert_eq!(Config::default().task.reference, PathKind::Point);
}

#[test]
fn rollout_writes_the_reference_beside_the_state_and_plot_draws_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfgf = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/spatial-4cable.toml");
    let csv = dir.path().join("r.csv");
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_cspr")).args(args).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    };
    let c = csv.to_str().unwrap();
    run(&["rollout", "--config", cfgf, "--set", "task.reference=\"circle\"", "--start", "0.65,0,0", "--target", "0.65,0,0", "--steps", "400", "--controller", "pd", "--backend", "cpu", "--out", c]);
    let text = std::fs::read_to_string(&csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let at = |n: &str| header.iter().position(|h| *h == n).unwrap_or_else(|| panic!("no {n} in {header:?}"));
    let (ry, rz, y, z, e) = (at("ref_y"), at("ref_z"), at("y"), at("z"), at("error"));
    for line in text.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        // On the 0.3 m circle about the box's centre, and the error is the distance to it.
        assert!(((v[ry].powi(2) + v[rz].powi(2)).sqrt() - 0.3).abs() < 1e-6);
        assert!(v[e] + 1e-6 >= ((v[ry] - v[y]).powi(2) + (v[rz] - v[z]).powi(2)).sqrt());
    }
    let png = dir.path().join("t.png");
    run(&["plot", "--trajectory", c, "--out", png.to_str().unwrap()]);
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    // The point task's CSV keeps its columns.
    run(&["rollout", "--config", cfgf, "--start", "0.65,0,0", "--target", "0.6,0,0", "--steps", "5", "--controller", "pd", "--backend", "cpu", "--out", c]);
    assert!(!std::fs::read_to_string(&csv).unwrap().contains("ref_"));
}

#[test]
fn config_checks_name_the_field() {
    let err = |name: &str, sets: &[&str]| config(name).with_overrides(&sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(), "t").err().expect("refused").message;
    assert!(err("planar-4cable", &["task.reference=\"helix\""]).contains("`task.reference` = \"helix\" needs a 3-D robot"));
    assert!(err("spatial-4cable", &["task.reference=\"circle\"", "control.reference=\"quintic\""]).contains("`control.reference`"));
    assert!(err("spatial-4cable", &["task.reference=\"circle\"", "path.centre=[0.6, 0.0]"]).contains("`path.centre`"));
    assert!(err("spatial-4cable", &["task.reference=\"circle\"", "path.normal=[0.0, 0.0, 0.0]"]).contains("`path.normal`"));
    assert!(err("spatial-4cable", &["path.speed_range=[0.5, 0.1]"]).contains("`path.speed_range`"));
    assert!(err("spatial-4cable", &["eval.settle_time_s=-1.0"]).contains("`eval.settle_time_s`"));
    // The paper's robot tracks a circle in its plane on the general robot's env.
    let cfg = with_path("paper-r3", "circle", &["path.radius=0.2", "path.speed=0.3"]);
    let env = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, 1).unwrap();
    assert_eq!(env.obs_dim(), 10);
}

/// A waypoint file inside the 4-cable robot's walls.
fn waypoint_file(dir: &std::path::Path) -> String {
    let f = dir.join("wp.csv");
    std::fs::write(&f, "x,y,z\n0.55,0.0,0.0\n0.55,0.15,0.0\n0.55,0.15,0.15\n0.65,0.0,0.15\n0.5,-0.1,-0.1\n0.6,0.0,0.0\n").unwrap();
    format!("path.file=\"{}\"", f.display())
}

#[test]
fn eval_counts_the_waypoints_the_env_reached() {
    use cspr::eval::{evaluate, write_episodes_csv, Driver, EvalSet, EPISODES_CSV_HEADER, EPISODES_CSV_TRACKING, EPISODES_CSV_WAYPOINTS};
    let dir = tempfile::tempdir().unwrap();
    // A hold short enough that some waypoints time out before the PD is within 1 mm.
    let cfg = with_path("spatial-4cable", "waypoints", &[&waypoint_file(dir.path()), "path.hold_steps=110", "task.episode_steps=900"]);
    let set = EvalSet::from_config(&cfg, 3, 5);
    let mut env = cspr::env::make_env(&cfg, cspr::config::Backend::Cpu, set.len()).unwrap();
    let report = evaluate(&cfg, env.as_mut(), &Driver::Pd(&cfg.control), &set).unwrap();
    // The truth: the env's own cursor, on an env whose episode outlasts the evaluation's.
    let mut long = cfg.clone();
    long.task.episode_steps += 1;
    let mut c = RobotEnv::new(&long, set.len()).unwrap();
    c.reset_to3(&set.starts3, &set.targets3).unwrap();
    let Path::Waypoints { points, tolerance, .. } = c.paths()[0].clone() else { panic!("waypoints") };
    let last = points.len() as u32 - 1;
    let mut truth = vec![(0u32, 0.0f64, None::<f64>, 0.0f64); set.len()];
    for _ in 0..cfg.task.episode_steps {
        let before: Vec<Cursor> = c.cursors().to_vec();
        c.step_pd(&cfg.control).unwrap();
        for (i, s) in c.states().iter().enumerate() {
            let (b, now) = (before[i], c.cursors()[i]);
            let d = (points[b.index as usize] - s.p).norm();
            let t = &mut truth[i];
            if now.index > b.index {
                t.0 += (d <= tolerance) as u32;
                t.1 = t.1.max(d);
            } else if b.index == last {
                t.3 = d;
                if t.2.is_none() && d <= tolerance {
                    t.2 = Some(d);
                }
            }
        }
    }
    let (mut reached, mut all) = (0, 0);
    for (e, t) in report.episodes.iter().zip(&truth) {
        let (r, n, arrival) = e.tracking.as_ref().unwrap().waypoints.unwrap();
        let want = (t.0 + t.2.is_some() as u32, t.1.max(t.2.unwrap_or(t.3)));
        assert_eq!((r, n), (want.0, points.len() as u32), "episode {}: reached", e.episode);
        assert!((arrival - want.1).abs() < 1e-6, "episode {}: arrival {arrival} vs {}", e.episode, want.1);
        (reached, all) = (reached + r, all + n);
    }
    assert!(reached > 0 && reached < all, "some waypoints reached, some timed out: {reached} of {all}");
    let t = report.tracking.as_ref().unwrap();
    assert_eq!(t.waypoints_reached_fraction, Some(reached as f64 / all as f64));
    // The rows' columns aggregate to eval.json's figures.
    let csv = dir.path().join("eval_episodes.csv");
    write_episodes_csv(&report, &csv).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().next().unwrap(), format!("{EPISODES_CSV_HEADER},{EPISODES_CSV_TRACKING},{EPISODES_CSV_WAYPOINTS}"));
    let rows: Vec<Vec<f64>> = text.lines().skip(1).map(|l| l.split(',').rev().take(5).map(|x| x.parse().unwrap()).collect()).collect();
    let rms: Vec<f64> = rows.iter().map(|r| r[4]).collect();
    assert!((rms.iter().sum::<f64>() / rms.len() as f64 - t.rms_error).abs() < 1e-15);
    assert_eq!(rms.iter().copied().fold(0.0, f64::max), t.rms_error_worst);
    assert_eq!(rows.iter().map(|r| r[3]).fold(0.0, f64::max), t.max_error);
    assert_eq!(rows.iter().map(|r| r[0]).fold(0.0, f64::max), t.arrival_error_max.unwrap());
}
