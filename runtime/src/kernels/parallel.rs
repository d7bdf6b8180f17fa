//! Task execution: a serial executor (always) and a persistent thread pool
//! (feature `std`), plus [`SharedMut`] for tasks that write disjoint parts of
//! one buffer.
//!
//! Determinism rule: callers split work into tasks whose boundaries depend
//! only on the problem size, never on the worker count, and every output
//! element is computed by exactly one task. Results are then bit-identical
//! for any number of threads. The worker id a task receives only selects a
//! per-worker scratch buffer.

use crate::error::{Error, Result};
use core::cell::UnsafeCell;
use core::marker::PhantomData;
use core::sync::atomic::{AtomicBool, Ordering};

/// Runs independent tasks, possibly in parallel.
///
/// # Safety
/// The kernels hand every task raw, unsynchronised access to its worker's
/// scratch ([`PerWorker::slot`]) and to its own part of shared outputs
/// ([`SharedMut::part`]), so an implementation must guarantee, for each
/// call of [`Executor::run`]:
/// * `task(i, w)` runs exactly once for every `i in 0..tasks`;
/// * every worker id `w` is `< workers()`, and two tasks with the same
///   worker id never run at the same time;
/// * `run` returns only after every task has finished.
///
/// [`Serial`] and `ThreadPool` (feature `std`) uphold this.
pub unsafe trait Executor: Sync {
    /// Number of workers; worker ids passed to tasks are `< workers()`.
    fn workers(&self) -> usize;
    /// Runs `task(i, worker)` once for every `i in 0..tasks` and returns when
    /// all have finished. A worker runs its tasks one after another.
    fn run(&self, tasks: usize, task: &(dyn Fn(usize, usize) + Sync));
}

/// Runs every task on the calling thread (worker 0). Never allocates.
#[derive(Clone, Copy, Debug, Default)]
pub struct Serial;

// SAFETY: every task runs once, in order, on the calling thread as worker 0.
unsafe impl Executor for Serial {
    fn workers(&self) -> usize {
        1
    }
    fn run(&self, tasks: usize, task: &(dyn Fn(usize, usize) + Sync)) {
        for i in 0..tasks {
            task(i, 0);
        }
    }
}

/// The error of a parallel run: tasks [`report`](TaskErrors::report) their
/// failures and the run returns the one of the lowest task index, so the
/// error (what and where) is the same for any thread count. No allocation;
/// a short spin lock guards the slot (taken only on failure).
pub struct TaskErrors {
    lock: AtomicBool,
    slot: UnsafeCell<Option<(usize, Error)>>,
}

// SAFETY: `slot` is only accessed while `lock` is held (`report`) or through
// `&mut self` / by value (`into_result`), so accesses never overlap.
unsafe impl Sync for TaskErrors {}

impl Default for TaskErrors {
    fn default() -> Self {
        Self::new()
    }
}

impl TaskErrors {
    /// No error yet.
    pub const fn new() -> Self {
        TaskErrors { lock: AtomicBool::new(false), slot: UnsafeCell::new(None) }
    }

    /// Records `error` of task `task`; keeps the lowest task's.
    pub fn report(&self, task: usize, error: Error) {
        while self.lock.compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed).is_err() {
            core::hint::spin_loop();
        }
        // SAFETY: the lock is held, so no other access to `slot` is live.
        let slot = unsafe { &mut *self.slot.get() };
        if slot.is_none_or(|(t, _)| task < t) {
            *slot = Some((task, error));
        }
        self.lock.store(false, Ordering::Release);
    }

    /// `Err` with the lowest failing task's error, `Ok` when none failed.
    pub fn into_result(self) -> Result<()> {
        match self.slot.into_inner() {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }
}

/// A mutable slice that several tasks may write through at the same time,
/// each to a part no other task touches.
pub struct SharedMut<'a, T> {
    ptr: *mut T,
    len: usize,
    _life: PhantomData<&'a mut [T]>,
}

// SAFETY: a SharedMut only hands out sub-slices through `unsafe fn part`, whose
// contract makes concurrent parts disjoint; sending `T` between threads is
// then as safe as sending `&mut [T]`, which requires `T: Send`.
unsafe impl<T: Send> Sync for SharedMut<'_, T> {}
// SAFETY: as above; the wrapper is a `&mut [T]` in disguise.
unsafe impl<T: Send> Send for SharedMut<'_, T> {}

impl<'a, T> SharedMut<'a, T> {
    /// Wraps `slice` for the duration of its borrow.
    pub fn new(slice: &'a mut [T]) -> Self {
        SharedMut { ptr: slice.as_mut_ptr(), len: slice.len(), _life: PhantomData }
    }

    /// Total length in elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The raw base pointer (for kernels that write disjoint elements).
    pub fn as_ptr(&self) -> *mut T {
        self.ptr
    }

    /// The elements `start..start + len`, clamped to the slice's end.
    ///
    /// # Safety
    /// While the returned slice lives, no other call may return a slice
    /// overlapping it (tasks must write disjoint ranges).
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn part(&self, start: usize, len: usize) -> &mut [T] {
        let start = start.min(self.len);
        let len = len.min(self.len - start);
        // SAFETY: the range lies inside the wrapped slice (clamped above), the
        // borrow `'a` keeps it alive, and the caller guarantees exclusivity.
        unsafe { core::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }
}

/// Per-worker scratch: slot `w` is `data[w stride .. (w + 1) stride]`.
///
/// A `PerWorker` is deliberately not `Sync`: one kernel call at a time uses
/// it, from the thread that owns it, and hands its tasks the [`Slots`] view
/// for that one executor run. (Two threads sharing one `PerWorker` would
/// both give their worker 0 the same slot.)
pub struct PerWorker<'a, T> {
    shared: SharedMut<'a, T>,
    stride: usize,
    _one_thread: PhantomData<core::cell::Cell<()>>,
}

impl<'a, T> PerWorker<'a, T> {
    /// Splits `data` into `workers` equal slots (a remainder is unused).
    pub fn new(data: &'a mut [T], workers: usize) -> Self {
        let stride = data.len() / workers.max(1);
        PerWorker { shared: SharedMut::new(data), stride, _one_thread: PhantomData }
    }

    /// Elements per slot.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The slots as the tasks of one executor run see them.
    pub fn slots(&self) -> Slots<'_, T> {
        Slots { shared: &self.shared, stride: self.stride }
    }
}

/// The slots of a [`PerWorker`] for the tasks of one executor run (`Sync`,
/// so a task closure can hold it).
pub struct Slots<'s, T> {
    shared: &'s SharedMut<'s, T>,
    stride: usize,
}

impl<T> Clone for Slots<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Slots<'_, T> {}

impl<'s, T> Slots<'s, T> {
    /// Elements per slot.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Slot `w` (empty if `w` is out of range).
    ///
    /// # Safety
    /// At most one slice of slot `w` may be alive at a time. Within one
    /// [`Executor::run`] a worker id is on one thread at a time (the trait's
    /// contract), and the `PerWorker` behind these slots serves one run at a
    /// time (it is not `Sync`), so a task may take its worker's slot.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slot(&self, w: usize) -> &'s mut [T] {
        // SAFETY: distinct workers get disjoint ranges; the caller upholds
        // exclusivity within a worker.
        unsafe { self.shared.part(w * self.stride, self.stride) }
    }
}

/// A value that the one task of its index takes (see [`run_each`]).
struct TakeOnce<T>(UnsafeCell<Option<T>>);

// SAFETY: slot `i` is only touched by task `i`, which the `Executor`
// contract runs exactly once, and by `run_each` before / after the run.
unsafe impl<T: Send> Sync for TakeOnce<T> {}

impl<T> TakeOnce<T> {
    /// # Safety
    /// At most one thread calls this at a time (one task per index).
    unsafe fn take(&self) -> Option<T> {
        // SAFETY: the caller guarantees exclusive access.
        unsafe { (*self.0.get()).take() }
    }
}

/// Runs `work(item, result)` for every item with its result slot (in
/// pairs, the shorter of the two counts), as the tasks of one run on
/// `exec`: in parallel when it has several workers, in order on the caller
/// otherwise. Never allocates (`N` is the item capacity).
pub fn run_each<I: Send, R: Send, const N: usize>(
    exec: &dyn Executor,
    items: heapless::Vec<I, N>,
    results: &mut [R],
    work: impl Fn(I, &mut R) + Sync,
) {
    if exec.workers() <= 1 || items.len() <= 1 {
        for (item, slot) in items.into_iter().zip(results.iter_mut()) {
            work(item, slot);
        }
        return;
    }
    let jobs: heapless::Vec<TakeOnce<(I, &mut R)>, N> =
        items.into_iter().zip(results.iter_mut()).map(|job| TakeOnce(UnsafeCell::new(Some(job)))).collect();
    exec.run(jobs.len(), &|i, _| {
        // SAFETY: task i is the only one reading slot i.
        if let Some((item, slot)) = jobs.get(i).and_then(|j| unsafe { j.take() }) {
            work(item, slot);
        }
    });
}

/// Runs `a` and `b` as two tasks of one run on `exec` (in parallel when it
/// has several workers and `parallel` is set; `a` then `b` otherwise).
pub fn join(exec: &dyn Executor, parallel: bool, a: impl FnOnce() + Send, b: impl FnOnce() + Send) {
    if !parallel || exec.workers() <= 1 {
        a();
        b();
        return;
    }
    let (a, b) = (TakeOnce(UnsafeCell::new(Some(a))), TakeOnce(UnsafeCell::new(Some(b))));
    exec.run(2, &|i, _| {
        // SAFETY: task 0 is the only one taking `b`, task 1 the only one taking `a`.
        unsafe {
            if i == 0 {
                if let Some(b) = b.take() {
                    b();
                }
            } else if let Some(a) = a.take() {
                a();
            }
        }
    });
}

#[cfg(feature = "std")]
pub use pool::ThreadPool;

#[cfg(feature = "std")]
mod pool {
    use super::Executor;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::{Arc, Condvar, Mutex, MutexGuard};
    use std::thread::JoinHandle;

    /// The task of the current run with its lifetime erased. It is only
    /// dereferenced between the start of `run` and the moment `run` has seen
    /// every worker finish, while the real borrow is alive.
    #[derive(Clone, Copy)]
    struct Job(*const (dyn Fn(usize, usize) + Sync + 'static));
    // SAFETY: the pointee is `Sync` (shared calls from several threads are
    // allowed) and `run` keeps it alive while any worker may use it.
    unsafe impl Send for Job {}

    struct State {
        generation: u64,
        job: Option<Job>,
        tasks: usize,
        busy: usize,
        shutdown: bool,
        /// A task of the current run panicked on a worker thread.
        panicked: bool,
    }

    struct Shared {
        state: Mutex<State>,
        start: Condvar,
        done: Condvar,
        next: AtomicUsize,
    }

    impl Shared {
        fn lock(&self) -> MutexGuard<'_, State> {
            // A poisoned lock only means a task panicked; the state stays valid.
            self.state.lock().unwrap_or_else(|e| e.into_inner())
        }
        /// Claims and runs tasks until none is left.
        fn work(&self, job: Job, tasks: usize, worker: usize) {
            loop {
                let i = self.next.fetch_add(1, Ordering::Relaxed);
                if i >= tasks {
                    break;
                }
                // SAFETY: see `Job`; `run` waits for this worker before returning.
                unsafe { (*job.0)(i, worker) };
            }
        }
    }

    /// Marks a worker finished even if its task panicked, so `run` never waits forever.
    struct Finish<'a>(&'a Shared);
    impl Drop for Finish<'_> {
        fn drop(&mut self) {
            let mut st = self.0.lock();
            st.busy -= 1;
            if st.busy == 0 {
                self.0.done.notify_all();
            }
        }
    }

    /// A fixed set of worker threads, created once. [`Executor::run`] hands
    /// them a task without allocating (futex-based `Mutex`/`Condvar`), so a
    /// forward pass on a pool performs no heap allocation.
    ///
    /// One run uses the workers at a time: a run started while another is
    /// in progress (from a second thread sharing the pool, or from inside a
    /// task) runs its tasks serially on its own calling thread as worker 0,
    /// with the same results.
    pub struct ThreadPool {
        shared: Arc<Shared>,
        handles: Vec<JoinHandle<()>>,
        workers: usize,
        /// Held for the whole of a parallel run.
        running: Mutex<()>,
    }

    impl core::fmt::Debug for ThreadPool {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "ThreadPool({} workers)", self.workers)
        }
    }

    impl ThreadPool {
        /// A pool of `threads` workers in total (the calling thread is one of
        /// them, so `threads - 1` are spawned; 0 is treated as 1).
        pub fn new(threads: usize) -> std::io::Result<Self> {
            let workers = threads.max(1);
            let shared = Arc::new(Shared {
                state: Mutex::new(State {
                    generation: 0,
                    job: None,
                    tasks: 0,
                    busy: 0,
                    shutdown: false,
                    panicked: false,
                }),
                start: Condvar::new(),
                done: Condvar::new(),
                next: AtomicUsize::new(0),
            });
            let mut handles = Vec::with_capacity(workers - 1);
            for id in 1..workers {
                let sh = Arc::clone(&shared);
                let h =
                    std::thread::Builder::new().name(format!("semradiff-{id}")).spawn(move || worker_loop(&sh, id))?;
                handles.push(h);
            }
            Ok(ThreadPool { shared, handles, workers, running: Mutex::new(()) })
        }
    }

    fn worker_loop(sh: &Shared, id: usize) {
        let mut seen = 0u64;
        loop {
            let (job, tasks) = {
                let mut st = sh.lock();
                while st.generation == seen && !st.shutdown {
                    st = sh.start.wait(st).unwrap_or_else(|e| e.into_inner());
                }
                if st.shutdown {
                    return;
                }
                seen = st.generation;
                match st.job {
                    Some(j) => (j, st.tasks),
                    None => continue,
                }
            };
            let _finish = Finish(sh);
            // A panicking task must not take the worker down (the pool would
            // wait for it forever); the caller re-raises it instead.
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| sh.work(job, tasks, id)));
            if r.is_err() {
                sh.lock().panicked = true;
            }
        }
    }

    // SAFETY: `running` admits one parallel run at a time (any other runs
    // serially on its caller as worker 0); within a run each worker thread
    // (the caller is worker 0, spawned thread `id` is worker `id`) claims task
    // indices from one atomic counter, so every index runs once and a worker
    // id is only ever on one thread; `run` waits until `busy` is 0.
    unsafe impl Executor for ThreadPool {
        fn workers(&self) -> usize {
            self.workers
        }

        fn run(&self, tasks: usize, task: &(dyn Fn(usize, usize) + Sync)) {
            let serial = || {
                for i in 0..tasks {
                    task(i, 0);
                }
            };
            if self.workers == 1 || tasks <= 1 {
                return serial();
            }
            // A task that panicked on the caller's thread poisons the lock;
            // the pool's state is still consistent (`Wait` restored it).
            let _running = match self.running.try_lock() {
                Ok(g) => g,
                Err(std::sync::TryLockError::Poisoned(e)) => e.into_inner(),
                Err(std::sync::TryLockError::WouldBlock) => return serial(),
            };
            // SAFETY: only the lifetime is erased (same fat pointer layout); the
            // wait below keeps `task` borrowed until no worker can touch it.
            let job = Job(unsafe {
                core::mem::transmute::<
                    *const (dyn Fn(usize, usize) + Sync + '_),
                    *const (dyn Fn(usize, usize) + Sync + 'static),
                >(task as *const _)
            });
            {
                let mut st = self.shared.lock();
                self.shared.next.store(0, core::sync::atomic::Ordering::Relaxed);
                st.job = Some(job);
                st.tasks = tasks;
                st.busy = self.workers - 1;
                st.generation += 1;
                self.shared.start.notify_all();
            }
            /// Waits for the workers even when the caller's own share panics.
            struct Wait<'a>(&'a Shared);
            impl Drop for Wait<'_> {
                fn drop(&mut self) {
                    let mut st = self.0.lock();
                    while st.busy > 0 {
                        st = self.0.done.wait(st).unwrap_or_else(|e| e.into_inner());
                    }
                    st.job = None;
                }
            }
            {
                let _wait = Wait(&self.shared);
                self.shared.work(job, tasks, 0);
            }
            let mut st = self.shared.lock();
            if core::mem::take(&mut st.panicked) {
                drop(st);
                // Tasks never panic by design; re-raise a bug on the caller.
                std::panic::resume_unwind(Box::new("a task panicked on a worker thread"));
            }
        }
    }

    impl Drop for ThreadPool {
        fn drop(&mut self) {
            self.shared.lock().shutdown = true;
            self.shared.start.notify_all();
            for h in self.handles.drain(..) {
                let _ = h.join();
            }
        }
    }
}

// `PerWorker` must not be `Sync`: two threads sharing one would both give
// their worker 0 the same slot. (Fails to compile if it were: the trait
// call below would then be ambiguous between the two impls.)
#[cfg(test)]
const _: () = {
    trait AmbiguousIfSync<A> {
        fn check() {}
    }
    impl<T: ?Sized> AmbiguousIfSync<()> for T {}
    impl<T: ?Sized + Sync> AmbiguousIfSync<u8> for T {}
    let _ = <PerWorker<'static, f32> as AmbiguousIfSync<_>>::check;
};

#[cfg(test)]
mod tests {
    use super::*;
    use core::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn the_lowest_failing_task_names_the_error() {
        let pool = ThreadPool::new(2).unwrap();
        for exec in [&Serial as &dyn Executor, &pool] {
            let errors = TaskErrors::new();
            exec.run(100, &|i, _| {
                if i % 7 == 3 {
                    errors.report(i, Error::ShapeMismatch { what: "task", expected: i, got: 0 });
                }
            });
            assert_eq!(errors.into_result(), Err(Error::ShapeMismatch { what: "task", expected: 3, got: 0 }));
        }
        assert_eq!(TaskErrors::new().into_result(), Ok(()));
    }

    #[test]
    fn serial_runs_every_task_once() {
        let hits = AtomicUsize::new(0);
        Serial.run(17, &|i, w| {
            assert_eq!(w, 0);
            hits.fetch_add(i + 1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 17 * 18 / 2);
    }

    #[test]
    fn a_panicking_task_reaches_the_caller_and_the_pool_survives() {
        let pool = ThreadPool::new(2).unwrap();
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            pool.run(64, &|i, _| {
                if i == 40 {
                    panic!("boom");
                }
            })
        }));
        assert!(r.is_err());
        let hits = AtomicUsize::new(0);
        pool.run(10, &|_, _| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 10);
    }

    #[test]
    fn a_pool_shared_by_threads_and_nested_runs_keep_the_contract() {
        // Two threads drive one pool at once, and tasks start nested runs:
        // every task of every run must run exactly once, with worker ids of
        // one run never on two threads at a time.
        let pool = ThreadPool::new(2).unwrap();
        std::thread::scope(|s| {
            for t in 0..2usize {
                let pool = &pool;
                s.spawn(move || {
                    for round in 0..200 {
                        let hits: std::vec::Vec<AtomicUsize> = (0..64).map(|_| AtomicUsize::new(0)).collect();
                        let in_use = [AtomicUsize::new(0), AtomicUsize::new(0)];
                        pool.run(64, &|i, w| {
                            assert_eq!(in_use[w].fetch_add(1, Ordering::SeqCst), 0, "worker {w} on two threads");
                            hits[i].fetch_add(1, Ordering::SeqCst);
                            if i == 7 && round % 20 == t {
                                // Serial while the pool is busy, parallel when it is free.
                                let inner = AtomicUsize::new(0);
                                pool.run(5, &|_, w2| {
                                    assert!(w2 < 2);
                                    inner.fetch_add(1, Ordering::SeqCst);
                                });
                                assert_eq!(inner.load(Ordering::SeqCst), 5);
                            }
                            in_use[w].fetch_sub(1, Ordering::SeqCst);
                        });
                        assert!(hits.iter().all(|h| h.load(Ordering::SeqCst) == 1), "thread {t} round {round}");
                    }
                });
            }
        });
    }

    #[test]
    fn pool_runs_every_task_once_and_disjoint_writes_land() {
        let pool = ThreadPool::new(3).unwrap();
        for round in 0..50 {
            let mut out = vec![0usize; 1000];
            let shared = SharedMut::new(&mut out);
            pool.run(100, &|i, w| {
                assert!(w < 3);
                // SAFETY: task i owns elements 10 i .. 10 i + 10.
                let part = unsafe { shared.part(i * 10, 10) };
                for (j, v) in part.iter_mut().enumerate() {
                    *v = i * 10 + j + round;
                }
            });
            assert!(out.iter().enumerate().all(|(j, &v)| v == j + round));
        }
    }
}
