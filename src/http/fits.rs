//! `/v1/fits`: submit a fit job (multipart), follow it (JSON, Server-Sent Events),
//! download its results, cancel it, erase it.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, UNIX_EPOCH};

use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use base64::engine::general_purpose::{STANDARD, URL_SAFE_NO_PAD};
use facefit_core::photo::{PhotoError, PhotoLimits};
use serde::{Deserialize, Serialize};

use super::auth::Tenant;
use super::problem::Problem;
use super::{AppState, POLL_AFTER, bad_input, parse_json};
use crate::dto::FitRequest;
use crate::jobs::state::Status;
use crate::storage::{Inserted, Job, NewJob, hex, random_bytes, sha256};

/// The name of the multipart part holding the request document.
const REQUEST_PART: &str = "request";

/// An RFC 3339 time (UTC, milliseconds) from Unix milliseconds.
fn time(ms: i64) -> String {
    let t = UNIX_EPOCH + Duration::from_millis(ms.max(0) as u64);
    humantime::format_rfc3339_millis(t).to_string()
}

#[derive(Serialize)]
pub struct Progress {
    /// The stage running or last finished: `queued`, `cameras`, `deformation`,
    /// `texture`, `expressions`, `previews`, `done`.
    pub stage: String,
    /// Of the whole job, 0–1.
    pub fraction: f64,
}

#[derive(Serialize)]
pub struct Links {
    #[serde(rename = "self")]
    pub this: String,
    pub events: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub texture: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub report: Option<String>,
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub previews: BTreeMap<String, String>,
}

/// The job resource (`api/openapi.yaml#/components/schemas/FitJob`).
#[derive(Serialize)]
pub struct Resource {
    pub id: String,
    pub status: &'static str,
    pub created_at: String,
    pub updated_at: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub started_at: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finished_at: Option<String>,
    /// Attempts started so far (a crashed worker's attempt counts).
    pub attempts: i64,
    pub cancel_requested: bool,
    /// The source photos have been erased (by default when the job ends).
    pub photos_erased: bool,
    pub progress: Progress,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<serde_json::Value>,
    pub links: Links,
}

/// The stages a job goes through, in order, for the overall fraction.
const STAGES: [&str; 5] = [
    "cameras",
    "deformation",
    "texture",
    "expressions",
    "previews",
];

impl Resource {
    pub fn new(job: &Job) -> Resource {
        let base = format!("/v1/fits/{}", job.id);
        let files: Vec<String> = job
            .result_files
            .as_deref()
            .and_then(|f| serde_json::from_str(f).ok())
            .unwrap_or_default();
        let link = |name: &str| {
            files
                .iter()
                .any(|f| f == name)
                .then(|| format!("{base}/{name}"))
        };
        let previews = files
            .iter()
            .filter_map(|f| f.strip_prefix("preview/"))
            .map(|f| {
                (
                    f.trim_end_matches(".jpg").to_string(),
                    format!("{base}/previews/{f}"),
                )
            })
            .collect();
        let progress = match (job.status, job.stage.as_deref()) {
            (Status::Queued, _) => Progress {
                stage: "queued".into(),
                fraction: 0.0,
            },
            (Status::Succeeded, _) => Progress {
                stage: "done".into(),
                fraction: 1.0,
            },
            (_, Some(stage)) => {
                let i = STAGES.iter().position(|s| *s == stage).unwrap_or(0);
                Progress {
                    stage: stage.to_string(),
                    fraction: ((i as f64 + job.fraction.clamp(0.0, 1.0)) / STAGES.len() as f64)
                        .clamp(0.0, 1.0),
                }
            }
            (_, None) => Progress {
                stage: "starting".into(),
                fraction: 0.0,
            },
        };
        Resource {
            id: job.id.clone(),
            status: job.status.name(),
            created_at: time(job.created_at),
            updated_at: time(job.updated_at),
            started_at: job.started_at.map(time),
            finished_at: job.finished_at.map(time),
            attempts: job.attempts,
            cancel_requested: job.cancel_requested,
            photos_erased: job.photos_erased,
            progress,
            error: job
                .error
                .as_deref()
                .and_then(|e| serde_json::from_str(e).ok()),
            links: Links {
                this: base.clone(),
                events: format!("{base}/events"),
                result: link("head.glb").map(|_| format!("{base}/result.glb")),
                texture: link("texture.png").or_else(|| link("texture.jpg")),
                report: link("report.json"),
                previews,
            },
        }
    }
}

/// A job resource response, with `Retry-After` while the job is unfinished.
fn job_response(status: StatusCode, job: &Job) -> Response {
    let mut response = (status, axum::Json(Resource::new(job))).into_response();
    let headers = response.headers_mut();
    if !job.status.is_final() {
        headers.insert(header::RETRY_AFTER, HeaderValue::from(POLL_AFTER.as_secs()));
    }
    if status == StatusCode::ACCEPTED
        && let Ok(location) = HeaderValue::from_str(&format!("/v1/fits/{}", job.id))
    {
        headers.insert(header::LOCATION, location);
    }
    response
}

fn no_such_job(id: &str) -> Problem {
    Problem::not_found(format!("no fit job {id:?}"))
}

fn multipart_problem(e: MultipartError) -> Problem {
    let status = e.status();
    let status = if status.is_server_error() {
        StatusCode::BAD_REQUEST
    } else {
        status
    };
    let kind = if status == StatusCode::PAYLOAD_TOO_LARGE {
        "too-large"
    } else {
        "bad-multipart"
    };
    Problem::new(
        status,
        kind,
        "The multipart body could not be read",
        e.body_text(),
    )
}

fn too_large(field: &str, what: &str, limit: usize) -> Problem {
    Problem::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "too-large",
        "Part too large",
        format!("{what} is larger than the limit of {limit} bytes"),
    )
    .at(field)
}

/// Reads one part up to `limit` bytes.
async fn read_part(field: &mut Field<'_>, name: &str, limit: usize) -> Result<Vec<u8>, Problem> {
    let mut bytes = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(multipart_problem)? {
        if bytes.len() + chunk.len() > limit {
            return Err(too_large(name, &format!("part {name:?}"), limit));
        }
        bytes.extend_from_slice(&chunk);
    }
    Ok(bytes)
}

fn photo_problem(field: String, part: &str, e: &PhotoError) -> Problem {
    let (status, kind) = match e {
        PhotoError::UnsupportedFormat { .. } => {
            (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported-media-type")
        }
        PhotoError::TooLarge { .. } => (StatusCode::PAYLOAD_TOO_LARGE, "too-large"),
        PhotoError::Encode(_) => return Problem::internal(e),
        _ => (StatusCode::UNPROCESSABLE_ENTITY, "invalid-photo"),
    };
    Problem::new(
        status,
        kind,
        "A photo cannot be used",
        format!("part {part:?}: {e}"),
    )
    .at(field)
}

/// Checks a webhook's URL and secret.
fn check_webhook(webhook: &crate::dto::Webhook, allow_private: bool) -> Result<(), Problem> {
    let url = reqwest::Url::parse(&webhook.url)
        .map_err(|e| Problem::invalid("webhook.url", format!("not a URL: {e}")))?;
    if !matches!(url.scheme(), "https" | "http") {
        return Err(Problem::invalid(
            "webhook.url",
            format!("scheme {:?}: only https and http", url.scheme()),
        ));
    }
    let Some(host) = url.host() else {
        return Err(Problem::invalid("webhook.url", "the URL has no host"));
    };
    if !allow_private && crate::webhook::is_private_host(&host) {
        return Err(Problem::invalid(
            "webhook.url",
            format!("{host} is a loopback or private address; webhooks go to public hosts"),
        ));
    }
    let secret = webhook
        .secret
        .strip_prefix("whsec_")
        .and_then(|s| STANDARD.decode(s).ok())
        .filter(|s| (24..=64).contains(&s.len()));
    if secret.is_none() {
        return Err(Problem::invalid(
            "webhook.secret",
            "expected `whsec_` followed by the base64 of 24 to 64 random bytes",
        ));
    }
    Ok(())
}

/// The Idempotency-Key header, if any, checked.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, Problem> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let key = value
        .to_str()
        .ok()
        .filter(|k| !k.is_empty() && k.len() <= 255)
        .ok_or_else(|| {
            Problem::invalid(
                "Idempotency-Key",
                "must be 1 to 255 visible ASCII characters",
            )
        })?;
    Ok(Some(key.to_string()))
}

/// Reads the parts of a submission: the request document and the photos, by part name.
async fn read_parts(
    multipart: &mut Multipart,
    request_bytes: &mut Option<Vec<u8>>,
    photos: &mut BTreeMap<String, Vec<u8>>,
    limits: &crate::config::Limits,
) -> Result<(), Problem> {
    while let Some(mut field) = multipart.next_field().await.map_err(multipart_problem)? {
        let Some(name) = field.name().map(str::to_string) else {
            return Err(Problem::invalid(
                "(multipart)",
                "a part has no name (Content-Disposition: form-data; name=…)",
            ));
        };
        if name == REQUEST_PART {
            if request_bytes.is_some() {
                return Err(Problem::invalid(
                    REQUEST_PART,
                    "the request part is given twice",
                ));
            }
            *request_bytes = Some(read_part(&mut field, &name, limits.request_bytes).await?);
        } else {
            if photos.len() >= facefit_core::landmarks::View::ALL.len() {
                return Err(Problem::invalid(
                    name,
                    "more photo parts than views (at most five)",
                ));
            }
            if photos.contains_key(&name) {
                return Err(Problem::invalid(name, "this part is given twice"));
            }
            let bytes = read_part(&mut field, &name, limits.photo_bytes).await?;
            photos.insert(name, bytes);
        }
    }
    Ok(())
}

/// The checks made before a submission's body is read: shutdown, the Idempotency-Key
/// header, the tenant's rate and active jobs, the queue depth.
async fn admit(app: &AppState, tenant: &Arc<str>, headers: &HeaderMap) -> Result<(), Problem> {
    let limits = &app.config.limits;
    if *app.shutdown.borrow() {
        return Err(Problem::unavailable("facefit is shutting down", 5));
    }
    // A retry of a submission the service already holds is answered whatever the load.
    if let Some(key) = idempotency_key(headers)?
        && app.store.idempotency_known(tenant, &key).await?
    {
        return Ok(());
    }
    if let Err(wait) = app.limiter.take(tenant) {
        return Err(Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate-limited",
            "Too many submissions",
            format!(
                "tenant {tenant} may submit {} fits per second (bursts of {})",
                limits.tenant_submit_per_s, limits.tenant_submit_burst
            ),
        )
        .retry_after(wait.ceil() as u64));
    }
    let (queued, active) = app.store.queue_counts(tenant).await?;
    if queued as u64 >= limits.queue_depth {
        return Err(Problem::unavailable(
            format!("{queued} fits are queued, the most facefit accepts; try again later"),
            30,
        ));
    }
    if active as u64 >= limits.tenant_active_jobs {
        return Err(Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            "too-many-jobs",
            "Too many unfinished fits",
            format!(
                "tenant {tenant} has {active} queued or running fits, the most allowed at once"
            ),
        )
        .retry_after(10));
    }

    Ok(())
}

/// Reads and discards the rest of a multipart body.
async fn drain(multipart: &mut Multipart) {
    while let Ok(Some(mut field)) = multipart.next_field().await {
        while let Ok(Some(_)) = field.chunk().await {}
    }
}

/// `POST /v1/fits`.
pub async fn submit(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, Problem> {
    let limits = &app.config.limits;
    // Uploads are held in memory while they are checked: bound how many at once.
    let Ok(_upload) = app.uploads.try_acquire() else {
        return Err(Problem::unavailable(
            format!(
                "{} uploads are being received, the most at once; try again shortly",
                limits.concurrent_uploads
            ),
            2,
        ));
    };
    if let Err(problem) = admit(&app, &tenant, &headers).await {
        // Read the body anyway (the body limit bounds it): a client still sending gets
        // this answer, with its Retry-After, rather than a reset connection.
        if let Ok(mut multipart) = multipart {
            drain(&mut multipart).await;
        }
        return Err(problem);
    }
    let key = idempotency_key(&headers)?;

    // The parts: the request document and one photo per view, in any order.
    let mut multipart = multipart.map_err(|e| {
        Problem::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            "Expected multipart/form-data",
            format!(
                "{}; send a `request` part with the fit request JSON and one part per photo",
                e.body_text()
            ),
        )
        .at("Content-Type")
    })?;
    let mut request_bytes = None;
    let mut photos: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    let parts = read_parts(&mut multipart, &mut request_bytes, &mut photos, limits).await;
    if let Err(problem) = parts {
        drain(&mut multipart).await;
        return Err(problem);
    }
    let request_bytes = request_bytes.ok_or_else(|| {
        Problem::invalid(
            REQUEST_PART,
            "no part named `request` with the fit request JSON",
        )
    })?;
    let mut request: FitRequest = parse_json(&request_bytes, "request")?;
    crate::fit::options(&request).map_err(|e| bad_input(&format!("request.{}", e.0)))?;
    crate::fit::check(&request).map_err(|e| bad_input(&format!("request.{}", e.0)))?;
    if let Some(w) = &request.webhook {
        check_webhook(w, app.config.webhooks.allow_private_hosts).map_err(|p| {
            let field = format!("request.{}", p.field.as_deref().unwrap_or("webhook"));
            p.at(field)
        })?;
    }

    // Every view's photo, and nothing else.
    let mut ordered = Vec::with_capacity(request.views.len());
    for (i, v) in request.views.iter().enumerate() {
        let bytes = photos.remove(&v.photo).ok_or_else(|| {
            Problem::invalid(
                format!("request.views[{i}].photo"),
                format!("no multipart part named {:?}", v.photo),
            )
        })?;
        ordered.push(bytes);
    }
    if let Some(extra) = photos.keys().next() {
        return Err(Problem::invalid(
            extra.clone(),
            "this part is not the photo of any view",
        ));
    }

    // Photos: checked (type, pixel count from the header), decoded and re-encoded
    // without metadata, off the reactor.
    let photo_limits = PhotoLimits {
        max_bytes: limits.photo_bytes,
        max_pixels: limits.photo_pixels,
        ..PhotoLimits::default()
    };
    let parts: Vec<String> = request.views.iter().map(|v| v.photo.clone()).collect();
    let (sanitised, body_hash) = tokio::task::spawn_blocking(move || {
        // Same request and photos → same body hash, whatever the multipart boundary.
        let mut digests = Vec::with_capacity(32 * (ordered.len() * 2 + 1));
        digests.extend_from_slice(&sha256(&request_bytes));
        for (name, bytes) in parts.iter().zip(&ordered) {
            digests.extend_from_slice(&sha256(name.as_bytes()));
            digests.extend_from_slice(&sha256(bytes));
        }
        let sanitised = ordered
            .iter()
            .enumerate()
            .map(|(i, bytes)| {
                facefit_core::photo::sanitise(bytes, &photo_limits)
                    .map_err(|e| photo_problem(format!("request.views[{i}].photo"), &parts[i], &e))
            })
            .collect::<Result<Vec<_>, Problem>>()?;
        Ok::<_, Problem>((sanitised, sha256(&digests)))
    })
    .await
    .map_err(|e| Problem::internal(&e))??;

    let id = format!("fit_{}", hex(&random_bytes::<12>()));
    let photo_dir = app.blobs.photos_dir(&id);
    for (i, (view, clean)) in request.views.iter_mut().zip(&sanitised).enumerate() {
        let ext = match clean.format {
            facefit_core::photo::PhotoFormat::Jpeg => "jpg",
            facefit_core::photo::PhotoFormat::Png => "png",
        };
        view.photo = format!("{i}.{ext}");
        view.focal_px = view
            .focal_px
            .or_else(|| clean.metadata.focal_px(clean.width, clean.height));
    }
    let stored = serde_json::to_string(&request).map_err(|e| Problem::internal(&e))?;
    {
        let blobs = app.blobs.clone();
        let dir = photo_dir.clone();
        let files: Vec<(String, Vec<u8>)> = request
            .views
            .iter()
            .zip(sanitised)
            .map(|(v, s)| (v.photo.clone(), s.bytes))
            .collect();
        tokio::task::spawn_blocking(move || {
            files
                .iter()
                .try_for_each(|(name, bytes)| blobs.put(&dir.join(name), bytes))
        })
        .await
        .map_err(|e| Problem::internal(&e))?
        .map_err(|e| Problem::internal(&e))?;
    }

    let inserted = app
        .store
        .insert_job(NewJob {
            id: &id,
            tenant: &tenant,
            request: &stored,
            idempotency: key.as_deref().map(|k| (k, body_hash)),
        })
        .await;
    let existing = match inserted {
        Ok(Inserted::New(job)) => {
            metrics::counter!("facefit_fits_submitted_total").increment(1);
            app.wake.notify_one();
            // The job as inserted, queued: a worker may have claimed it by now, which
            // its events and `GET` show.
            return Ok(job_response(StatusCode::ACCEPTED, &job));
        }
        Ok(Inserted::Replayed(existing)) => existing,
        Ok(Inserted::Conflict) => {
            erase_job(&app, &id).await;
            return Err(Problem::invalid(
                "Idempotency-Key",
                "this key was used with a different request; use a new key for a new fit",
            ));
        }
        Err(e) => {
            erase_job(&app, &id).await;
            return Err(e.into());
        }
    };
    // A replay: this request's photos go, the existing job answers.
    erase_job(&app, &id).await;
    let job = app
        .store
        .job(&tenant, &existing)
        .await?
        .ok_or_else(|| no_such_job(&existing))?;
    let mut response = job_response(StatusCode::ACCEPTED, &job);
    response
        .headers_mut()
        .insert("idempotent-replayed", HeaderValue::from_static("true"));
    Ok(response)
}

/// Erases a job's files off the reactor (errors are logged).
async fn erase_job(app: &AppState, id: &str) {
    let blobs = app.blobs.clone();
    let job = id.to_string();
    match tokio::task::spawn_blocking(move || blobs.erase_job(&job)).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::error!(job = %id, error = %e, "erasing a job's files"),
        Err(e) => tracing::error!(job = %id, error = %e, "erasing a job's files"),
    }
}

/// `GET /v1/fits/{id}`.
pub async fn get(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let job = app
        .store
        .job(&tenant, &id)
        .await?
        .ok_or_else(|| no_such_job(&id))?;
    Ok(job_response(StatusCode::OK, &job))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    status: Option<String>,
    limit: Option<i64>,
    cursor: Option<String>,
}

#[derive(Serialize)]
struct Page {
    items: Vec<Resource>,
    /// Pass as `cursor` for the next page; absent on the last.
    #[serde(skip_serializing_if = "Option::is_none")]
    next_cursor: Option<String>,
}

/// `GET /v1/fits?status=&limit=&cursor=`: the tenant's jobs, newest first.
pub async fn list(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    query: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Response, Problem> {
    let Query(q) = query.map_err(|e| Problem::invalid("(query)", e.body_text()))?;
    let status = q
        .status
        .as_deref()
        .map(str::parse::<Status>)
        .transpose()
        .map_err(|e| Problem::invalid("status", e))?;
    let limit = q.limit.unwrap_or(20);
    if !(1..=100).contains(&limit) {
        return Err(Problem::invalid("limit", "must be 1 to 100"));
    }
    let after = q
        .cursor
        .as_deref()
        .map(|c| {
            URL_SAFE_NO_PAD
                .decode(c)
                .ok()
                .and_then(|b| String::from_utf8(b).ok())
                .and_then(|s| {
                    let (at, id) = s.split_once(':')?;
                    Some((at.parse::<i64>().ok()?, id.to_string()))
                })
                .ok_or_else(|| Problem::invalid("cursor", "not a cursor this API returned"))
        })
        .transpose()?;
    let jobs = app.store.jobs(&tenant, status, after, limit + 1).await?;
    let more = jobs.len() as i64 > limit;
    let jobs = &jobs[..jobs.len().min(limit as usize)];
    let next_cursor = more
        .then(|| jobs.last())
        .flatten()
        .map(|j| URL_SAFE_NO_PAD.encode(format!("{}:{}", j.created_at, j.id)));
    Ok(axum::Json(Page {
        items: jobs.iter().map(Resource::new).collect(),
        next_cursor,
    })
    .into_response())
}

/// `POST /v1/fits/{id}/cancel`: a queued job is canceled at once, a running one at its
/// next stage boundary.
pub async fn cancel(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let job = app
        .store
        .request_cancel(&tenant, &id)
        .await?
        .ok_or_else(|| no_such_job(&id))?;
    if job.status.is_final() {
        crate::jobs::finished(&app, &job.id, job.status).await;
    } else {
        app.signal_cancel(&id);
    }
    Ok(job_response(StatusCode::ACCEPTED, &job))
}

/// `DELETE /v1/fits/{id}`: cancels the job if it runs, then erases its photos, results
/// and rows.
pub async fn delete(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let mut job = app
        .store
        .request_cancel(&tenant, &id)
        .await?
        .ok_or_else(|| no_such_job(&id))?;
    app.signal_cancel(&id);
    // A running fit stops at its next stage boundary; wait for it (bounded), so that
    // nothing of the job is written after the erasure below.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
    while job.status == Status::Running && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
        match app.store.job(&tenant, &id).await? {
            Some(j) => job = j,
            None => break,
        }
    }
    app.store.delete_job(&tenant, &id).await?;
    let blobs = app.blobs.clone();
    tokio::task::spawn_blocking(move || blobs.erase_job(&id))
        .await
        .map_err(|e| Problem::internal(&e))?
        .map_err(|e| Problem::internal(&e))?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// `GET /v1/fits/{id}/events`: Server-Sent Events, a `progress` event on every change
/// and a final `done` event (each carries the job resource).
pub async fn events(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let first = app
        .store
        .job(&tenant, &id)
        .await?
        .ok_or_else(|| no_such_job(&id))?;
    struct Follow {
        app: AppState,
        tenant: Arc<str>,
        id: String,
        last: Option<(Status, Option<String>, i64, i64, bool)>,
        pending: Option<Job>,
        ended: bool,
    }
    let start = Follow {
        app,
        tenant,
        id,
        last: None,
        pending: Some(first),
        ended: false,
    };
    let stream = futures_util::stream::unfold(start, |mut s| async move {
        if s.ended {
            return None;
        }
        loop {
            let job = match s.pending.take() {
                Some(j) => Some(j),
                None => {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    if *s.app.shutdown.borrow() {
                        return None;
                    }
                    s.app.store.job(&s.tenant, &s.id).await.ok()?
                }
            };
            let Some(job) = job else {
                // Erased while followed.
                s.ended = true;
                let e = Event::default().event("deleted").data(s.id.clone());
                return Some((Ok::<_, Infallible>(e), s));
            };
            // Lease renewals touch `updated_at` every second: not an event.
            let key = (
                job.status,
                job.stage.clone(),
                (job.fraction * 1000.0) as i64,
                job.attempts,
                job.cancel_requested,
            );
            if s.last.as_ref() == Some(&key) {
                continue;
            }
            s.last = Some(key);
            let done = job.status.is_final();
            let data = serde_json::to_string(&Resource::new(&job)).unwrap_or_default();
            let event = Event::default()
                .event(if done { "done" } else { "progress" })
                .data(data);
            s.ended = done;
            return Some((Ok(event), s));
        }
    });
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
        .into_response())
}

/// A published file of a succeeded job.
async fn published(
    app: &AppState,
    tenant: &str,
    id: &str,
    file: &str,
    content_type: &'static str,
) -> Result<Response, Problem> {
    let job = app
        .store
        .job(tenant, id)
        .await?
        .ok_or_else(|| no_such_job(id))?;
    let (Status::Succeeded, Some(attempt)) = (job.status, job.result_attempt) else {
        let problem = Problem::new(
            StatusCode::CONFLICT,
            "not-ready",
            "The fit has no results",
            format!(
                "the job is {}; results exist once it has succeeded",
                job.status
            ),
        );
        return Err(if job.status.is_final() {
            problem
        } else {
            problem.retry_after(POLL_AFTER.as_secs())
        });
    };
    let files: Vec<String> = job
        .result_files
        .as_deref()
        .and_then(|f| serde_json::from_str(f).ok())
        .unwrap_or_default();
    if !files.iter().any(|f| f == file) {
        return Err(Problem::not_found(format!("the fit has no file {file:?}")));
    }
    let path = app.blobs.attempt_dir(id, attempt).join(file);
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| Problem::internal(&format!("{}: {e}", path.display())))?;
    Ok((
        [(header::CONTENT_TYPE, HeaderValue::from_static(content_type))],
        bytes,
    )
        .into_response())
}

/// `GET /v1/fits/{id}/result.glb`, `texture.png`, `texture.jpg`, `report.json`.
pub async fn result_file(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let (stored, content_type) = match file.as_str() {
        "result.glb" => ("head.glb", "model/gltf-binary"),
        "texture.png" => ("texture.png", "image/png"),
        "texture.jpg" => ("texture.jpg", "image/jpeg"),
        "report.json" => ("report.json", "application/json"),
        _ => {
            return Err(Problem::not_found(format!(
                "no result {file:?}; results: result.glb, texture.png or texture.jpg, \
                 report.json, previews/NAME.jpg"
            )));
        }
    };
    published(&app, &tenant, &id, stored, content_type).await
}

/// `GET /v1/fits/{id}/previews/{name}.jpg`.
pub async fn preview(
    State(app): State<AppState>,
    Tenant(tenant): Tenant,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, Problem> {
    if !crate::storage::blobs::is_safe_name(&name) {
        return Err(Problem::not_found(format!("no preview {name:?}")));
    }
    published(&app, &tenant, &id, &format!("preview/{name}"), "image/jpeg").await
}
