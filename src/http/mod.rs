//! The HTTP API (api/openapi.yaml): routes, shared state, middleware and the small
//! endpoints; the fit jobs' endpoints are in [`fits`].

pub mod auth;
pub mod fits;
pub mod problem;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Serialize;
use tokio::sync::{Notify, watch};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::sensitive_headers::SetSensitiveRequestHeadersLayer;
use tower_http::trace::TraceLayer;

use crate::config::Config;
use crate::storage::{Blobs, Store};
use auth::{KeyCache, Tenant};
use problem::Problem;

/// Everything a request handler or a worker needs.
pub struct App {
    pub store: Store,
    pub blobs: Blobs,
    pub config: Config,
    pub keys: KeyCache,
    pub limiter: RateLimiter,
    /// Woken when a job is queued, so an idle worker claims it at once.
    pub wake: Notify,
    /// Turns true when the process starts shutting down.
    pub shutdown: watch::Receiver<bool>,
    pub metrics: PrometheusHandle,
    /// Cancel flags of the attempts running in this process, by job id: a cancel request
    /// reaches them at once (other processes' attempts see it at their next heartbeat).
    pub running: Mutex<HashMap<String, Arc<std::sync::atomic::AtomicBool>>>,
    /// Permits for submissions being received (`limits.concurrent_uploads`).
    pub uploads: tokio::sync::Semaphore,
    /// The pools fits run on, per worker: threads at a lower CPU priority than the HTTP
    /// reactor, so status requests stay fast while every core fits.
    pub fit_pools: Vec<FitPools>,
}

/// A worker's pools: `wide` (one thread per core) for a fit that starts alone, `narrow`
/// (one thread) for a fit that starts while others run.
pub struct FitPools {
    pub wide: rayon::ThreadPool,
    pub narrow: rayon::ThreadPool,
}

pub type AppState = Arc<App>;

impl App {
    /// Raises the cancel flag of job `id` if it runs in this process.
    pub fn signal_cancel(&self, id: &str) {
        if let Some(flag) = self
            .running
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
        {
            flag.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

pub fn router(state: AppState) -> Router {
    let body_limit = state.config.limits.body_bytes;
    let timeout = Duration::from_secs_f64(state.config.limits.request_timeout_s);
    Router::new()
        .route(
            "/v1/fits",
            post(fits::submit)
                .get(fits::list)
                .layer(DefaultBodyLimit::max(body_limit)),
        )
        .route("/v1/fits/{id}", get(fits::get).delete(fits::delete))
        .route("/v1/fits/{id}/cancel", post(fits::cancel))
        .route("/v1/fits/{id}/events", get(fits::events))
        .route("/v1/fits/{id}/previews/{name}", get(fits::preview))
        .route("/v1/fits/{id}/{file}", get(fits::result_file))
        .route("/v1/deform", post(deform))
        .route("/v1/templates", get(templates))
        .route("/v1/landmark-schemes/{name}", get(landmark_scheme))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/api/openapi.yaml", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(timeout, deadline))
        .layer(middleware::from_fn(problems_only))
        .layer(middleware::from_fn(record_request))
        .layer(CatchPanicLayer::custom(panic_problem))
        .layer(TraceLayer::new_for_http())
        .layer(SetSensitiveRequestHeadersLayer::new([
            header::AUTHORIZATION,
        ]))
        .with_state(state)
}

/// Per-tenant token buckets for job submissions.
pub struct RateLimiter {
    per_s: f64,
    burst: f64,
    buckets: Mutex<HashMap<Arc<str>, (f64, Instant)>>,
}

impl RateLimiter {
    pub fn new(per_s: f64, burst: f64) -> RateLimiter {
        RateLimiter {
            per_s,
            burst,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes a token for `tenant`, or says how many seconds until one is available.
    pub fn take(&self, tenant: &Arc<str>) -> Result<(), f64> {
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let (tokens, at) = buckets.entry(tenant.clone()).or_insert((self.burst, now));
        *tokens = (*tokens + now.duration_since(*at).as_secs_f64() * self.per_s).min(self.burst);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - *tokens) / self.per_s)
        }
    }
}

async fn record_request(request: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let response = next.run(request).await;
    let labels = [
        ("method", method),
        ("route", route),
        ("status", response.status().as_u16().to_string()),
    ];
    metrics::counter!("facefit_http_requests_total", &labels).increment(1);
    metrics::histogram!("facefit_http_request_duration_seconds", &labels[..2])
        .record(start.elapsed().as_secs_f64());
    response
}

/// Answers 408 when a request (its upload included) is not answered in time; counted
/// until the response starts, so an event stream runs on after it.
async fn deadline(State(limit): State<Duration>, request: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(request)).await {
        Ok(response) => response,
        Err(_) => Problem::new(
            StatusCode::REQUEST_TIMEOUT,
            "timeout",
            "Request timeout",
            format!(
                "the request was not received and answered within {} s",
                limit.as_secs_f64()
            ),
        )
        .into_response(),
    }
}

/// Turns the few error responses not written as problems (the framework's own
/// rejections, e.g. a path segment that is not valid percent-encoded UTF-8) into problem
/// documents, so every error the API returns is `application/problem+json`.
async fn problems_only(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|c| c.as_bytes().starts_with(b"application/problem+json"));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return response;
    }
    let (parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .unwrap_or_default();
    let detail = String::from_utf8_lossy(&text).trim().to_string();
    let mut problem = Problem::new(
        status,
        "invalid-request",
        status.canonical_reason().unwrap_or("Error"),
        if detail.is_empty() {
            status.to_string()
        } else {
            detail
        },
    );
    if let Some(s) = parts
        .headers
        .get(header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok()?.parse().ok())
    {
        problem = problem.retry_after(s);
    }
    let mut out = problem.into_response();
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            out.headers_mut().insert(name.clone(), value.clone());
        }
    }
    out
}

fn panic_problem(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    Problem::internal(&"a request handler panicked").into_response()
}

async fn not_found() -> Problem {
    Problem::not_found("no such endpoint; see /api/openapi.yaml")
}

async fn method_not_allowed() -> Problem {
    Problem::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method-not-allowed",
        "Method not allowed",
        "this endpoint does not take that method; see /api/openapi.yaml",
    )
}

async fn healthz() -> &'static str {
    "ok\n"
}

async fn readyz(State(app): State<AppState>) -> Response {
    if *app.shutdown.borrow() {
        return Problem::unavailable("facefit is shutting down", 5).into_response();
    }
    match app.store.ping().await {
        Ok(()) => "ready\n".into_response(),
        Err(e) => {
            Problem::unavailable(format!("the database does not answer: {e}"), 5).into_response()
        }
    }
}

async fn metrics(State(app): State<AppState>) -> Response {
    if let Ok(counts) = app.store.status_counts().await {
        for status in crate::jobs::state::Status::ALL {
            let n = counts
                .iter()
                .find(|(s, _)| s == status.name())
                .map_or(0, |c| c.1);
            metrics::gauge!("facefit_jobs", "status" => status.name()).set(n as f64);
        }
    }
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4"),
        )],
        app.metrics.render(),
    )
        .into_response()
}

const OPENAPI: &str = include_str!("../../api/openapi.yaml");

async fn openapi() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/yaml"),
        )],
        OPENAPI,
    )
        .into_response()
}

/// `POST /v1/deform`: an elastic edit of the template (`facefit deform`'s document),
/// answered with the GLB.
async fn deform(_tenant: Tenant, body: Result<Bytes, BytesRejection>) -> Result<Response, Problem> {
    let body = body.map_err(|e| {
        Problem::new(
            e.status(),
            "bad-body",
            "The request body could not be read",
            e.body_text(),
        )
    })?;
    let edit: crate::dto::Edit = parse_json(&body, "")?;
    let glb = run_blocking(move || crate::cli::deform_glb(&edit)).await?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("model/gltf-binary"),
        )],
        glb,
    )
        .into_response())
}

/// Runs CPU-bound request work (a deformation, the template's facts) on tokio's blocking
/// threads, off the reactor and not queued behind the fits; a [`crate::cli::BadInput`]
/// is a 422 naming its field.
async fn run_blocking<T: Send + 'static>(
    work: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
) -> Result<T, Problem> {
    match tokio::task::spawn_blocking(work).await {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(match e.downcast::<crate::cli::BadInput>() {
            Ok(bad) => bad_input(&bad.0),
            Err(e) => Problem::internal(&format!("{e:#}")),
        }),
        Err(_) => Err(Problem::internal(&"the work panicked")),
    }
}

/// A 422 from a message `field: what is wrong`.
pub fn bad_input(message: &str) -> Problem {
    match message.split_once(": ") {
        Some((field, detail))
            if !field.is_empty() && !field.contains(' ') && !field.contains('/') =>
        {
            Problem::invalid(field, detail)
        }
        _ => Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-request",
            "The request has an invalid value",
            message,
        ),
    }
}

/// Parses a JSON document, naming the field at fault (`prefix` + its path) on error.
pub fn parse_json<T: serde::de::DeserializeOwned>(
    bytes: &[u8],
    prefix: &str,
) -> Result<T, Problem> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let field = match (prefix.is_empty(), path.as_str()) {
            (true, ".") => "(body)".to_string(),
            (true, p) => p.to_string(),
            (false, ".") => prefix.to_string(),
            (false, p) => format!("{prefix}.{p}"),
        };
        Problem::invalid(field, e.into_inner().to_string())
    })?;
    de.end().map_err(|e| {
        Problem::invalid(
            if prefix.is_empty() { "(body)" } else { prefix },
            format!("trailing characters after the JSON document: {e}"),
        )
    })?;
    Ok(value)
}

#[derive(Serialize)]
struct TemplateInfo {
    name: String,
    description: &'static str,
    vertices: usize,
    triangles: usize,
    landmark_schemes: Vec<&'static str>,
    regions: Vec<&'static str>,
    morph_targets: usize,
}

/// `GET /v1/templates`.
async fn templates(_tenant: Tenant) -> Result<Response, Problem> {
    let info = run_blocking(|| {
        let (template, _) = facefit_core::deform::default_prepared()?;
        Ok(TemplateInfo {
            name: facefit_core::template::DEFAULT_TEMPLATE_NAME.to_string(),
            description: "The ICT FaceKit neutral head (MIT), with 48 facefit48 and 68 ibug68 \
                          landmarks bound, 8 functional regions and its 53 expression shapes",
            vertices: template.mesh.positions.len(),
            triangles: template.mesh.triangles.len(),
            landmark_schemes: template.schemes.iter().map(|s| s.scheme.name).collect(),
            regions: facefit_core::regions::Region::ALL
                .iter()
                .map(|r| r.name())
                .collect(),
            morph_targets: template.mesh.morph_targets.len(),
        })
    })
    .await?;
    Ok(axum::Json(serde_json::json!({ "items": [info] })).into_response())
}

/// `GET /v1/landmark-schemes/{name}`: what a front-end needs to draw a guide.
async fn landmark_scheme(_tenant: Tenant, Path(name): Path<String>) -> Result<Response, Problem> {
    let Some(scheme) = facefit_core::landmarks::scheme(&name) else {
        return Err(Problem::not_found(format!(
            "no landmark scheme {name:?}; known: {}",
            facefit_core::landmarks::SCHEMES.join(", ")
        )));
    };
    let doc = run_blocking(move || {
        let (template, _) = facefit_core::deform::default_prepared()?;
        Ok(serde_json::to_vec(&crate::dto::Scheme::new(
            &scheme, template,
        ))?)
    })
    .await?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        doc,
    )
        .into_response())
}

/// A `Retry-After` hint for unfinished jobs, seconds.
pub const POLL_AFTER: Duration = Duration::from_secs(1);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_buckets_allow_the_burst_then_the_rate_per_tenant() {
        let limiter = RateLimiter::new(0.5, 3.0);
        let (a, b): (Arc<str>, Arc<str>) = ("a".into(), "b".into());
        for _ in 0..3 {
            assert_eq!(limiter.take(&a), Ok(()));
        }
        let wait = limiter.take(&a).unwrap_err();
        assert!(wait > 1.9 && wait <= 2.0, "{wait}");
        // Another tenant has its own bucket.
        assert_eq!(limiter.take(&b), Ok(()));
    }

    #[test]
    fn bad_input_messages_become_problems_naming_their_field() {
        let p = bad_input("request.options.method: unknown method \"x\"");
        assert_eq!(p.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(p.field.as_deref(), Some("request.options.method"));
        assert_eq!(p.detail, "unknown method \"x\"");
        let p = bad_input("the fit failed: no usable view");
        assert_eq!(p.field, None);
    }
}
