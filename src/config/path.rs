//! `[path]`: the reference a robot tracks when `task.reference` is not `point` (a circle, a
//! helix, a figure-eight, timed waypoints from a CSV file, or untimed waypoints held in turn),
//! and the family training draws paths from. The geometry lives in `env/reference.rs`; here are
//! the fields, their defaults, their range checks and the reading of waypoint files (plain data:
//! a bad row is named by its line).
use serde::{Deserialize, Serialize};

use super::{require, Bound, TaskConfig, Workspace};

/// What the robot is asked to follow (`task.reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PathKind {
    /// A point target at rest, drawn from `task.target_box` (the paper's task; every other
    /// field of `[path]` is ignored).
    #[default]
    Point,
    /// p = c + r (cos w t u + sin w t w'), w = speed / r; (u, w') span the plane normal to `path.normal`.
    Circle,
    /// The circle advancing `path.pitch` metres along `path.normal` per revolution.
    Helix,
    /// Gerono's lemniscate in the plane: p = c + s (sin th u + sin th cos th w'), th = (speed / s) t.
    Figure8,
    /// Timed waypoints `t,x,y(,z)` from `path.file`, a natural cubic spline through them (C2):
    /// held at the first point before its time and at the last after.
    Csv,
    /// Untimed waypoints `x,y(,z)` from `path.file`: each a point target held until the mass is
    /// within `path.tolerance` of it or `path.hold_steps` steps have passed, then the next.
    Waypoints,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PathConfig {
    /// Centre of the circle, helix or figure-eight (d numbers); [] = the centre of `task.target_box`.
    pub centre: Vec<f64>,
    /// Circle and helix radius (m): 0.3.
    pub radius: f64,
    /// Figure-eight half-width (m) along the plane's first axis (its lobes are size / 2 across): 0.3.
    pub size: f64,
    /// Speed along the circle and helix's circle (m/s); the figure-eight's rate is speed / size: 0.5.
    pub speed: f64,
    /// Normal of the path's plane, and the helix's axis (3-D robots; a planar robot's paths lie
    /// in its plane and ignore it): [1, 0, 0], a horizontal plane (x is down).
    pub normal: Vec<f64>,
    /// Helix: advance along `normal` per revolution (m): 0.05.
    pub pitch: f64,
    /// The waypoint file of `csv` (`t,x,y(,z)`) and `waypoints` (`x,y(,z)`); relative to the
    /// working directory. Lines starting with `#` and a first line that is not numeric are skipped.
    pub file: String,
    /// `waypoints`: distance (m) within which a waypoint counts as reached: 1 mm.
    pub tolerance: f64,
    /// `waypoints`: steps after which the next waypoint is taken even if not reached: 400 (2 s).
    pub hold_steps: u32,
    /// Start each episode at rest on the path's point at t = 0 (false: from `task.start_box`).
    pub start_on_path: bool,
    /// Draw each episode's circle, helix or figure-eight from the family: centre uniform in
    /// `task.target_box`, radius (size) in `radius_range`, speed in `speed_range`, phase uniform.
    pub random: bool,
    /// Radius (figure-eight: size) range of the family (m): [0.1, 0.3].
    pub radius_range: [f64; 2],
    /// Speed range of the family (m/s): [0.1, 0.5].
    pub speed_range: [f64; 2],
}

impl Default for PathConfig {
    fn default() -> Self {
        Self {
            centre: Vec::new(),
            radius: 0.3,
            size: 0.3,
            speed: 0.5,
            normal: vec![1.0, 0.0, 0.0],
            pitch: 0.05,
            file: String::new(),
            tolerance: 0.001,
            hold_steps: 400,
            start_on_path: true,
            random: false,
            radius_range: [0.1, 0.3],
            speed_range: [0.1, 0.5],
        }
    }
}

/// One row of a waypoint file: its time (0 for untimed rows) and point (z = 0 in the plane).
pub type Waypoint = (f64, [f64; 3]);

/// The rows of a waypoint file: `t,x,y(,z)` when `timed`, else `x,y(,z)`, d coordinates each.
/// Times strictly increase. The error names the file and the line.
pub fn read_waypoints(file: &str, timed: bool, d: usize) -> Result<Vec<Waypoint>, String> {
    let text = std::fs::read_to_string(file).map_err(|e| format!("`path.file` {file}: {e}"))?;
    let want = d + timed as usize;
    let mut rows: Vec<Waypoint> = Vec::new();
    let mut first_data = true;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let nums: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        let nums = match nums {
            Ok(n) => n,
            // A header: the first non-comment line, if it holds no number at all.
            Err(_) if first_data && fields.iter().all(|f| f.parse::<f64>().is_err()) => {
                first_data = false;
                continue;
            }
            Err(_) => return Err(format!("{file} line {}: not a number in `{line}`", i + 1)),
        };
        first_data = false;
        if nums.len() != want {
            let cols = if timed { "t,x,y" } else { "x,y" };
            let z = if d == 3 { ",z" } else { "" };
            return Err(format!("{file} line {}: {} fields, expected {want} ({cols}{z})", i + 1, nums.len()));
        }
        if let Some(x) = nums.iter().find(|x| !x.is_finite()) {
            return Err(format!("{file} line {}: {x} is not finite", i + 1));
        }
        let (t, xs) = if timed { (nums[0], &nums[1..]) } else { (0.0, &nums[..]) };
        if timed {
            if let Some(&(t0, _)) = rows.last() {
                if !(t > t0) {
                    return Err(format!("{file} line {}: time {t} does not follow {t0} (times must increase)", i + 1));
                }
            }
        }
        let mut p = [0.0; 3];
        p[..d].copy_from_slice(xs);
        rows.push((t, p));
    }
    let least = if timed { 2 } else { 1 };
    if rows.len() < least {
        return Err(format!("{file}: {} waypoints, at least {least} needed", rows.len()));
    }
    Ok(rows)
}

/// The workspace box paths must stay in (the walls, or `free_box` for the free workspace).
pub fn path_box(task: &TaskConfig) -> &super::Box2 {
    match task.workspace {
        Workspace::Free => &task.free_box,
        Workspace::Walls | Workspace::Terminate => &task.walls,
    }
}

/// Is p inside the box in its d axes?
pub fn inside(p: &[f64; 3], b: &super::Box2, d: usize) -> bool {
    (0..d).all(|k| p[k] >= b.axis(k)[0] && p[k] <= b.axis(k)[1])
}

impl PathConfig {
    /// Range checks; the message names the field. The extent against the walls needs the
    /// geometry and is `env::reference::check`'s.
    pub fn validate(&self, kind: PathKind, task: &TaskConfig, d: usize) -> Result<(), String> {
        require(
            &[("path.radius", self.radius), ("path.size", self.size), ("path.speed", self.speed), ("path.tolerance", self.tolerance)],
            Bound::Positive,
        )?;
        require(&[("path.pitch", self.pitch)], Bound::Finite)?;
        for (name, r) in [("path.radius_range", self.radius_range), ("path.speed_range", self.speed_range)] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] > 0.0 && r[0] <= r[1]) {
                return Err(format!("`{name}` must be [lo, hi] with 0 < lo <= hi, got {r:?}"));
            }
        }
        if self.hold_steps == 0 {
            return Err("`path.hold_steps` must be at least 1".into());
        }
        if kind == PathKind::Point {
            return Ok(());
        }
        if !self.centre.is_empty() && self.centre.len() != d {
            return Err(format!("`path.centre` has {} numbers, the robot is {d}-D", self.centre.len()));
        }
        if self.centre.iter().any(|x| !x.is_finite()) {
            return Err(format!("`path.centre` must be finite, got {:?}", self.centre));
        }
        if d == 3 {
            let n2: f64 = self.normal.iter().map(|x| x * x).sum();
            if self.normal.len() != 3 || !(n2.is_finite() && n2 > 1e-24) {
                return Err(format!("`path.normal` must be 3 finite numbers, not all zero, got {:?}", self.normal));
            }
        }
        if kind == PathKind::Helix && d == 2 {
            return Err("`task.reference` = \"helix\" needs a 3-D robot (its axis leaves the plane)".into());
        }
        match kind {
            PathKind::Csv | PathKind::Waypoints => {
                if self.random {
                    return Err("`path.random` draws circles, helices and figure-eights; a waypoint file is one path".into());
                }
                if self.file.is_empty() {
                    return Err(format!("`path.file` must name a waypoint file for `task.reference` = \"{}\"", if kind == PathKind::Csv { "csv" } else { "waypoints" }));
                }
                let rows = read_waypoints(&self.file, kind == PathKind::Csv, d)?;
                let b = path_box(task);
                for (i, (_, p)) in rows.iter().enumerate() {
                    if !inside(p, b, d) {
                        return Err(format!("{}: waypoint {} {:?} lies outside the walls (task.walls, or task.free_box when workspace = free)", self.file, i + 1, &p[..d]));
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }
}
