//! Runs side by side (`cspr train --seeds ... --jobs J`, `--resume A B ... --jobs J`): each run
//! in its own process, at most J at once, each process's output in its own log file. A failed
//! run does not stop the others; the failures are reported once all have ended.
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// One process to run: its arguments (after the program) and the file its stdout and stderr go to.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub args: Vec<String>,
    pub log: PathBuf,
}

/// What [`run_tasks`] reports as it goes (the CLI prints it).
#[derive(Debug, Clone, PartialEq)]
pub enum Event<'a> {
    Started(&'a str),
    Finished(&'a str),
    Failed(&'a str),
}

/// How long the scheduler sleeps when no process has ended (runs last seconds to hours).
const POLL: Duration = Duration::from_millis(200);

/// Run `program` once per task, at most `jobs` at a time, in the given order; wait for all.
/// Errors: a log file that cannot be created or a process that cannot be started (at once, the
/// running ones are still waited for), or (after all have ended) every task that failed.
pub fn run_tasks(program: &Path, tasks: Vec<Task>, jobs: usize, mut on: impl FnMut(Event<'_>)) -> Result<()> {
    anyhow::ensure!(jobs >= 1, "at least one job at a time");
    let mut pending = tasks.into_iter();
    let mut running: Vec<(Child, String)> = Vec::new();
    let mut failed = Vec::new();
    let mut start_error = None;
    loop {
        while running.len() < jobs && start_error.is_none() {
            let Some(task) = pending.next() else { break };
            match start(program, &task) {
                Ok((child, what)) => {
                    on(Event::Started(&what));
                    running.push((child, what));
                }
                Err(e) => start_error = Some(e),
            }
        }
        if running.is_empty() {
            break;
        }
        let mut any = false;
        let mut i = 0;
        while i < running.len() {
            if let Some(status) = running[i].0.try_wait()? {
                let (_, what) = running.swap_remove(i);
                if status.success() {
                    on(Event::Finished(&what));
                } else {
                    on(Event::Failed(&what));
                    failed.push(what);
                }
                any = true;
            } else {
                i += 1;
            }
        }
        if !any {
            std::thread::sleep(POLL);
        }
    }
    if let Some(e) = start_error {
        return Err(e);
    }
    if !failed.is_empty() {
        bail!("{} run(s) failed: {}", failed.len(), failed.join("; "));
    }
    Ok(())
}

/// Start one task with its output in its log; returns the child and how it is named in messages.
fn start(program: &Path, task: &Task) -> Result<(Child, String)> {
    let name = program.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| program.display().to_string());
    let what = format!("`{name} {}` (log: {})", task.args.join(" "), task.log.display());
    let file = std::fs::File::create(&task.log).with_context(|| format!("cannot create {}", task.log.display()))?;
    let err = file.try_clone().with_context(|| format!("cannot share {}", task.log.display()))?;
    let child = Command::new(program)
        .args(&task.args)
        .stdout(Stdio::from(file))
        .stderr(Stdio::from(err))
        .spawn()
        .with_context(|| format!("cannot start {what}"))?;
    Ok((child, what))
}

/// `DIR.log` beside a run directory: where a side-by-side run's output goes.
pub fn log_path(dir: &Path) -> PathBuf {
    let mut s = dir.as_os_str().to_owned();
    s.push(".log");
    PathBuf::from(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tasks of `sh -c SCRIPT`, logs in `dir`.
    fn sh(dir: &Path, scripts: &[&str]) -> Vec<Task> {
        scripts
            .iter()
            .enumerate()
            .map(|(i, s)| Task { args: vec!["-c".into(), s.to_string()], log: dir.join(format!("t{i}.log")) })
            .collect()
    }

    #[test]
    fn every_task_runs_with_its_output_in_its_log_and_failures_are_reported_after_all() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // Task 1 fails first; tasks 2 and 3 must still run and finish.
        let tasks = sh(d, &["sleep 0.3; echo zero", "echo one >&2; exit 3", "echo two", "echo three"]);
        let mut events = Vec::new();
        let r = run_tasks(Path::new("/bin/sh"), tasks, 2, |e| {
            events.push(match e {
                Event::Started(_) => 'S',
                Event::Finished(_) => 'F',
                Event::Failed(_) => 'X',
            })
        });
        let err = format!("{:#}", r.unwrap_err());
        assert!(err.contains("1 run(s) failed") && err.contains("exit 3"), "{err}");
        for (i, want) in ["zero", "one", "two", "three"].iter().enumerate() {
            assert_eq!(std::fs::read_to_string(d.join(format!("t{i}.log"))).unwrap().trim(), *want);
        }
        assert_eq!(events.iter().filter(|&&e| e == 'S').count(), 4);
        assert_eq!(events.iter().filter(|&&e| e == 'X').count(), 1);
        // Never more than two running: count starts minus ends along the way.
        let mut live = 0i32;
        for e in &events {
            live += if *e == 'S' { 1 } else { -1 };
            assert!(live <= 2, "{events:?}");
        }
        assert_eq!(live, 0);
    }

    #[test]
    fn at_most_jobs_run_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // Each task holds a marker while it runs and records how many markers it saw.
        let m = d.display();
        let script = format!("touch {m}/run.$$; sleep 0.4; ls {m} | grep -c '^run\\.' ; rm {m}/run.$$");
        let tasks = sh(d, &[&script, &script, &script, &script, &script]);
        run_tasks(Path::new("/bin/sh"), tasks, 2, |_| {}).unwrap();
        for i in 0..5 {
            let seen: usize = std::fs::read_to_string(d.join(format!("t{i}.log"))).unwrap().trim().parse().unwrap();
            assert!((1..=2).contains(&seen), "task {i} saw {seen} running");
        }
    }
}
