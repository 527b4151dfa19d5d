//! Fit jobs: the state machine ([`state`]), the workers that claim and run them, the
//! reaper that re-queues jobs whose worker died, and the janitor that enforces retention.
//!
//! A worker claims a job with a lease and renews it every third of the lease while the
//! fit runs on the fit pool. The attempt writes its files into its own directory and
//! publishes them in the transaction that marks the job succeeded, which succeeds only
//! if the attempt still holds the lease: two attempts never publish two results.

pub mod state;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use facefit_core::photo::PhotoLimits;

use crate::dto::FitRequest;
use crate::fit::RunError;
use crate::http::AppState;
use crate::http::problem;
use crate::storage::{Claimed, Outcome, hex, now_ms, random_bytes};
use state::Status;

/// Starts the workers, the reaper and the janitor.
pub fn spawn(app: &AppState) -> Vec<tokio::task::JoinHandle<()>> {
    let process = hex(&random_bytes::<4>());
    let mut tasks: Vec<_> = (0..app.config.worker_count())
        .map(|i| {
            let name = format!("{}-{process}-{i}", std::process::id());
            tokio::spawn(worker(app.clone(), name, i))
        })
        .collect();
    tasks.push(tokio::spawn(reaper(app.clone())));
    tasks.push(tokio::spawn(janitor(app.clone())));
    tasks
}

async fn worker(app: AppState, name: String, pool: usize) {
    let mut shutdown = app.shutdown.clone();
    loop {
        if *shutdown.borrow() {
            return;
        }
        match app.store.claim(&name, app.config.lease()).await {
            Ok(Some(job)) => {
                tracing::info!(job = %job.id, attempt = job.attempt, worker = %name, "fit started");
                attempt(&app, &name, job, pool).await;
            }
            Ok(None) => {
                tokio::select! {
                    () = app.wake.notified() => {}
                    () = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "claiming a job");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// What the fit of one attempt produced.
type Produced = Result<Vec<String>, RunError>;

/// Runs one attempt of a claimed job to its end.
async fn attempt(app: &AppState, worker: &str, job: Claimed, pool: usize) {
    let cancel = Arc::new(AtomicBool::new(false));
    let alone = {
        let mut running = app.running.lock().unwrap_or_else(|e| e.into_inner());
        running.insert(job.id.clone(), cancel.clone());
        running.len() == 1
    };
    let pools = &app.fit_pools[pool];
    let pool = if alone { &pools.wide } else { &pools.narrow };
    run_attempt(app, worker, &job, &cancel, pool).await;
    let mut running = app.running.lock().unwrap_or_else(|e| e.into_inner());
    // Another attempt of the same job may have registered since (this one lost its lease).
    if running
        .get(&job.id)
        .is_some_and(|c| Arc::ptr_eq(c, &cancel))
    {
        running.remove(&job.id);
    }
}

/// Runs blocking file work off the reactor; `None` if it panicked.
async fn blocking<T: Send + 'static>(work: impl FnOnce() -> T + Send + 'static) -> Option<T> {
    tokio::task::spawn_blocking(work).await.ok()
}

async fn run_attempt(
    app: &AppState,
    worker: &str,
    job: &Claimed,
    cancel: &Arc<AtomicBool>,
    pool: &rayon::ThreadPool,
) {
    let progress: Arc<Mutex<Option<(String, f64)>>> = Arc::default();
    let out = app.blobs.attempt_dir(&job.id, job.attempt);
    // Attempts that died before publishing left their files: this one starts clean.
    let blobs = app.blobs.clone();
    let id = job.id.clone();
    if let Some(Err(e)) = blocking(move || blobs.erase_attempts_except(&id, None)).await {
        tracing::warn!(job = %job.id, error = %e, "erasing earlier attempts");
    }

    let (send, mut receive) = tokio::sync::oneshot::channel::<Produced>();
    {
        let work = Work {
            request: job.request.clone(),
            photos: app.blobs.photos_dir(&job.id),
            out: out.clone(),
            limits: PhotoLimits {
                max_bytes: app.config.limits.photo_bytes,
                max_pixels: app.config.limits.photo_pixels,
                ..PhotoLimits::default()
            },
            cancel: cancel.clone(),
            progress: progress.clone(),
        };
        pool.spawn(move || {
            let produced = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work.run()))
                .unwrap_or_else(|panic| {
                    let what = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_default();
                    Err(RunError::Internal(anyhow::anyhow!(
                        "the fit panicked: {what}"
                    )))
                });
            let _ = send.send(produced);
        });
    }

    let lease = app.config.lease();
    // Renewed every third of the lease, and at least every second so progress and
    // cancel requests from other processes are seen promptly.
    let mut beat = tokio::time::interval((lease / 3).min(Duration::from_secs(1)));
    beat.tick().await;
    let mut shutdown = app.shutdown.clone();
    let mut deadline: Option<tokio::time::Instant> = None;
    let mut lost = false;
    let produced = loop {
        tokio::select! {
            produced = &mut receive => {
                break produced.unwrap_or_else(|_| Err(RunError::Internal(anyhow::anyhow!("the fit pool dropped the job"))));
            }
            _ = beat.tick() => {
                let p = progress.lock().unwrap_or_else(|e| e.into_inner()).clone();
                match app.store.heartbeat(&job.id, worker, job.attempt, lease, p.as_ref().map(|(s, f)| (s.as_str(), *f))).await {
                    Ok(Some(cancel_requested)) => {
                        if cancel_requested {
                            cancel.store(true, Ordering::Relaxed);
                        }
                    }
                    Ok(None) => {
                        tracing::warn!(job = %job.id, attempt = job.attempt, "lease lost; abandoning the attempt");
                        lost = true;
                        cancel.store(true, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(job = %job.id, error = %e, "renewing the lease"),
                }
            }
            _ = shutdown.changed(), if deadline.is_none() => {
                deadline = Some(tokio::time::Instant::now() + Duration::from_secs_f64(app.config.shutdown_grace_s));
            }
            () = sleep_until(deadline), if deadline.is_some() => {
                // Out of time: give the job back to the queue (another process, or this
                // one after a restart, runs it again) and leave the fit to be discarded.
                // (The fit erases its own files when it stops.)
                cancel.store(true, Ordering::Relaxed);
                let status = finish(app, worker, job, Outcome::Released).await;
                tracing::info!(job = %job.id, "shutting down: job released");
                if let Some(status) = status.filter(|s| s.is_final()) {
                    finished(app, &job.id, status).await;
                }
                return;
            }
        }
    };
    if lost {
        discard(app, &job.id, &out).await;
        return;
    }
    let outcome = match produced {
        Ok(files) => Outcome::Succeeded { files },
        Err(RunError::Cancelled) if deadline.is_some() && !cancel_requested(app, job).await => {
            Outcome::Released
        }
        Err(RunError::Cancelled) => Outcome::Canceled,
        Err(RunError::Input(bad)) => Outcome::BadInput {
            problem: problem::stored(
                "invalid-request",
                "The photos and landmarks cannot be fitted",
                &bad.0,
            ),
        },
        Err(RunError::Internal(e)) => {
            tracing::error!(job = %job.id, attempt = job.attempt, error = %format!("{e:#}"), "fit failed");
            Outcome::Transient {
                problem: problem::stored("fit-failed", "The fit failed", &format!("{e:#}")),
            }
        }
    };
    let status = finish(app, worker, job, outcome).await;
    match status {
        None => discard(app, &job.id, &out).await,
        Some(Status::Succeeded) => {
            let blobs = app.blobs.clone();
            let (id, n) = (job.id.clone(), job.attempt);
            blocking(move || blobs.erase_attempts_except(&id, Some(n))).await;
        }
        Some(_) => {
            let blobs = app.blobs.clone();
            blocking(move || blobs.erase(&out)).await;
        }
    }
    if let Some(status) = status.filter(|s| s.is_final()) {
        finished(app, &job.id, status).await;
    }
}

/// Drops the files of an attempt that lost its job: its own directory, or the whole job
/// directory when the job was erased (DELETE) while the attempt ran.
async fn discard(app: &AppState, id: &str, out: &Path) {
    let erased = matches!(app.store.job_by_id(id).await, Ok(None));
    let blobs = app.blobs.clone();
    let (id, out) = (id.to_string(), out.to_path_buf());
    blocking(move || {
        if erased {
            blobs.erase_job(&id)
        } else {
            blobs.erase(&out)
        }
    })
    .await;
}

async fn cancel_requested(app: &AppState, job: &Claimed) -> bool {
    matches!(app.store.job_by_id(&job.id).await, Ok(Some(j)) if j.cancel_requested)
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

async fn finish(app: &AppState, worker: &str, job: &Claimed, outcome: Outcome) -> Option<Status> {
    let c = &app.config.jobs;
    match app
        .store
        .finish(
            &job.id,
            worker,
            job.attempt,
            &outcome,
            c.max_attempts,
            Duration::from_secs_f64(c.retry_backoff_s),
        )
        .await
    {
        Ok(status) => {
            if let Some(s) = status {
                tracing::info!(job = %job.id, attempt = job.attempt, status = %s, "attempt ended");
                if s.is_final() {
                    metrics::counter!("facefit_fits_finished_total", "status" => s.name())
                        .increment(1);
                }
            } else {
                tracing::warn!(job = %job.id, attempt = job.attempt, "attempt ended without the lease; its result is discarded");
            }
            status
        }
        Err(e) => {
            // The lease runs out and the job is retried.
            tracing::error!(job = %job.id, error = %e, "recording the end of an attempt");
            None
        }
    }
}

/// Clean-up once a job reached a final status (its webhook was queued with the status):
/// the files of attempts that were not published and, with the default retention, the
/// photos. The janitor does the same for jobs whose process died before this ran.
pub async fn finished(app: &AppState, id: &str, status: Status) {
    if status != Status::Succeeded {
        let blobs = app.blobs.clone();
        let job = id.to_string();
        blocking(move || blobs.erase_attempts_except(&job, None)).await;
    }
    if app.config.retention.photos_s == 0.0 {
        erase_photos(app, id).await;
    }
}

async fn erase_photos(app: &AppState, id: &str) {
    let blobs = app.blobs.clone();
    let dir = blobs.photos_dir(id);
    match blocking(move || blobs.erase(&dir)).await {
        Some(Ok(())) => {
            if let Err(e) = app.store.mark_photos_erased(id).await {
                tracing::warn!(job = %id, error = %e, "recording erased photos");
            }
        }
        Some(Err(e)) => tracing::error!(job = %id, error = %e, "erasing photos"),
        None => {}
    }
}

/// Re-queues jobs whose lease expired (their worker crashed, was killed or hangs).
async fn reaper(app: AppState) {
    let period = (app.config.lease() / 4).max(Duration::from_millis(250));
    let mut shutdown = app.shutdown.clone();
    loop {
        match app.store.reap_expired(app.config.jobs.max_attempts).await {
            Ok(done) => {
                for f in done {
                    finished(&app, &f.id, f.status).await;
                }
                app.wake.notify_waiters();
            }
            Err(e) => tracing::error!(error = %e, "re-queuing expired jobs"),
        }
        tokio::select! {
            () = tokio::time::sleep(period) => {}
            _ = shutdown.changed() => return,
        }
    }
}

/// Erases photos past their retention, jobs past theirs, and old idempotency keys.
async fn janitor(app: AppState) {
    let mut shutdown = app.shutdown.clone();
    loop {
        let now = now_ms();
        let r = &app.config.retention;
        if let Ok(ids) = app
            .store
            .photos_due(now - (r.photos_s * 1000.0) as i64)
            .await
        {
            for id in ids {
                erase_photos(&app, &id).await;
            }
        }
        if let Ok(jobs) = app
            .store
            .expired_jobs(now - (r.results_s * 1000.0) as i64)
            .await
        {
            for (tenant, id) in jobs {
                if app.store.delete_job(&tenant, &id).await.is_ok() {
                    let _ = app.blobs.erase_job(&id);
                }
            }
        }
        let _ = app
            .store
            .expire_idempotency(now - (r.idempotency_s * 1000.0) as i64)
            .await;
        sweep_orphans(&app).await;
        tokio::select! {
            () = tokio::time::sleep(Duration::from_secs(30)) => {}
            _ = shutdown.changed() => return,
        }
    }
}

/// Erases job directories that have no job row and were not touched for ten leases (or
/// ten minutes, if longer): what a crash between storing photos and committing the row,
/// or a worker that died after its job was deleted, left behind.
async fn sweep_orphans(app: &AppState) {
    let age = (app.config.lease() * 10).max(Duration::from_secs(600));
    let blobs = app.blobs.clone();
    let Some(Ok(candidates)) =
        blocking(move || blobs.job_dirs_older_than(std::time::SystemTime::now() - age)).await
    else {
        return;
    };
    let Ok(orphans) = app.store.missing_jobs(&candidates).await else {
        return;
    };
    for id in orphans {
        tracing::info!(job = %id, "erasing the files of a job with no row");
        let blobs = app.blobs.clone();
        blocking(move || blobs.erase_job(&id)).await;
    }
}

/// One attempt's fit, run on the fit pool.
struct Work {
    request: String,
    photos: PathBuf,
    out: PathBuf,
    limits: PhotoLimits,
    cancel: Arc<AtomicBool>,
    progress: Arc<Mutex<Option<(String, f64)>>>,
}

impl Work {
    /// The fit; on any failure (cancellation included) its files are erased here, after
    /// the last write, so nothing half-written outlives a stopped attempt.
    fn run(self) -> Produced {
        let out = self.out.clone();
        let produced = self.fit();
        if produced.is_err() {
            let _ = std::fs::remove_dir_all(&out);
        }
        produced
    }

    fn fit(self) -> Produced {
        let request: FitRequest =
            serde_json::from_str(&self.request).context("the stored request does not parse")?;
        let options = crate::fit::options(&request)?;
        let decode = Instant::now();
        let input = crate::fit::input(&request, &self.limits, |i, name| {
            std::fs::read(self.photos.join(name)).with_context(|| format!("reading photo {i}"))
        })
        .map_err(|e| match e.downcast::<crate::cli::BadInput>() {
            Ok(bad) => RunError::Input(bad),
            Err(e) => RunError::Internal(e),
        })?;
        let decode_s = decode.elapsed().as_secs_f64();
        if self.cancel.load(Ordering::Relaxed) {
            return Err(RunError::Cancelled);
        }
        crate::fit::run(
            &request,
            &input,
            &options,
            &self.out,
            decode_s,
            |stage, fraction| {
                *self.progress.lock().unwrap_or_else(|e| e.into_inner()) =
                    Some((stage.to_string(), fraction));
                !self.cancel.load(Ordering::Relaxed)
            },
        )?;
        let mut files = Vec::new();
        list_files(&self.out, &self.out, &mut files).context("listing the results")?;
        files.sort();
        Ok(files)
    }
}

fn list_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            list_files(root, &path, out)?;
        } else if let Ok(rel) = path.strip_prefix(root) {
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

/// Lowers the calling thread's CPU priority (nice 10), so that the HTTP reactor wins the
/// cores whenever it has work.
pub fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority only reads its arguments; `gettid` names the calling thread.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 10);
    }
}
