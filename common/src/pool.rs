//! Persistent worker threads for a job that is run once per tick (the world's vehicles).
//!
//! A [`Pool`] keeps `workers` threads parked on a condition variable between runs instead of
//! spawning and joining threads every tick (10 000 ticks per 1000 s at 10 Hz). Each
//! [`Pool::run`] publishes a new generation; the calling thread and the woken workers then
//! *claim* the job's tasks `0, 1, …, n − 1` in that order from one atomic counter (a task is
//! run by exactly one thread) until none is left, and the calling thread returns once every
//! task has completed. Which thread runs which task depends on timing, so a job must make its
//! result independent of it (the world keeps each task's output in the task's own slot and
//! merges the slots in task order).
//!
//! Claims are tagged with the generation (high 32 bits of the counter), so a worker that
//! woke late can never take a task of a later run for one of an earlier run. A worker that
//! is descheduled or slow costs nothing but its share: the other threads take the remaining
//! tasks. Nothing spins: threads that find no task left go back to the condition variable.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

/// Work that is split into numbered tasks.
pub trait Job: Send + Sync + 'static {
    /// How many tasks each run has (the same for every run).
    fn tasks(&self) -> usize;
    /// Runs task `task` (< [`Job::tasks`]); tasks claimed earlier may still be running on
    /// another thread.
    fn run(&self, task: usize);
}

/// A task panicked (a bug: the world's tasks never panic).
#[derive(Debug, thiserror::Error)]
#[error("a task of the worker pool panicked")]
pub struct Panicked;

/// Locks `m`, ignoring poisoning (a panicking task is reported by [`Pool::run`] itself).
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

struct Control {
    generation: u64,
    stop: bool,
}

struct Shared<J> {
    job: J,
    tasks: usize,
    /// (generation & 0xffff_ffff) << 32 | next task.
    claim: AtomicU64,
    control: Mutex<Control>,
    wake: Condvar,
    /// Tasks completed in the current run.
    done: Mutex<usize>,
    finished: Condvar,
    panicked: AtomicBool,
}

impl<J: Job> Shared<J> {
    /// Claims and runs tasks of generation `generation` until none is left.
    fn work(&self, generation: u64) {
        let tag = generation & 0xffff_ffff;
        loop {
            let v = self.claim.load(Ordering::Acquire);
            if v >> 32 != tag || (v & 0xffff_ffff) as usize >= self.tasks {
                return;
            }
            if self.claim.compare_exchange_weak(v, v + 1, Ordering::AcqRel, Ordering::Acquire).is_err() {
                continue;
            }
            let task = (v & 0xffff_ffff) as usize;
            if catch_unwind(AssertUnwindSafe(|| self.job.run(task))).is_err() {
                self.panicked.store(true, Ordering::Release);
            }
            let mut done = lock(&self.done);
            *done += 1;
            if *done == self.tasks {
                self.finished.notify_all();
            }
        }
    }
}

/// `workers` parked threads plus the calling thread, running one [`Job`] per [`Pool::run`].
pub struct Pool<J: Job> {
    shared: Arc<Shared<J>>,
    workers: Vec<JoinHandle<()>>,
    generation: u64,
}

impl<J: Job> Pool<J> {
    /// Starts `workers` threads (0: every task runs on the calling thread) named `name-N`.
    pub fn new(job: J, workers: usize, name: &str) -> std::io::Result<Self> {
        let tasks = job.tasks();
        let shared = Arc::new(Shared {
            job,
            tasks,
            claim: AtomicU64::new(u64::from(u32::MAX) << 32),
            control: Mutex::new(Control { generation: 0, stop: false }),
            wake: Condvar::new(),
            done: Mutex::new(0),
            finished: Condvar::new(),
            panicked: AtomicBool::new(false),
        });
        let mut pool = Pool { shared, workers: Vec::with_capacity(workers), generation: 0 };
        for w in 0..workers {
            let shared = Arc::clone(&pool.shared);
            let handle = std::thread::Builder::new().name(format!("{name}-{}", w + 1)).spawn(move || {
                let mut seen = 0;
                loop {
                    let generation = {
                        let mut c = lock(&shared.control);
                        while c.generation == seen && !c.stop {
                            c = shared.wake.wait(c).unwrap_or_else(std::sync::PoisonError::into_inner);
                        }
                        if c.stop {
                            return;
                        }
                        c.generation
                    };
                    seen = generation;
                    shared.work(generation);
                }
            })?;
            // On an error, the threads started so far are stopped by Drop.
            pool.workers.push(handle);
        }
        Ok(pool)
    }

    /// The job (to set up a run's inputs before [`Pool::run`], and read its outputs after).
    pub fn job(&self) -> &J {
        &self.shared.job
    }

    /// Number of worker threads (besides the calling thread).
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// Runs every task once, on the calling thread and the workers; returns when all are done.
    pub fn run(&mut self) -> Result<(), Panicked> {
        let s = &*self.shared;
        self.generation += 1;
        *lock(&s.done) = 0;
        s.claim.store((self.generation & 0xffff_ffff) << 32, Ordering::Release);
        if !self.workers.is_empty() {
            lock(&s.control).generation = self.generation;
            s.wake.notify_all();
        }
        s.work(self.generation);
        let mut done = lock(&s.done);
        while *done < s.tasks {
            done = s.finished.wait(done).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
        drop(done);
        if s.panicked.swap(false, Ordering::AcqRel) {
            return Err(Panicked);
        }
        Ok(())
    }
}

impl<J: Job> Drop for Pool<J> {
    fn drop(&mut self) {
        lock(&self.shared.control).stop = true;
        self.shared.wake.notify_all();
        for w in self.workers.drain(..) {
            // A worker only ends by returning (tasks' panics are caught).
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    struct Count {
        hits: Vec<AtomicUsize>,
    }

    impl Job for Count {
        fn tasks(&self) -> usize {
            self.hits.len()
        }
        fn run(&self, task: usize) {
            self.hits[task].fetch_add(1, Ordering::Relaxed);
            if task == 7 && self.hits[task].load(Ordering::Relaxed) == 3 {
                panic!("task 7 on its third run");
            }
        }
    }

    #[test]
    fn every_task_runs_exactly_once_per_run_and_a_panic_is_reported() {
        for workers in [0, 1, 3] {
            let job = Count { hits: (0..50).map(|_| AtomicUsize::new(0)).collect() };
            let mut pool = Pool::new(job, workers, "test").expect("pool");
            assert_eq!(pool.workers(), workers);
            for run in 1..=2 {
                pool.run().expect("no panic");
                assert!(pool.job().hits.iter().all(|h| h.load(Ordering::Relaxed) == run), "{workers} workers");
            }
            assert!(pool.run().is_err(), "task 7 panicked on the third run");
            pool.run().expect("the pool still works after a task panicked");
            assert!(pool.job().hits.iter().all(|h| h.load(Ordering::Relaxed) == 4));
        }
    }
}
