//! The service's configuration: built-in defaults, then a TOML file (`--config FILE`, or
//! `DATA/facefit.toml` when it exists), then `FACEFIT_*` environment variables (nested
//! keys joined by `__`: `FACEFIT_LIMITS__QUEUE_DEPTH=100`), then command-line flags.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use figment::Figment;
use figment::providers::{Env, Format, Serialized, Toml};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Where the database (`facefit.db`) and the blobs (`blobs/`) live.
    pub data: PathBuf,
    pub listen: SocketAddr,
    /// Fits run at once; 0 means one per CPU core.
    pub workers: usize,
    pub jobs: JobsConfig,
    pub limits: Limits,
    pub retention: Retention,
    pub webhooks: WebhookConfig,
    /// Seconds a SIGTERM waits for running fits before their leases are released.
    pub shutdown_grace_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JobsConfig {
    /// A claimed job's lease, seconds: a job whose worker stops renewing it (crash,
    /// `kill -9`) is queued again this long after the last renewal at the latest.
    pub lease_s: f64,
    /// Attempts per job (crashed, timed-out or transiently failed attempts included).
    pub max_attempts: u32,
    /// First retry delay, seconds; doubles with each attempt.
    pub retry_backoff_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// A whole `POST /v1/fits` body (413 above).
    pub body_bytes: usize,
    /// One photo (413 above).
    pub photo_bytes: usize,
    /// Width × height of one photo, read from its header before decoding (422 above).
    pub photo_pixels: u64,
    /// The request JSON part (413 above).
    pub request_bytes: usize,
    /// Submissions being received at once (503 above): each is held in memory.
    pub concurrent_uploads: usize,
    /// Seconds a request may take before it is answered 408 (uploads included).
    pub request_timeout_s: f64,
    /// Queued jobs of all tenants (503 above).
    pub queue_depth: u64,
    /// Queued + running jobs of one tenant (429 above).
    pub tenant_active_jobs: u64,
    /// Sustained submissions per second per tenant (429 above)…
    pub tenant_submit_per_s: f64,
    /// …with bursts of this many.
    pub tenant_submit_burst: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Retention {
    /// Seconds the source photos are kept after their job ends (0: erased when it ends).
    pub photos_s: f64,
    /// Seconds a finished job (its results and its row) is kept before it is erased.
    pub results_s: f64,
    /// Seconds an `Idempotency-Key` is remembered.
    pub idempotency_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WebhookConfig {
    /// Delivery attempts per event.
    pub max_attempts: u32,
    /// Seconds before the first retry; doubles with each attempt.
    pub retry_backoff_s: f64,
    /// Seconds one delivery may take.
    pub timeout_s: f64,
    /// Allow webhook URLs on loopback and private networks (off: such URLs are refused
    /// when the job is submitted, so a client cannot make the service call its own LAN).
    pub allow_private_hosts: bool,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            data: PathBuf::from("facefit-data"),
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            workers: 0,
            jobs: JobsConfig::default(),
            limits: Limits::default(),
            retention: Retention::default(),
            webhooks: WebhookConfig::default(),
            shutdown_grace_s: 30.0,
        }
    }
}

impl Default for JobsConfig {
    fn default() -> Self {
        JobsConfig {
            lease_s: 15.0,
            max_attempts: 5,
            retry_backoff_s: 2.0,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            body_bytes: 120 << 20,
            photo_bytes: 20 << 20,
            photo_pixels: 50_000_000,
            request_bytes: 4 << 20,
            concurrent_uploads: 16,
            request_timeout_s: 120.0,
            queue_depth: 1000,
            tenant_active_jobs: 100,
            tenant_submit_per_s: 2.0,
            tenant_submit_burst: 40.0,
        }
    }
}

impl Default for Retention {
    fn default() -> Self {
        Retention {
            photos_s: 0.0,
            results_s: 30.0 * 86_400.0,
            idempotency_s: 86_400.0,
        }
    }
}

impl Default for WebhookConfig {
    fn default() -> Self {
        WebhookConfig {
            max_attempts: 8,
            retry_backoff_s: 5.0,
            timeout_s: 10.0,
            allow_private_hosts: false,
        }
    }
}

/// Flags given on the command line; they win over the file and the environment.
#[derive(Debug, Default)]
pub struct Overrides {
    pub config: Option<PathBuf>,
    pub data: Option<PathBuf>,
    pub listen: Option<SocketAddr>,
    pub workers: Option<usize>,
}

impl Config {
    /// Defaults ← TOML file ← `FACEFIT_*` environment ← flags; every value checked.
    pub fn load(flags: Overrides) -> anyhow::Result<Config> {
        let mut figment = Figment::from(Serialized::defaults(Config::default()));
        // The data directory may come from the flags or the environment; its
        // facefit.toml is read when no explicit file is named.
        let data = flags.data.clone().or_else(|| {
            figment
                .clone()
                .merge(environment())
                .extract_inner::<PathBuf>("data")
                .ok()
        });
        let file = flags
            .config
            .clone()
            .or_else(|| data.map(|d| d.join("facefit.toml")).filter(|p| p.is_file()));
        if let Some(file) = &file {
            if !file.is_file() {
                anyhow::bail!("--config {}: no such file", file.display());
            }
            figment = figment.merge(Toml::file_exact(file));
        }
        figment = figment.merge(environment());
        let mut config: Config = figment
            .extract()
            .map_err(|e| anyhow::anyhow!("configuration: {e}"))?;
        if let Some(d) = flags.data {
            config.data = d;
        }
        if let Some(l) = flags.listen {
            config.listen = l;
        }
        if let Some(w) = flags.workers {
            config.workers = w;
        }
        config.check()?;
        Ok(config)
    }

    fn check(&self) -> anyhow::Result<()> {
        let positive = [
            ("jobs.lease_s", self.jobs.lease_s),
            ("jobs.retry_backoff_s", self.jobs.retry_backoff_s),
            (
                "limits.tenant_submit_per_s",
                self.limits.tenant_submit_per_s,
            ),
            (
                "limits.tenant_submit_burst",
                self.limits.tenant_submit_burst,
            ),
            ("webhooks.timeout_s", self.webhooks.timeout_s),
            ("webhooks.retry_backoff_s", self.webhooks.retry_backoff_s),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                anyhow::bail!("configuration: {name} must be a positive number, not {value}");
            }
        }
        let non_negative = [
            ("retention.photos_s", self.retention.photos_s),
            ("retention.results_s", self.retention.results_s),
            ("retention.idempotency_s", self.retention.idempotency_s),
            ("shutdown_grace_s", self.shutdown_grace_s),
        ];
        for (name, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                anyhow::bail!("configuration: {name} must be zero or more, not {value}");
            }
        }
        if self.retention.idempotency_s < 86_400.0 {
            anyhow::bail!(
                "configuration: retention.idempotency_s must be at least 86400 (24 h): \
                 clients rely on retries within a day being recognised"
            );
        }
        if self.jobs.max_attempts == 0 || self.webhooks.max_attempts == 0 {
            anyhow::bail!("configuration: max_attempts must be at least 1");
        }
        Ok(())
    }

    /// Worker count with 0 resolved to the core count.
    pub fn worker_count(&self) -> usize {
        if self.workers > 0 {
            self.workers
        } else {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        }
    }

    pub fn lease(&self) -> Duration {
        Duration::from_secs_f64(self.jobs.lease_s)
    }

    pub fn database_path(&self) -> PathBuf {
        database_path(&self.data)
    }

    pub fn blob_root(&self) -> PathBuf {
        self.data.join("blobs")
    }
}

/// `FACEFIT_*` variables, nested keys joined by `__`; `FACEFIT_LOG` is the log filter,
/// not configuration.
fn environment() -> Env {
    Env::prefixed("FACEFIT_").ignore(&["log"]).split("__")
}

/// Where `facefit keys create` and `facefit serve` keep their files.
pub fn database_path(data: &Path) -> PathBuf {
    data.join("facefit.db")
}
