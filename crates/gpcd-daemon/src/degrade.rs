//! The degradation ladder of one stream: full schedule → step caps (halving towards 1) →
//! fallback method, stepping down after `cut_frames` consecutive deadline-cut frames (or at
//! once on an overrun), and back up after `slack_frames` consecutive frames that finished
//! well inside the deadline. Pure logic, driven by frame outcomes.

use super::config::DegradeConfig;
use std::time::Duration;

/// Which schedule the next frame runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    /// The primary method's full schedule.
    Full,
    /// The primary method with at most this many steps per tile.
    Capped(u32),
    /// The fallback method (full schedule).
    Fallback,
}

/// What one frame did.
#[derive(Clone, Copy, Debug, Default)]
pub struct Outcome {
    /// At least one tile stopped at the deadline (not merely at the step cap).
    pub deadline_cut: bool,
    /// The computation was abandoned at the hard limit.
    pub overrun: bool,
    /// Fewest / most steps any tile completed.
    pub steps_min: u32,
    pub steps_max: u32,
    /// Arrival → publication.
    pub latency: Duration,
}

/// A change of level, for logging and counting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transition {
    pub from: Level,
    pub to: Level,
    /// True for a step down (degradation), false for a step up (recovery).
    pub down: bool,
}

/// Per-stream ladder state.
#[derive(Clone, Debug)]
pub struct Degrader {
    cfg: DegradeConfig,
    deadline: Duration,
    has_fallback: bool,
    level: Level,
    cut_run: u32,
    slack_run: u32,
    /// Most steps a tile ran when nothing capped it (the method's schedule, once seen).
    full_steps: Option<u32>,
}

impl Degrader {
    /// A ladder starting at [`Level::Full`].
    pub fn new(cfg: DegradeConfig, deadline: Duration, has_fallback: bool) -> Self {
        Degrader {
            cfg,
            deadline,
            has_fallback,
            level: Level::Full,
            cut_run: 0,
            slack_run: 0,
            full_steps: None,
        }
    }

    /// The current level.
    pub fn level(&self) -> Level {
        self.level
    }

    /// Level as a number (0 = full, 1 = step cap, 2 = fallback) and the step cap
    /// (0 = none), for stats.
    pub fn gauges(&self) -> (u32, u32) {
        match self.level {
            Level::Full => (0, 0),
            Level::Capped(c) => (1, c),
            Level::Fallback => (2, 0),
        }
    }

    /// The step cap of the current level.
    pub fn step_cap(&self) -> Option<u32> {
        match self.level {
            Level::Capped(c) => Some(c),
            _ => None,
        }
    }

    fn set(&mut self, to: Level, down: bool) -> Option<Transition> {
        let from = self.level;
        self.cut_run = 0;
        self.slack_run = 0;
        if to == from {
            return None;
        }
        self.level = to;
        Some(Transition { from, to, down })
    }

    fn step_down(&mut self, steps_min: u32) -> Option<Transition> {
        let to = match self.level {
            Level::Full => Level::Capped(steps_min.max(1)),
            Level::Capped(c) if c > 1 => Level::Capped((c / 2).min(steps_min).max(1)),
            Level::Capped(_) if self.has_fallback => Level::Fallback,
            other => other,
        };
        self.set(to, true)
    }

    fn step_up(&mut self) -> Option<Transition> {
        let to = match self.level {
            Level::Fallback => Level::Capped(1),
            Level::Capped(c) => {
                let next = c.saturating_mul(2);
                if self.full_steps.is_some_and(|f| next >= f) {
                    Level::Full
                } else {
                    Level::Capped(next)
                }
            }
            Level::Full => Level::Full,
        };
        self.set(to, false)
    }

    /// Feeds one frame's outcome; returns the level change it caused, if any.
    pub fn observe(&mut self, o: &Outcome) -> Option<Transition> {
        if !o.overrun && !o.deadline_cut {
            match self.level {
                Level::Full => {
                    self.full_steps = Some(self.full_steps.unwrap_or(0).max(o.steps_max))
                }
                // A cap above what the method plans caps nothing: its schedule is steps_max.
                Level::Capped(c) if o.steps_max < c => self.full_steps = Some(o.steps_max),
                _ => {}
            }
        }
        if !self.cfg.enabled {
            return None;
        }
        if o.overrun {
            return self.step_down(0);
        }
        if o.deadline_cut {
            self.slack_run = 0;
            self.cut_run += 1;
            if self.cut_run >= self.cfg.cut_frames {
                return self.step_down(o.steps_min);
            }
            return None;
        }
        self.cut_run = 0;
        if o.latency.as_secs_f64() < self.cfg.slack_fraction * self.deadline.as_secs_f64() {
            self.slack_run += 1;
            if self.slack_run >= self.cfg.slack_frames && self.level != Level::Full {
                return self.step_up();
            }
        } else {
            self.slack_run = 0;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> DegradeConfig {
        DegradeConfig {
            enabled: true,
            cut_frames: 2,
            slack_fraction: 0.5,
            slack_frames: 3,
        }
    }
    const D: Duration = Duration::from_millis(100);

    fn cut(steps: u32) -> Outcome {
        Outcome {
            deadline_cut: true,
            steps_min: steps,
            steps_max: steps + 1,
            latency: Duration::from_millis(101),
            ..Outcome::default()
        }
    }
    fn fast(steps: u32) -> Outcome {
        Outcome {
            steps_min: steps,
            steps_max: steps,
            latency: Duration::from_millis(20),
            ..Outcome::default()
        }
    }

    #[test]
    fn steps_down_to_the_fallback_and_back_up_to_full() {
        let mut d = Degrader::new(cfg(), D, true);
        assert_eq!(d.observe(&fast(8)), None); // learns the full schedule: 8 steps
        assert_eq!(d.observe(&cut(6)), None); // one cut frame is not enough
        let t = d.observe(&cut(6)).unwrap();
        assert_eq!(
            (t.from, t.to, t.down),
            (Level::Full, Level::Capped(6), true)
        );
        d.observe(&cut(5));
        assert_eq!(d.observe(&cut(5)).unwrap().to, Level::Capped(3));
        d.observe(&cut(1));
        assert_eq!(d.observe(&cut(1)).unwrap().to, Level::Capped(1));
        d.observe(&cut(0));
        assert_eq!(d.observe(&cut(0)).unwrap().to, Level::Fallback);
        d.observe(&cut(0));
        assert_eq!(d.observe(&cut(0)), None, "nothing below the fallback");
        // Recovery: 3 fast frames per step up, doubling the cap, Full once it reaches 8.
        let mut ups = Vec::new();
        for _ in 0..30 {
            // A method planning 8 steps runs min(cap, 8); the fallback reports 1 step.
            let steps = d
                .step_cap()
                .unwrap_or(if d.level() == Level::Full { 8 } else { 1 });
            if let Some(t) = d.observe(&fast(steps)) {
                assert!(!t.down);
                ups.push(t.to);
            }
        }
        assert_eq!(
            ups,
            vec![
                Level::Capped(1),
                Level::Capped(2),
                Level::Capped(4),
                Level::Full
            ]
        );
    }

    #[test]
    fn overrun_steps_down_at_once_and_slow_frames_reset_slack() {
        let mut d = Degrader::new(cfg(), D, false);
        let o = Outcome {
            overrun: true,
            ..Outcome::default()
        };
        assert_eq!(d.observe(&o).unwrap().to, Level::Capped(1));
        assert_eq!(
            d.observe(&o),
            None,
            "no fallback configured: stays at cap 1"
        );
        let slow = Outcome {
            latency: Duration::from_millis(70),
            ..fast(1)
        };
        for _ in 0..10 {
            d.observe(&fast(1));
            d.observe(&fast(1));
            assert_eq!(d.observe(&slow), None);
        }
        assert_eq!(d.level(), Level::Capped(1));
    }

    #[test]
    fn a_cap_above_the_schedule_recovers_to_full() {
        let mut d = Degrader::new(cfg(), D, false);
        d.observe(&cut(3));
        d.observe(&cut(3));
        assert_eq!(d.level(), Level::Capped(3));
        // The method turns out to plan 2 steps: a cap of ≥ 2 is the full schedule.
        for _ in 0..3 {
            d.observe(&fast(2));
        }
        assert_eq!(d.level(), Level::Full);
        let mut off = Degrader::new(
            DegradeConfig {
                enabled: false,
                ..cfg()
            },
            D,
            true,
        );
        for _ in 0..10 {
            assert_eq!(off.observe(&cut(0)), None);
        }
    }
}
