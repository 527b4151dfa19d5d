//! `facefit serve`: opens the store, starts the workers and the HTTP server, and shuts
//! down gracefully on SIGTERM or Ctrl-C (stop accepting, let running fits finish within
//! `shutdown_grace_s`, give the rest back to the queue).

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::{Notify, watch};

use crate::config::Config;
use crate::http::{self, App, FitPools, RateLimiter, auth::KeyCache};
use crate::storage::{Blobs, Store};

pub fn command(config: Config) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(serve(config))
}

fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("FACEFIT_LOG")
        .unwrap_or_else(|_| EnvFilter::new("info,tower_http=warn,sqlx=warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

async fn serve(config: Config) -> anyhow::Result<()> {
    init_tracing();
    std::fs::create_dir_all(&config.data)
        .with_context(|| format!("creating the data directory {}", config.data.display()))?;
    let store = Store::open(&config.database_path())
        .await
        .with_context(|| format!("opening {}", config.database_path().display()))?;
    let blobs = Blobs::open(&config.blob_root())
        .with_context(|| format!("opening {}", config.blob_root().display()))?;
    let first_key = if store.key_count().await? == 0 {
        Some(store.create_key("default").await?)
    } else {
        None
    };
    let metrics = metrics_exporter_prometheus::PrometheusBuilder::new()
        .set_buckets(&[
            0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0,
        ])
        .context("metrics buckets")?
        .install_recorder()
        .context("installing the metrics recorder")?;
    // Two pools per worker: one as wide as the machine, for a fit that starts while no
    // other runs (its parallel stages use every core), and one of a single thread, for
    // fits that start beside others (each worker's fit then has a core: rayon threads
    // of several wide pools would wait and spin on each other's cores, and a fit's
    // serial stages leave its extra threads idle anyway). Fits never share a pool:
    // rayon's work stealing across unrelated jobs lets one fit's wait run inside
    // another's work, which stalled fits for seconds in a shared pool.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let pool = |name: String, threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(move |i| format!("{name}-{i}"))
            .start_handler(|_| crate::jobs::lower_thread_priority())
            .build()
    };
    let fit_pools = (0..config.worker_count())
        .map(|w| {
            Ok(FitPools {
                wide: pool(format!("facefit-fit-{w}"), cores)?,
                narrow: pool(format!("facefit-fit-{w}-solo"), 1)?,
            })
        })
        .collect::<Result<Vec<_>, rayon::ThreadPoolBuildError>>()
        .context("starting the fit pools")?;

    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("listening on {}", config.listen))?;
    let address = listener.local_addr()?;
    let (shutdown_send, shutdown) = watch::channel(false);
    let app = Arc::new(App {
        limiter: RateLimiter::new(
            config.limits.tenant_submit_per_s,
            config.limits.tenant_submit_burst,
        ),
        store,
        blobs,
        keys: KeyCache::default(),
        running: Default::default(),
        uploads: tokio::sync::Semaphore::new(config.limits.concurrent_uploads),
        wake: Notify::new(),
        shutdown,
        metrics,
        fit_pools,
        config,
    });

    println!("facefit: listening on http://{address}");
    println!(
        "facefit: data in {} ({} workers)",
        app.config.data.display(),
        app.config.worker_count()
    );
    match first_key {
        Some(key) => {
            println!("facefit: API key for tenant \"default\": {key}");
            println!(
                "facefit: (shown once; more with `facefit keys create --data DIR --tenant NAME`)"
            );
        }
        None => println!(
            "facefit: API keys: `facefit keys create --data {} --tenant NAME` prints a new one",
            app.config.data.display()
        ),
    }

    let mut tasks = crate::jobs::spawn(&app);
    tasks.push(tokio::spawn(crate::webhook::deliver(app.clone())));

    let grace = Duration::from_secs_f64(app.config.shutdown_grace_s);
    let mut server = tokio::spawn(
        axum::serve(listener, http::router(app.clone()))
            .with_graceful_shutdown(async move {
                signal().await;
                tracing::info!("shutting down: no new requests; running fits get {grace:?}");
                let _ = shutdown_send.send(true);
            })
            .into_future(),
    );
    let mut stopping = app.shutdown.clone();
    tokio::select! {
        served = &mut server => served.context("the HTTP server")?.context("serving HTTP")?,
        _ = stopping.wait_for(|s| *s) => {
            // Open connections (a slow upload, an idle keep-alive) get the grace period.
            match tokio::time::timeout(grace + Duration::from_secs(1), &mut server).await {
                Ok(served) => served.context("the HTTP server")?.context("serving HTTP")?,
                Err(_) => {
                    tracing::warn!("connections still open after the grace period: closing them");
                    server.abort();
                }
            }
        }
    }
    // Workers stop claiming at once and give back what they could not finish in time.
    let _ = tokio::time::timeout(grace + Duration::from_secs(5), async {
        for t in tasks {
            let _ = t.await;
        }
    })
    .await;
    tracing::info!("stopped");
    Ok(())
}

async fn signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

/// `facefit keys create --data DIR --tenant NAME`: prints a new API key on stdout.
pub fn create_key(data: &std::path::Path, tenant: &str) -> anyhow::Result<()> {
    if tenant.is_empty()
        || tenant.len() > 64
        || !tenant
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
    {
        anyhow::bail!(crate::cli::BadInput(format!(
            "--tenant {tenant:?}: use 1 to 64 letters, digits, '_', '-' or '.'"
        )));
    }
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(async {
            std::fs::create_dir_all(data)
                .with_context(|| format!("creating {}", data.display()))?;
            let store = Store::open(&crate::config::database_path(data)).await?;
            let key = store.create_key(tenant).await?;
            println!("{key}");
            Ok(())
        })
}

/// `facefit healthcheck`: `GET /readyz` on the local service.
pub fn healthcheck(listen: std::net::SocketAddr) -> anyhow::Result<()> {
    let mut address = listen;
    if address.ip().is_unspecified() {
        address.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
    }
    let url = format!("http://{address}/readyz");
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(async {
            let response = reqwest::Client::builder()
                .timeout(Duration::from_secs(3))
                .build()?
                .get(&url)
                .send()
                .await
                .with_context(|| format!("GET {url}"))?;
            anyhow::ensure!(
                response.status().is_success(),
                "GET {url}: {}",
                response.status()
            );
            Ok(())
        })
}
