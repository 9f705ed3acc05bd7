//! The live progress line of a run: env steps/s, learner updates/s, mean recent return,
//! success rate of recent episodes, the greedy evaluation, buffer fill.

use indicatif::{ProgressBar, ProgressStyle};
use shmrl_proto::wire::{EpisodeRecord, LearnerStatus, ReplayStats};
use shmrl_proto::Topology;
use std::collections::VecDeque;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

const RECENT_EPISODES: usize = 100;

pub struct Progress {
    bar: Option<ProgressBar>,
    start: Instant,
    last_draw: Instant,
    last_rate: (Instant, u64, u64),
    rates: (f64, f64),
    recent: VecDeque<(f64, bool)>,
    replay: Option<ReplayStats>,
    learner: Option<LearnerStatus>,
    budget: String,
    /// Success rates mean something for this env (not for HalfCheetah): else the line shows
    /// the greedy evaluation's return.
    success_defined: bool,
    interactive: bool,
    enabled: bool,
}

impl Progress {
    pub fn new(topology: &Topology, enabled: bool) -> Progress {
        let interactive = enabled && std::io::stderr().is_terminal();
        let bar = interactive.then(|| {
            let bar = ProgressBar::new_spinner();
            bar.set_style(ProgressStyle::with_template("{spinner} {msg}").expect("template"));
            bar.enable_steady_tick(Duration::from_millis(250));
            bar
        });
        let r = &topology.run;
        let mut budget = Vec::new();
        if r.learner_updates > 0 {
            budget.push(format!("{} updates", r.learner_updates));
        }
        if r.env_steps > 0 {
            budget.push(format!("{} env steps", r.env_steps));
        }
        if r.max_train_seconds > 0 {
            budget.push(format!("safety cap {} s", r.max_train_seconds));
        }
        Progress {
            bar,
            start: Instant::now(),
            last_draw: Instant::now(),
            last_rate: (Instant::now(), 0, 0),
            rates: (0.0, 0.0),
            recent: VecDeque::new(),
            replay: None,
            learner: None,
            budget: budget.join(" / "),
            success_defined: shmrl_envs::defines_success(&topology.env.id),
            interactive,
            enabled,
        }
    }

    pub fn episode(&mut self, ep: &EpisodeRecord) {
        self.recent.push_back((ep.episode_return, ep.success != 0));
        if self.recent.len() > RECENT_EPISODES {
            self.recent.pop_front();
        }
    }

    pub fn replay(&mut self, s: &ReplayStats) {
        self.replay = Some(*s);
    }

    pub fn learner(&mut self, s: &LearnerStatus) {
        self.learner = Some(*s);
    }

    pub fn note(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.println(text),
            None => eprintln!("{text}"),
        }
    }

    pub fn line(&self) -> String {
        let steps = self.replay.map_or(0, |r| r.total_inserted);
        let updates = self.learner.map_or(0, |l| l.updates);
        let fill = self.replay.map_or(0.0, |r| {
            100.0 * r.buffer_len as f64 / r.capacity.max(1) as f64
        });
        let n = self.recent.len().max(1) as f64;
        let mean_return = self.recent.iter().map(|r| r.0).sum::<f64>() / n;
        let success = self.recent.iter().filter(|r| r.1).count() as f64 / n;
        let eval = self.learner.map_or(String::from("-"), |l| match l.evals {
            0 => "-".into(),
            _ if self.success_defined => format!(
                "{:.2} (best {:.2})",
                l.last_eval_success, l.best_eval_success
            ),
            _ => format!(
                "return {:.1} (best {:.1})",
                l.last_eval_return, l.best_eval_return
            ),
        });
        let success = match self.success_defined {
            true => format!(" | success {success:.2}"),
            false => String::new(),
        };
        format!(
            "[{:>5.0}s] env {:>8} ({:>6.0}/s) | updates {:>7} ({:>5.0}/s) | return {:>8.1}{success} | eval {} | buffer {:.0}% | budget {}",
            self.start.elapsed().as_secs_f64(),
            steps,
            self.rates.0,
            updates,
            self.rates.1,
            mean_return,
            eval,
            fill,
            self.budget
        )
    }

    pub fn tick(&mut self) {
        let (t0, s0, u0) = self.last_rate;
        let dt = t0.elapsed().as_secs_f64();
        // Rates over at least 2 s: actors pause and resume under the samples-per-insert limit.
        if dt >= 2.0 {
            let steps = self.replay.map_or(0, |r| r.total_inserted);
            let updates = self.learner.map_or(0, |l| l.updates);
            self.rates = (
                steps.saturating_sub(s0) as f64 / dt,
                updates.saturating_sub(u0) as f64 / dt,
            );
            self.last_rate = (Instant::now(), steps, updates);
        }
        if !self.enabled {
            return;
        }
        let period = if self.interactive { 0.25 } else { 10.0 };
        if self.last_draw.elapsed().as_secs_f64() >= period {
            let line = self.line();
            match &self.bar {
                Some(bar) => bar.set_message(line),
                None => eprintln!("{line}"),
            }
            self.last_draw = Instant::now();
        }
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_with_message(self.line());
        } else if self.enabled {
            eprintln!("{}", self.line());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line_for(env: &str) -> String {
        let text = format!(
            "[run]\nname = \"t\"\nenv_steps = 1000\n[env]\nid = \"{env}\"\n[algorithm]\nname = \"td3\"\n"
        );
        let topology = Topology::parse(&text, "test", &[]).unwrap();
        let mut progress = Progress::new(&topology, false);
        progress.learner(&LearnerStatus {
            evals: 2,
            last_eval_success: 0.25,
            best_eval_success: 0.5,
            last_eval_return: 1234.5,
            best_eval_return: 2000.0,
            ..Default::default()
        });
        progress.line()
    }

    #[test]
    fn the_line_shows_success_where_the_env_has_it_and_returns_where_it_does_not() {
        let quadrotor = line_for("quadrotor");
        assert!(
            quadrotor.contains("| success 0.00 | eval 0.25 (best 0.50) |"),
            "{quadrotor}"
        );
        let half_cheetah = line_for("half-cheetah");
        assert!(
            half_cheetah.contains("| eval return 1234.5 (best 2000.0) |"),
            "{half_cheetah}"
        );
        assert!(!half_cheetah.contains("success"), "{half_cheetah}");
    }
}
