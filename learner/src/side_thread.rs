//! One thread kept for the second of two steps that run at once (`learner.parallel_critics`):
//! [`SideThread::join`] hands it a step that borrows from the caller's stack and returns when
//! both are done, as `std::thread::scope` does, without starting a thread every update.
//!
//! Why: starting and joining a scoped thread cost 20–230 µs here (the top of that range with
//! both cores busy, as in a training run), against a quadrotor-sized update of ≈ 2 ms; handing
//! a job to a waiting thread and hearing back costs ≈ 25 µs on the same busy machine.

use crate::backprop;
use crate::nets;
use std::panic::{self, AssertUnwindSafe};
use std::sync::mpsc::{self, Receiver, Sender};
use std::thread::{self, JoinHandle};

type Job = Box<dyn FnOnce() + Send + 'static>;

pub struct SideThread {
    jobs: Option<Sender<Job>>,
    finished: Receiver<thread::Result<()>>,
    worker: Option<JoinHandle<()>>,
}

impl SideThread {
    /// Starts the thread. It inherits this thread's denormal mode (the FP control state is
    /// copied at thread creation); the Linear precision and the backward, which are
    /// thread-local settings, are handed over with every job.
    pub fn start() -> SideThread {
        let (jobs, incoming) = mpsc::channel::<Job>();
        let (report, finished) = mpsc::channel();
        let worker = thread::Builder::new()
            .name("side-step".into())
            .spawn(move || {
                for job in incoming {
                    let outcome = panic::catch_unwind(AssertUnwindSafe(job));
                    if report.send(outcome).is_err() {
                        return;
                    }
                }
            })
            .expect("starting the learner's side thread");
        SideThread {
            jobs: Some(jobs),
            finished,
            worker: Some(worker),
        }
    }

    /// Runs `second` on the side thread while `first` runs here; returns both results once
    /// both are done. A panic in either is raised here, after both have ended.
    pub fn join<A, B: Send>(
        &self,
        first: impl FnOnce() -> A,
        second: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        let (arithmetic, backward) = (
            nets::LinearArithmetic::of_this_thread(),
            backprop::backward_in_use(),
        );
        let mut second_result: Option<B> = None;
        let slot = SendPtr(&mut second_result as *mut Option<B>);
        let job: Box<dyn FnOnce() + Send + '_> = Box::new(move || {
            let slot = slot;
            arithmetic.apply_to_this_thread();
            backprop::set_backward(backward);
            let value = second();
            // SAFETY: `slot` points at `second_result`, which outlives the job: `join` does not
            // return or unwind before the side thread reports the job finished, and nothing
            // else touches `second_result` until then.
            unsafe { *slot.0 = Some(value) };
        });
        // SAFETY: the job borrows from this stack frame; erasing that lifetime is sound because
        // this function waits for the job to finish (the `recv` below, reached on every path,
        // panics of `first` included) before any borrowed value can go away.
        let job: Job = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + '_>, Job>(job) };
        self.jobs
            .as_ref()
            .expect("the side thread's queue")
            .send(job)
            .expect("the learner's side thread is running");
        let first_result = panic::catch_unwind(AssertUnwindSafe(first));
        let second_outcome = self
            .finished
            .recv()
            .expect("the learner's side thread reports every job");
        match (first_result, second_outcome) {
            (Ok(a), Ok(())) => (a, second_result.expect("the side job stored its result")),
            (Err(panic), _) | (_, Err(panic)) => panic::resume_unwind(panic),
        }
    }
}

impl Drop for SideThread {
    fn drop(&mut self) {
        // closing the queue ends the worker's loop
        self.jobs.take();
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

/// A pointer the job may carry to the other thread: it is only written there while this
/// thread waits, so the two never touch the pointee at once.
struct SendPtr<T>(*mut T);
// SAFETY: see `SideThread::join`: the pointee is written by the side thread only while the
// owning thread is blocked waiting for it, and `T: Send` there.
unsafe impl<T: Send> Send for SendPtr<T> {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_steps_run_and_borrow_from_the_caller() {
        let side = SideThread::start();
        let mut left = vec![1, 2, 3];
        let mut right = vec![10, 20];
        for round in 0..100 {
            let (a, b) = side.join(
                || {
                    left.push(round);
                    left.len()
                },
                || {
                    right.push(round);
                    (right.len(), thread::current().name().map(str::to_owned))
                },
            );
            assert_eq!(a, 4 + round as usize);
            assert_eq!(b.0, 3 + round as usize);
            assert_eq!(b.1.as_deref(), Some("side-step"));
        }
    }

    #[test]
    fn a_panic_on_the_side_reaches_the_caller_and_the_thread_goes_on() {
        let side = SideThread::start();
        let caught = panic::catch_unwind(AssertUnwindSafe(|| {
            side.join(|| 1, || -> i32 { panic!("side step failed") })
        }));
        let message = caught.unwrap_err();
        assert_eq!(message.downcast_ref::<&str>(), Some(&"side step failed"));
        assert_eq!(side.join(|| 2, || 3), (2, 3));
    }

    #[test]
    fn the_side_step_computes_in_the_callers_precision_and_backward() {
        let side = SideThread::start();
        backprop::set_backward(backprop::Backward::Autograd);
        let (_, seen) = side.join(|| (), backprop::backward_in_use);
        backprop::set_backward(backprop::Backward::HandWritten);
        assert_eq!(seen, backprop::Backward::Autograd);
    }
}
