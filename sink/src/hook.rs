//! `--on-alarm CMD`: runs `sh -c CMD` once per change alarm, with the event in environment
//! variables (`MV_ALARM_CYCLE`, `MV_ALARM_QUANTITY`, `MV_ALARM_HARMONIC`,
//! `MV_ALARM_DIRECTION`, `MV_ALARM_SIZE`, `MV_ALARM_Z`, `MV_ALARM_BASELINE`, `MV_ALARM_OUT`).
//!
//! The command must never block the pipeline (it may mail someone, or hang): it is only
//! spawned, and [`AlarmHook::poll`], called from every round of the sink's loop, reaps the
//! commands that ended with a non-blocking `try_wait`. A command that cannot be started or
//! exits non-zero is logged with `tracing::warn!` naming the command and the alarm; it never
//! fails the run. At the end of a run [`AlarmHook::finish`] waits a bounded time for the
//! commands still running, then leaves them running (they are the user's) and says so.

use crate::alarms::Alarm;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The `--on-alarm` command of a run and the commands it has running.
#[derive(Debug)]
pub struct AlarmHook {
    command: String,
    out_dir: PathBuf,
    /// Started commands not yet reaped, with the cycle of their alarm (for the log).
    running: Vec<(Child, u64)>,
    /// Commands started, and of those, the ones that failed (could not start, non-zero).
    started: u64,
    failed: u64,
}

impl AlarmHook {
    /// A hook that runs `sh -c command` per alarm; `out_dir` goes into `MV_ALARM_OUT`
    /// (made absolute when it can be, since the command may change directory).
    pub fn new(command: &str, out_dir: &Path) -> Self {
        Self {
            command: command.to_string(),
            out_dir: std::fs::canonicalize(out_dir).unwrap_or_else(|_| out_dir.to_path_buf()),
            running: Vec::new(),
            started: 0,
            failed: 0,
        }
    }

    /// The environment of `a`'s command.
    pub fn env(&self, a: &Alarm) -> Vec<(&'static str, String)> {
        vec![
            ("MV_ALARM_CYCLE", a.cycle.to_string()),
            ("MV_ALARM_QUANTITY", a.quantity.as_str().to_string()),
            ("MV_ALARM_HARMONIC", a.harmonic.to_string()),
            ("MV_ALARM_DIRECTION", a.direction.as_str().to_string()),
            ("MV_ALARM_SIZE", format!("{:.7}", a.size)),
            ("MV_ALARM_Z", format!("{:.2}", a.z)),
            ("MV_ALARM_BASELINE", format!("{:.7}", a.baseline)),
            ("MV_ALARM_OUT", self.out_dir.display().to_string()),
        ]
    }

    /// Starts the command for `a` without waiting for it.
    pub fn fire(&mut self, a: &Alarm) {
        let mut cmd = Command::new("sh");
        cmd.arg("-c")
            .arg(&self.command)
            .envs(self.env(a))
            // never reads the sink's input; its output goes where the sink's goes
            .stdin(Stdio::null());
        self.started += 1;
        match cmd.spawn() {
            Ok(child) => self.running.push((child, a.cycle)),
            Err(e) => {
                self.failed += 1;
                tracing::warn!(
                    "--on-alarm command {:?} for the alarm of cycle {} could not be started: {e}",
                    self.command,
                    a.cycle
                );
            }
        }
    }

    /// Reaps the commands that have ended (never blocks); logs the failed ones.
    pub fn poll(&mut self) {
        let command = &self.command;
        let failed = &mut self.failed;
        self.running.retain_mut(|(child, cycle)| match child.try_wait() {
            Ok(None) => true,
            Ok(Some(st)) => {
                if !st.success() {
                    *failed += 1;
                    tracing::warn!(
                        "--on-alarm command {command:?} for the alarm of cycle {cycle} failed: {st}"
                    );
                }
                false
            }
            Err(e) => {
                *failed += 1;
                tracing::warn!(
                    "--on-alarm command {command:?} for the alarm of cycle {cycle}: cannot wait for it: {e}"
                );
                false
            }
        });
    }

    /// Commands not yet reaped.
    pub fn running(&self) -> usize {
        self.running.len()
    }

    /// (commands started, of which failed).
    pub fn counts(&self) -> (u64, u64) {
        (self.started, self.failed)
    }

    /// At the end of a run: reaps for at most `grace`, then leaves what still runs running
    /// (logged, not killed).
    pub fn finish(&mut self, grace: Duration) {
        let t = Instant::now();
        loop {
            self.poll();
            if self.running.is_empty() || t.elapsed() >= grace {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if !self.running.is_empty() {
            tracing::warn!(
                "{} --on-alarm command(s) {:?} still running at the end of the run; left running",
                self.running.len(),
                self.command
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alarms::{Direction, Quantity};

    fn alarm(cycle: u64) -> Alarm {
        Alarm {
            cycle,
            quantity: Quantity::Phase,
            harmonic: 2,
            direction: Direction::Up,
            size: 1.25,
            z: 9.5,
            baseline: -170.5,
        }
    }

    #[test]
    fn runs_once_per_alarm_with_the_event_in_its_environment() {
        let d = tempfile::tempdir().unwrap();
        let log = d.path().join("log");
        let cmd = format!(
            "echo \"$MV_ALARM_CYCLE $MV_ALARM_QUANTITY $MV_ALARM_HARMONIC $MV_ALARM_DIRECTION \
             $MV_ALARM_SIZE $MV_ALARM_Z $MV_ALARM_BASELINE $MV_ALARM_OUT\" >> {}",
            log.display()
        );
        let mut h = AlarmHook::new(&cmd, d.path());
        h.fire(&alarm(7));
        h.fire(&alarm(9));
        h.finish(Duration::from_secs(10));
        let text = std::fs::read_to_string(&log).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        lines.sort();
        let out = std::fs::canonicalize(d.path()).unwrap();
        assert_eq!(
            lines,
            [
                format!("7 phase 2 up 1.2500000 9.50 -170.5000000 {}", out.display()),
                format!("9 phase 2 up 1.2500000 9.50 -170.5000000 {}", out.display()),
            ]
        );
        assert_eq!(h.counts(), (2, 0));
    }

    #[test]
    fn a_slow_command_does_not_block_and_a_failing_one_is_counted() {
        let d = tempfile::tempdir().unwrap();
        let mut h = AlarmHook::new("sleep 5", d.path());
        let t = Instant::now();
        h.fire(&alarm(1));
        h.poll();
        assert!(t.elapsed() < Duration::from_secs(1), "fire + poll blocked");
        assert_eq!(h.running(), 1);
        h.finish(Duration::from_millis(50));
        assert_eq!(h.running(), 1, "left running after the grace period");
        for (c, _) in &mut h.running {
            let _ = c.kill();
            let _ = c.wait();
        }

        let mut h = AlarmHook::new("exit 3", d.path());
        h.fire(&alarm(2));
        h.finish(Duration::from_secs(10));
        assert_eq!(h.counts(), (1, 1));
    }
}
