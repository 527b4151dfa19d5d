//! The metadata store: jobs, their attempts, API keys, idempotency keys and webhook
//! deliveries, in SQLite (WAL, `synchronous = FULL`: a commit is on disk before the
//! client hears of it).
//!
//! Writes go through one connection with `BEGIN IMMEDIATE`, so they never deadlock
//! against each other inside the process, and wait (busy timeout) on other processes such
//! as `facefit keys create`; reads use a pool. Every status change is a transition of
//! [`crate::jobs::state`], applied with a `WHERE status = …` guard.

pub mod blobs;

use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};

use crate::jobs::state::{self, Event, Facts, Status};

pub use blobs::Blobs;

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// `n` random bytes from the operating system.
pub fn random_bytes<const N: usize>() -> [u8; N] {
    let mut bytes = [0u8; N];
    getrandom::fill(&mut bytes).expect("the operating system's random source");
    bytes
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

const SCHEMA: &[&str] = &[
    "CREATE TABLE IF NOT EXISTS api_keys (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL,
        secret_sha256 BLOB NOT NULL,
        created_at INTEGER NOT NULL
    )",
    "CREATE TABLE IF NOT EXISTS jobs (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL,
        status TEXT NOT NULL,
        request TEXT NOT NULL,
        created_at INTEGER NOT NULL,
        updated_at INTEGER NOT NULL,
        started_at INTEGER,
        finished_at INTEGER,
        run_after INTEGER NOT NULL,
        attempts INTEGER NOT NULL DEFAULT 0,
        releases INTEGER NOT NULL DEFAULT 0,
        lease_owner TEXT,
        lease_expires_at INTEGER,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        stage TEXT,
        fraction REAL NOT NULL DEFAULT 0,
        error TEXT,
        result_attempt INTEGER,
        result_files TEXT,
        photos_erased INTEGER NOT NULL DEFAULT 0
    )",
    "CREATE INDEX IF NOT EXISTS jobs_queue ON jobs (status, run_after)",
    "CREATE INDEX IF NOT EXISTS jobs_tenant ON jobs (tenant, created_at, id)",
    "CREATE TABLE IF NOT EXISTS attempts (
        job_id TEXT NOT NULL,
        attempt INTEGER NOT NULL,
        worker TEXT NOT NULL,
        started_at INTEGER NOT NULL,
        ended_at INTEGER,
        outcome TEXT,
        PRIMARY KEY (job_id, attempt)
    )",
    "CREATE TABLE IF NOT EXISTS idempotency (
        tenant TEXT NOT NULL,
        key TEXT NOT NULL,
        body_sha256 BLOB NOT NULL,
        job_id TEXT NOT NULL,
        created_at INTEGER NOT NULL,
        PRIMARY KEY (tenant, key)
    )",
    "CREATE TABLE IF NOT EXISTS webhook_deliveries (
        id TEXT PRIMARY KEY,
        job_id TEXT NOT NULL,
        url TEXT NOT NULL,
        secret TEXT NOT NULL,
        event TEXT NOT NULL,
        payload TEXT,
        attempts INTEGER NOT NULL DEFAULT 0,
        next_attempt_at INTEGER NOT NULL,
        state TEXT NOT NULL,
        last_error TEXT
    )",
    "CREATE INDEX IF NOT EXISTS webhook_due ON webhook_deliveries (state, next_attempt_at)",
];

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("database holds an invalid value: {0}")]
    Corrupt(String),
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// A job row as the API shows it.
#[derive(Debug, Clone)]
pub struct Job {
    pub id: String,
    pub status: Status,
    pub created_at: i64,
    pub updated_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub attempts: i64,
    pub cancel_requested: bool,
    pub stage: Option<String>,
    pub fraction: f64,
    /// A problem document (JSON) when the job failed.
    pub error: Option<String>,
    pub result_attempt: Option<i64>,
    /// The published files (JSON array of relative paths).
    pub result_files: Option<String>,
    pub photos_erased: bool,
}

/// `SELECT` of every job column, followed by the rest of the statement.
macro_rules! select_job {
    ($rest:literal) => {
        concat!(
            "SELECT id, status, created_at, updated_at, started_at, ",
            "finished_at, attempts, cancel_requested, stage, fraction, error, ",
            "result_attempt, result_files, photos_erased FROM jobs ",
            $rest
        )
    };
}

impl Job {
    fn from_row(row: &SqliteRow) -> Result<Job> {
        let status: String = row.try_get("status")?;
        Ok(Job {
            id: row.try_get("id")?,
            status: Status::from_str(&status).map_err(StoreError::Corrupt)?,
            created_at: row.try_get("created_at")?,
            updated_at: row.try_get("updated_at")?,
            started_at: row.try_get("started_at")?,
            finished_at: row.try_get("finished_at")?,
            attempts: row.try_get("attempts")?,
            cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            stage: row.try_get("stage")?,
            fraction: row.try_get("fraction")?,
            error: row.try_get("error")?,
            result_attempt: row.try_get("result_attempt")?,
            result_files: row.try_get("result_files")?,
            photos_erased: row.try_get::<i64, _>("photos_erased")? != 0,
        })
    }
}

/// A job as a worker claimed it.
#[derive(Debug, Clone)]
pub struct Claimed {
    pub id: String,
    pub attempt: i64,
    pub request: String,
}

/// How a worker's attempt ended.
#[derive(Debug, Clone)]
pub enum Outcome {
    Succeeded { files: Vec<String> },
    BadInput { problem: String },
    Transient { problem: String },
    Canceled,
    Released,
}

/// What `insert_job` did.
#[derive(Debug, Clone)]
pub enum Inserted {
    /// The job, as inserted (read in the inserting transaction: no worker has claimed
    /// it yet).
    New(Box<Job>),
    /// The idempotency key was used before with the same body: that job.
    Replayed(String),
    /// The idempotency key was used before with a different body.
    Conflict,
}

/// A new job to insert, with its webhook event to publish when it ends.
pub struct NewJob<'a> {
    pub id: &'a str,
    pub tenant: &'a str,
    pub request: &'a str,
    pub idempotency: Option<(&'a str, [u8; 32])>,
}

/// A webhook delivery that is due.
#[derive(Debug, Clone)]
pub struct Delivery {
    pub id: String,
    pub job_id: String,
    pub url: String,
    pub secret: String,
    /// `fit.succeeded`, `fit.failed` or `fit.canceled`.
    pub event: String,
    /// The body, once built (at the first attempt).
    pub payload: Option<String>,
    pub attempts: i64,
}

/// A job that reached a final status, for its webhook and its photo retention.
#[derive(Debug, Clone)]
pub struct Finished {
    pub id: String,
    pub status: Status,
}

#[derive(Clone)]
pub struct Store {
    read: SqlitePool,
    write: SqlitePool,
}

impl Store {
    pub async fn open(path: &std::path::Path) -> Result<Store> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options.clone())
            .await?;
        for statement in SCHEMA {
            sqlx::query(*statement).execute(&write).await?;
        }
        let read = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(options.read_only(true))
            .await?;
        Ok(Store { read, write })
    }

    async fn begin(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.write.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Whether the database answers (for `/readyz`).
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.read).await?;
        Ok(())
    }

    // ── API keys ───────────────────────────────────────────────────────────────────

    /// Creates an API key for `tenant` and returns it; only its hash is stored.
    pub async fn create_key(&self, tenant: &str) -> Result<String> {
        let id = hex(&random_bytes::<6>());
        let secret = hex(&random_bytes::<24>());
        sqlx::query(
            "INSERT INTO api_keys (id, tenant, secret_sha256, created_at) VALUES (?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(tenant)
        .bind(&sha256(secret.as_bytes())[..])
        .bind(now_ms())
        .execute(&self.write)
        .await?;
        Ok(format!("ff_{id}_{secret}"))
    }

    pub async fn key_count(&self) -> Result<i64> {
        Ok(sqlx::query("SELECT COUNT(*) FROM api_keys")
            .fetch_one(&self.read)
            .await?
            .try_get(0)?)
    }

    /// The tenant and secret hash of key `id`.
    pub async fn key(&self, id: &str) -> Result<Option<(String, Vec<u8>)>> {
        let row = sqlx::query("SELECT tenant, secret_sha256 FROM api_keys WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.read)
            .await?;
        row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).transpose()
    }

    // ── jobs ───────────────────────────────────────────────────────────────────────

    /// Inserts a queued job (committed before this returns) and returns it as inserted,
    /// or finds the job an idempotency key already names.
    pub async fn insert_job(&self, job: NewJob<'_>) -> Result<Inserted> {
        let mut tx = self.begin().await?;
        let now = now_ms();
        if let Some((key, body)) = job.idempotency {
            let row = sqlx::query(
                "SELECT body_sha256, job_id FROM idempotency WHERE tenant = ? AND key = ?",
            )
            .bind(job.tenant)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(row) = row {
                let stored: Vec<u8> = row.try_get(0)?;
                return Ok(if stored == body {
                    Inserted::Replayed(row.try_get(1)?)
                } else {
                    Inserted::Conflict
                });
            }
            sqlx::query(
                "INSERT INTO idempotency (tenant, key, body_sha256, job_id, created_at)
                 VALUES (?, ?, ?, ?, ?)",
            )
            .bind(job.tenant)
            .bind(key)
            .bind(&body[..])
            .bind(job.id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            "INSERT INTO jobs (id, tenant, status, request, created_at, updated_at, run_after)
             VALUES (?, ?, 'queued', ?, ?, ?, ?)",
        )
        .bind(job.id)
        .bind(job.tenant)
        .bind(job.request)
        .bind(now)
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query(select_job!("WHERE id = ?"))
            .bind(job.id)
            .fetch_one(&mut *tx)
            .await?;
        let inserted = Job::from_row(&row)?;
        tx.commit().await?;
        Ok(Inserted::New(Box::new(inserted)))
    }

    /// The job `id` of `tenant` (another tenant's job is `None`, as a missing one).
    pub async fn job(&self, tenant: &str, id: &str) -> Result<Option<Job>> {
        let row = sqlx::query(select_job!("WHERE id = ? AND tenant = ?"))
            .bind(id)
            .bind(tenant)
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(Job::from_row).transpose()
    }

    /// The job `id`, whoever owns it (for the workers).
    pub async fn job_by_id(&self, id: &str) -> Result<Option<Job>> {
        let row = sqlx::query(select_job!("WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(Job::from_row).transpose()
    }

    /// A page of `tenant`'s jobs, newest first, after the cursor `(created_at, id)`.
    pub async fn jobs(
        &self,
        tenant: &str,
        status: Option<Status>,
        after: Option<(i64, String)>,
        limit: i64,
    ) -> Result<Vec<Job>> {
        let (at, id) = after.unzip();
        let rows = sqlx::query(select_job!(
            "WHERE tenant = ?1 AND (?2 IS NULL OR status = ?2)
               AND (?3 IS NULL OR created_at < ?3 OR (created_at = ?3 AND id < ?4))
             ORDER BY created_at DESC, id DESC LIMIT ?5"
        ))
        .bind(tenant)
        .bind(status.map(Status::name))
        .bind(at)
        .bind(id)
        .bind(limit)
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(Job::from_row).collect()
    }

    /// Queued jobs of all tenants, and queued + running jobs of `tenant`.
    pub async fn queue_counts(&self, tenant: &str) -> Result<(i64, i64)> {
        let row = sqlx::query(
            "SELECT
               (SELECT COUNT(*) FROM jobs WHERE status = 'queued'),
               (SELECT COUNT(*) FROM jobs WHERE tenant = ? AND status IN ('queued', 'running'))",
        )
        .bind(tenant)
        .fetch_one(&self.read)
        .await?;
        Ok((row.try_get(0)?, row.try_get(1)?))
    }

    /// Counts of jobs per status (for `/metrics`).
    pub async fn status_counts(&self) -> Result<Vec<(String, i64)>> {
        let rows = sqlx::query("SELECT status, COUNT(*) FROM jobs GROUP BY status")
            .fetch_all(&self.read)
            .await?;
        rows.iter()
            .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
            .collect()
    }

    /// Re-queues (or ends) every running job whose lease has expired; returns the jobs
    /// that reached a final status.
    pub async fn reap_expired(&self, max_attempts: u32) -> Result<Vec<Finished>> {
        let now = now_ms();
        let mut tx = self.begin().await?;
        let rows = sqlx::query(
            "SELECT id, attempts, cancel_requested, releases FROM jobs
             WHERE status = 'running' AND lease_expires_at < ?",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut finished = Vec::new();
        for row in rows {
            let id: String = row.try_get(0)?;
            let attempts: i64 = row.try_get(1)?;
            let releases: i64 = row.try_get(3)?;
            let facts = Facts {
                cancel_requested: row.try_get::<i64, _>(2)? != 0,
                attempts_exhausted: attempts - releases >= i64::from(max_attempts),
            };
            let to = state::next(Status::Running, Event::LeaseExpired, facts)
                .expect("a running job's lease can expire");
            let problem = (to == Status::Failed).then(|| {
                crate::http::problem::stored(
                    "worker-lost",
                    "The fit's worker stopped repeatedly",
                    &format!(
                        "{attempts} attempts ended without a result (the worker crashed or \
                         was killed each time); the job will not be retried"
                    ),
                )
            });
            sqlx::query(
                "UPDATE attempts SET ended_at = ?, outcome = 'lease expired'
                 WHERE job_id = ? AND attempt = ?",
            )
            .bind(now)
            .bind(&id)
            .bind(attempts)
            .execute(&mut *tx)
            .await?;
            transition(&mut tx, &id, Status::Running, to, problem.as_deref(), now).await?;
            if to.is_final() {
                finished.push(Finished { id, status: to });
            }
        }
        tx.commit().await?;
        Ok(finished)
    }

    /// Claims the oldest due queued job for `worker`, starting attempt n+1 with a lease.
    pub async fn claim(&self, worker: &str, lease: Duration) -> Result<Option<Claimed>> {
        let now = now_ms();
        let mut tx = self.begin().await?;
        let row = sqlx::query(
            "SELECT id, attempts, request, cancel_requested FROM jobs
             WHERE status = 'queued' AND run_after <= ?
             ORDER BY run_after, created_at LIMIT 1",
        )
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let id: String = row.try_get(0)?;
        let attempt: i64 = row.try_get::<i64, _>(1)? + 1;
        let request: String = row.try_get(2)?;
        let to = state::next(Status::Queued, Event::Claim, no_facts()).expect("claimable");
        sqlx::query(
            "UPDATE jobs SET status = ?, attempts = ?, lease_owner = ?, lease_expires_at = ?,
               started_at = COALESCE(started_at, ?), updated_at = ?, stage = NULL, fraction = 0
             WHERE id = ? AND status = 'queued'",
        )
        .bind(to.name())
        .bind(attempt)
        .bind(worker)
        .bind(now + lease.as_millis() as i64)
        .bind(now)
        .bind(now)
        .bind(&id)
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "INSERT OR REPLACE INTO attempts (job_id, attempt, worker, started_at)
             VALUES (?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(attempt)
        .bind(worker)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some(Claimed {
            id,
            attempt,
            request,
        }))
    }

    /// Renews the lease of attempt `attempt` of `id` and records its progress. Returns
    /// `None` when the attempt no longer owns the job (its lease expired and another
    /// attempt took it, or the job was erased), else whether cancellation was requested.
    pub async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        attempt: i64,
        lease: Duration,
        progress: Option<(&str, f64)>,
    ) -> Result<Option<bool>> {
        let now = now_ms();
        let (stage, fraction) = progress.unzip();
        let row = sqlx::query(
            "UPDATE jobs SET lease_expires_at = ?, updated_at = ?,
               stage = COALESCE(?, stage), fraction = COALESCE(?, fraction)
             WHERE id = ? AND status = 'running' AND lease_owner = ? AND attempts = ?
             RETURNING cancel_requested",
        )
        .bind(now + lease.as_millis() as i64)
        .bind(now)
        .bind(stage)
        .bind(fraction)
        .bind(id)
        .bind(worker)
        .bind(attempt)
        .fetch_optional(&self.write)
        .await?;
        row.map(|r| Ok(r.try_get::<i64, _>(0)? != 0)).transpose()
    }

    /// Ends attempt `attempt` of `id`. Returns the job's new status, or `None` when the
    /// attempt had lost the job (then nothing changed: its files must be discarded).
    pub async fn finish(
        &self,
        id: &str,
        worker: &str,
        attempt: i64,
        outcome: &Outcome,
        max_attempts: u32,
        backoff: Duration,
    ) -> Result<Option<Status>> {
        let now = now_ms();
        let mut tx = self.begin().await?;
        let row = sqlx::query(
            "SELECT cancel_requested, releases FROM jobs
             WHERE id = ? AND status = 'running' AND lease_owner = ? AND attempts = ?",
        )
        .bind(id)
        .bind(worker)
        .bind(attempt)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let releases: i64 = row.try_get(1)?;
        let facts = Facts {
            cancel_requested: row.try_get::<i64, _>(0)? != 0,
            attempts_exhausted: attempt - releases >= i64::from(max_attempts),
        };
        let (event, problem, label) = match outcome {
            Outcome::Succeeded { .. } => (Event::Succeed, None, "succeeded"),
            Outcome::BadInput { problem } => (Event::BadInput, Some(problem.as_str()), "bad input"),
            Outcome::Transient { problem } => {
                (Event::TransientFailure, Some(problem.as_str()), "error")
            }
            Outcome::Canceled => (Event::CancelObserved, None, "canceled"),
            Outcome::Released => (Event::Released, None, "released"),
        };
        let to = state::next(Status::Running, event, facts).expect("a running job can end");
        let problem = if to == Status::Queued { None } else { problem };
        transition(&mut tx, id, Status::Running, to, problem, now).await?;
        if let (Outcome::Succeeded { files }, Status::Succeeded) = (outcome, to) {
            let files = serde_json::to_string(files).expect("strings serialise");
            sqlx::query(
                "UPDATE jobs SET result_attempt = ?, result_files = ?, stage = NULL, fraction = 1
                 WHERE id = ?",
            )
            .bind(attempt)
            .bind(files)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        if to == Status::Queued && event == Event::TransientFailure {
            let delay = backoff.as_millis() as i64 * (1 << (attempt - 1).clamp(0, 10));
            sqlx::query("UPDATE jobs SET run_after = ? WHERE id = ?")
                .bind(now + delay)
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        if event == Event::Released {
            // A released attempt did not fail: it does not count against the job (its
            // number is not reused: attempt numbers name attempt directories).
            sqlx::query("UPDATE jobs SET releases = releases + 1 WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query(
            "UPDATE attempts SET ended_at = ?, outcome = ? WHERE job_id = ? AND attempt = ?",
        )
        .bind(now)
        .bind(label)
        .bind(id)
        .bind(attempt)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some(to))
    }

    /// Asks to cancel `tenant`'s job `id`: a queued job is canceled at once, a running
    /// one at its next stage boundary. Returns the job after the request, or `None` if
    /// there is no such job.
    pub async fn request_cancel(&self, tenant: &str, id: &str) -> Result<Option<Job>> {
        let now = now_ms();
        let mut tx = self.begin().await?;
        let row = sqlx::query("SELECT status FROM jobs WHERE id = ? AND tenant = ?")
            .bind(id)
            .bind(tenant)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let from = Status::from_str(&row.try_get::<String, _>(0)?).map_err(StoreError::Corrupt)?;
        if let Some(to) = state::next(from, Event::CancelRequested, no_facts()) {
            sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            transition(&mut tx, id, from, to, None, now).await?;
        }
        tx.commit().await?;
        self.job(tenant, id).await
    }

    /// Erases the rows of `tenant`'s job `id` (job, attempts, idempotency keys, pending
    /// webhooks). Returns whether it existed.
    pub async fn delete_job(&self, tenant: &str, id: &str) -> Result<bool> {
        let mut tx = self.begin().await?;
        let deleted = sqlx::query("DELETE FROM jobs WHERE id = ? AND tenant = ?")
            .bind(id)
            .bind(tenant)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if deleted > 0 {
            for sql in [
                "DELETE FROM attempts WHERE job_id = ?",
                "DELETE FROM idempotency WHERE job_id = ?",
                "DELETE FROM webhook_deliveries WHERE job_id = ?",
            ] {
                sqlx::query(sql).bind(id).execute(&mut *tx).await?;
            }
        }
        tx.commit().await?;
        Ok(deleted > 0)
    }

    /// Records that a job's photos were erased.
    pub async fn mark_photos_erased(&self, id: &str) -> Result<()> {
        sqlx::query("UPDATE jobs SET photos_erased = 1 WHERE id = ?")
            .bind(id)
            .execute(&self.write)
            .await?;
        Ok(())
    }

    /// Final jobs whose photos are still stored and ended before `before`.
    pub async fn photos_due(&self, before: i64) -> Result<Vec<String>> {
        let rows = sqlx::query(
            "SELECT id FROM jobs WHERE photos_erased = 0 AND finished_at IS NOT NULL
               AND finished_at <= ? LIMIT 100",
        )
        .bind(before)
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(|r| Ok(r.try_get(0)?)).collect()
    }

    /// Final jobs that ended before `before` (their retention is over).
    pub async fn expired_jobs(&self, before: i64) -> Result<Vec<(String, String)>> {
        let rows = sqlx::query(
            "SELECT tenant, id FROM jobs WHERE finished_at IS NOT NULL AND finished_at <= ?
             LIMIT 100",
        )
        .bind(before)
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
            .collect()
    }

    /// Which of `ids` have no job row (for the orphan sweep).
    pub async fn missing_jobs(&self, ids: &[String]) -> Result<Vec<String>> {
        let mut missing = Vec::new();
        for id in ids {
            let row = sqlx::query("SELECT 1 FROM jobs WHERE id = ?")
                .bind(id)
                .fetch_optional(&self.read)
                .await?;
            if row.is_none() {
                missing.push(id.clone());
            }
        }
        Ok(missing)
    }

    /// Whether `tenant` used the idempotency key `key` (a replay skips the rate limits).
    pub async fn idempotency_known(&self, tenant: &str, key: &str) -> Result<bool> {
        Ok(
            sqlx::query("SELECT 1 FROM idempotency WHERE tenant = ? AND key = ?")
                .bind(tenant)
                .bind(key)
                .fetch_optional(&self.read)
                .await?
                .is_some(),
        )
    }

    /// Forgets idempotency keys older than `before`.
    pub async fn expire_idempotency(&self, before: i64) -> Result<u64> {
        Ok(sqlx::query("DELETE FROM idempotency WHERE created_at < ?")
            .bind(before)
            .execute(&self.write)
            .await?
            .rows_affected())
    }

    // ── webhooks ───────────────────────────────────────────────────────────────────

    /// Records the body of a delivery, built at its first attempt (retries resend it).
    pub async fn set_payload(&self, id: &str, payload: &str) -> Result<()> {
        sqlx::query("UPDATE webhook_deliveries SET payload = ? WHERE id = ? AND payload IS NULL")
            .bind(payload)
            .bind(id)
            .execute(&self.write)
            .await?;
        Ok(())
    }

    pub async fn due_deliveries(&self, limit: i64) -> Result<Vec<Delivery>> {
        let rows = sqlx::query(
            "SELECT id, job_id, url, secret, event, payload, attempts FROM webhook_deliveries
             WHERE state = 'pending' AND next_attempt_at <= ? ORDER BY next_attempt_at LIMIT ?",
        )
        .bind(now_ms())
        .bind(limit)
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(Delivery {
                    id: r.try_get(0)?,
                    job_id: r.try_get(1)?,
                    url: r.try_get(2)?,
                    secret: r.try_get(3)?,
                    event: r.try_get(4)?,
                    payload: r.try_get(5)?,
                    attempts: r.try_get(6)?,
                })
            })
            .collect()
    }

    /// Records a delivery attempt: delivered, retry at `retry_at`, or given up.
    pub async fn delivery_attempted(
        &self,
        id: &str,
        result: std::result::Result<(), String>,
        retry_at: Option<i64>,
    ) -> Result<()> {
        let (state, error) = match (&result, retry_at) {
            (Ok(()), _) => ("delivered", None),
            (Err(e), Some(_)) => ("pending", Some(e.as_str())),
            (Err(e), None) => ("failed", Some(e.as_str())),
        };
        sqlx::query(
            "UPDATE webhook_deliveries SET attempts = attempts + 1, state = ?, last_error = ?,
               next_attempt_at = COALESCE(?, next_attempt_at) WHERE id = ?",
        )
        .bind(state)
        .bind(error)
        .bind(retry_at)
        .bind(id)
        .execute(&self.write)
        .await?;
        Ok(())
    }
}

fn no_facts() -> Facts {
    Facts {
        cancel_requested: false,
        attempts_exhausted: false,
    }
}

/// Moves job `id` from `from` to `to` (a transition of the state machine); a final status
/// records the end time and releases the lease.
async fn transition(
    tx: &mut Transaction<'static, Sqlite>,
    id: &str,
    from: Status,
    to: Status,
    problem: Option<&str>,
    now: i64,
) -> Result<()> {
    let releases = to != Status::Running;
    sqlx::query(
        "UPDATE jobs SET status = ?, updated_at = ?, error = COALESCE(?, error),
           finished_at = CASE WHEN ? THEN ? ELSE finished_at END,
           lease_owner = CASE WHEN ? THEN NULL ELSE lease_owner END,
           lease_expires_at = CASE WHEN ? THEN NULL ELSE lease_expires_at END
         WHERE id = ? AND status = ?",
    )
    .bind(to.name())
    .bind(now)
    .bind(problem)
    .bind(to.is_final())
    .bind(now)
    .bind(releases)
    .bind(releases)
    .bind(id)
    .bind(from.name())
    .execute(&mut **tx)
    .await?;
    if to.is_final() {
        // The webhook event is queued in the same transaction as the status it
        // announces (an outbox): a crash cannot lose it. Its body is built when it is
        // first delivered. One message id per job and event.
        let event = format!("fit.{}", to.name());
        let message = format!(
            "msg_{}",
            &hex(&sha256(format!("{id}/{event}").as_bytes()))[..24]
        );
        sqlx::query(
            "INSERT OR IGNORE INTO webhook_deliveries
               (id, job_id, url, secret, event, next_attempt_at, state)
             SELECT ?, id, json_extract(request, '$.webhook.url'),
                    json_extract(request, '$.webhook.secret'), ?, ?, 'pending'
             FROM jobs WHERE id = ? AND json_extract(request, '$.webhook.url') IS NOT NULL",
        )
        .bind(&message)
        .bind(&event)
        .bind(now)
        .bind(id)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}
