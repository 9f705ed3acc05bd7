//! Greedy evaluation on its own thread, so updates never wait for it: the learner hands over a
//! copy of the policy's weights and goes on; results come back in submission order. The thread
//! runs on the actors' core when they are pinned (the envs are cheap beside the learner's math).

use anyhow::{anyhow, Context, Result};
use shmrl_policy::eval::{evaluate, EvalStats};
use shmrl_policy::from_layout;
use shmrl_proto::config::EnvSection;
use shmrl_proto::layout::PolicyLayout;
use std::sync::mpsc;
use std::thread::JoinHandle;

/// The weights of one policy version and where in training they were taken.
pub struct EvalJob {
    pub updates: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub weights: Vec<f32>,
}

pub struct EvalResult {
    pub updates: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub stats: EvalStats,
}

pub struct Evaluator {
    jobs: Option<mpsc::Sender<EvalJob>>,
    results: mpsc::Receiver<Result<EvalResult>>,
    pending: usize,
    thread: Option<JoinHandle<()>>,
}

impl Evaluator {
    /// One episode per seed for every job; `cpu` pins the thread (None: wherever it lands).
    pub fn spawn(
        env: EnvSection,
        layout: PolicyLayout,
        seeds: Vec<u64>,
        cpu: Option<usize>,
    ) -> Result<Evaluator> {
        let (jobs, job_queue) = mpsc::channel::<EvalJob>();
        let (result_sender, results) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                if let Some(cpu) = cpu {
                    if let Err(e) = pin_current_thread(cpu) {
                        tracing::warn!("evaluator: {e}");
                    }
                }
                let make_env = || shmrl_envs::make(&env.id, &env.params);
                for job in job_queue {
                    let outcome = evaluate_job(&make_env, &layout, &seeds, job);
                    if result_sender.send(outcome).is_err() {
                        break;
                    }
                }
            })
            .context("starting the evaluator thread")?;
        Ok(Evaluator {
            jobs: Some(jobs),
            results,
            pending: 0,
            thread: Some(thread),
        })
    }

    pub fn submit(&mut self, job: EvalJob) -> Result<()> {
        self.jobs
            .as_ref()
            .and_then(|jobs| jobs.send(job).ok())
            .ok_or_else(|| anyhow!("the evaluator thread has stopped"))?;
        self.pending += 1;
        Ok(())
    }

    /// Jobs submitted and not yet returned.
    pub fn pending(&self) -> usize {
        self.pending
    }

    /// A finished evaluation, if one is ready.
    pub fn try_result(&mut self) -> Result<Option<EvalResult>> {
        match self.results.try_recv() {
            Ok(outcome) => {
                self.pending -= 1;
                outcome.map(Some)
            }
            Err(mpsc::TryRecvError::Empty) => Ok(None),
            Err(mpsc::TryRecvError::Disconnected) if self.pending > 0 => {
                Err(anyhow!("the evaluator thread stopped with jobs pending"))
            }
            Err(mpsc::TryRecvError::Disconnected) => Ok(None),
        }
    }

    /// Waits for the next result; None when nothing is pending.
    pub fn wait_result(&mut self) -> Result<Option<EvalResult>> {
        if self.pending == 0 {
            return Ok(None);
        }
        let outcome = self
            .results
            .recv()
            .map_err(|_| anyhow!("the evaluator thread stopped with jobs pending"))?;
        self.pending -= 1;
        outcome.map(Some)
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        // Closing the queue ends the thread after its current job.
        self.jobs.take();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn evaluate_job(
    make_env: &dyn Fn() -> Result<Box<dyn shmrl_envs::Env>, shmrl_envs::EnvError>,
    layout: &PolicyLayout,
    seeds: &[u64],
    job: EvalJob,
) -> Result<EvalResult> {
    let mut policy = from_layout(layout, &job.weights)?;
    let stats = evaluate(make_env, policy.as_mut(), seeds, 0)?;
    Ok(EvalResult {
        updates: job.updates,
        env_steps: job.env_steps,
        wall_s: job.wall_s,
        stats,
    })
}

fn pin_current_thread(cpu: usize) -> Result<()> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET and sched_setaffinity(0) only touch
    // it and the calling thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(anyhow!(
                "pinning to cpu {cpu}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shmrl_policy::eval::eval_seeds;
    use shmrl_proto::spec::SeedUse;

    #[test]
    fn results_come_back_in_order_and_equal_an_inline_evaluation() {
        let env: EnvSection = toml::from_str("id = \"quadrotor\"").unwrap();
        let probe = shmrl_envs::make(&env.id, &env.params).unwrap();
        let algorithm: shmrl_proto::config::AlgorithmConfig =
            toml::from_str("name = \"td3\"\nactor_hidden = [8]").unwrap();
        let layout = shmrl_policy::layout_for_env(
            &algorithm,
            &env.id,
            probe.observation_space().dim(),
            &probe.action_space(),
        )
        .unwrap();
        let seeds = eval_seeds(7, SeedUse::PeriodicEval, 4);
        let weights: Vec<Vec<f32>> = (0..2)
            .map(|k| {
                (0..layout.parameter_count())
                    .map(|i| ((i * 7 + k * 3) % 11) as f32 / 11.0 - 0.5)
                    .collect()
            })
            .collect();
        let mut evaluator =
            Evaluator::spawn(env.clone(), layout.clone(), seeds.clone(), None).unwrap();
        for (k, w) in weights.iter().enumerate() {
            evaluator
                .submit(EvalJob {
                    updates: k as u64,
                    env_steps: 10 * k as u64,
                    wall_s: 0.0,
                    weights: w.clone(),
                })
                .unwrap();
        }
        assert_eq!(evaluator.pending(), 2);
        let make_env = || shmrl_envs::make(&env.id, &env.params);
        for (k, w) in weights.iter().enumerate() {
            let result = evaluator.wait_result().unwrap().unwrap();
            assert_eq!(
                (result.updates, result.env_steps),
                (k as u64, 10 * k as u64)
            );
            let mut policy = from_layout(&layout, w).unwrap();
            let inline = evaluate(&make_env, policy.as_mut(), &seeds, 0).unwrap();
            assert_eq!(result.stats.returns, inline.returns);
        }
        assert!(evaluator.wait_result().unwrap().is_none());
        assert!(evaluator.try_result().unwrap().is_none());
    }
}
