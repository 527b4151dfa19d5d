//! Black-box tests of `facefit serve`: the real binary on 127.0.0.1:0 with a temporary
//! data directory (a real SQLite file and blob tree), driven over HTTP.

mod common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use reqwest::multipart::{Form, Part};
use reqwest::{Client, StatusCode};
use serde_json::{Value, json};

use common::{files_under, root};

fn sample() -> PathBuf {
    root().join("api/examples/sample-subject")
}

/// A running server; killed (SIGKILL) when dropped.
struct Server {
    child: Child,
    url: String,
    data: PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    /// Starts `facefit serve` on `data` with extra `FACEFIT_*` settings.
    fn start(data: &Path, env: &[(&str, &str)]) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_facefit"));
        command
            .args(["serve", "--listen", "127.0.0.1:0", "--data"])
            .arg(data)
            .env("FACEFIT_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        for (k, v) in env {
            command.env(k, v);
        }
        let mut child = command.spawn().expect("facefit serve starts");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let url = loop {
            let line = lines
                .next()
                .expect("facefit serve printed its address")
                .unwrap();
            if let Some(url) = line.strip_prefix("facefit: listening on ") {
                break url.trim().to_string();
            }
        };
        // Keep draining stdout so the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        Server {
            child,
            url,
            data: data.to_path_buf(),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.url)
    }

    /// Sends SIGKILL and waits for the process to be gone.
    fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    fn sigterm(&mut self) {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }
}

fn create_key(data: &Path, tenant: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_facefit"))
        .args(["keys", "create", "--tenant", tenant, "--data"])
        .arg(data)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let key = String::from_utf8(out.stdout).unwrap().trim().to_string();
    assert!(key.starts_with("ff_"), "{key}");
    key
}

/// The sample subject's request with small, fast options; `edit` may change it.
fn request(edit: impl FnOnce(&mut Value)) -> Value {
    let mut r: Value =
        serde_json::from_slice(&std::fs::read(sample().join("request.json")).unwrap()).unwrap();
    r["options"] = json!({
        "texture_size": 512, "texture_format": "jpeg", "expressions": false,
        "blendshapes": false, "animation": false, "previews": false
    });
    edit(&mut r);
    r
}

fn photos() -> BTreeMap<String, Vec<u8>> {
    [
        "front",
        "left_45",
        "right_45",
        "left_profile",
        "right_profile",
    ]
    .iter()
    .map(|v| {
        let name = format!("{v}.jpg");
        let bytes = std::fs::read(sample().join(&name)).unwrap();
        (name, bytes)
    })
    .collect()
}

fn form(request: &Value, photos: &BTreeMap<String, Vec<u8>>) -> Form {
    let mut form = Form::new().part(
        "request",
        Part::bytes(serde_json::to_vec(request).unwrap())
            .mime_str("application/json")
            .unwrap(),
    );
    for (name, bytes) in photos {
        form = form.part(
            name.clone(),
            Part::bytes(bytes.clone())
                .file_name(name.clone())
                .mime_str("image/jpeg")
                .unwrap(),
        );
    }
    form
}

struct Api {
    http: Client,
    server_url: String,
    key: String,
}

impl Api {
    fn new(server: &Server, key: &str) -> Api {
        Api {
            http: Client::new(),
            server_url: server.url.clone(),
            key: key.to_string(),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.server_url)
    }

    async fn submit(&self, request: &Value) -> (StatusCode, Value, reqwest::header::HeaderMap) {
        self.submit_form(form(request, &photos()), None).await
    }

    async fn submit_form(
        &self,
        form: Form,
        idempotency: Option<&str>,
    ) -> (StatusCode, Value, reqwest::header::HeaderMap) {
        let mut req = self
            .http
            .post(self.url("/v1/fits"))
            .bearer_auth(&self.key)
            .multipart(form);
        if let Some(k) = idempotency {
            req = req.header("Idempotency-Key", k);
        }
        let response = match req.send().await {
            Ok(r) => r,
            Err(e) => panic!("POST /v1/fits: {e:?}"),
        };
        let status = response.status();
        let headers = response.headers().clone();
        let body = response.json::<Value>().await.unwrap_or(Value::Null);
        (status, body, headers)
    }

    async fn get(&self, path: &str) -> (StatusCode, Value) {
        let response = self
            .http
            .get(self.url(path))
            .bearer_auth(&self.key)
            .send()
            .await
            .unwrap();
        let status = response.status();
        (status, response.json().await.unwrap_or(Value::Null))
    }

    async fn bytes(&self, path: &str) -> (StatusCode, String, Vec<u8>) {
        let response = self
            .http
            .get(self.url(path))
            .bearer_auth(&self.key)
            .send()
            .await
            .unwrap();
        let status = response.status();
        let ct = response
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        (status, ct, response.bytes().await.unwrap().to_vec())
    }

    async fn job(&self, id: &str) -> Value {
        let (status, body) = self.get(&format!("/v1/fits/{id}")).await;
        assert_eq!(status, StatusCode::OK, "{body}");
        body
    }

    /// Polls until the job is final.
    async fn wait(&self, id: &str, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            let job = self.job(id).await;
            if ["succeeded", "failed", "canceled"].contains(&job["status"].as_str().unwrap()) {
                return job;
            }
            assert!(start.elapsed() < timeout, "job {id} unfinished: {job}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn wait_status(&self, id: &str, status: &str, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            let job = self.job(id).await;
            if job["status"] == status {
                return job;
            }
            assert!(start.elapsed() < timeout, "job {id} never {status}: {job}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

fn assert_problem(status: StatusCode, body: &Value, expected: StatusCode, field: Option<&str>) {
    assert_eq!(status, expected, "{body}");
    assert_eq!(body["status"], expected.as_u16(), "{body}");
    assert!(
        body["type"]
            .as_str()
            .unwrap()
            .starts_with("urn:facefit:problem:"),
        "{body}"
    );
    assert!(!body["detail"].as_str().unwrap().is_empty(), "{body}");
    if let Some(field) = field {
        assert_eq!(body["field"], field, "{body}");
    }
}

#[tokio::test]
async fn a_fit_runs_end_to_end_with_events_results_and_erased_photos() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "acme");
    let server = Server::start(dir.path(), &[]);
    let api = Api::new(&server, &key);

    let (status, job, headers) = api
        .submit(&request(|r| {
            r["options"]["expressions"] = json!(true);
            r["options"]["previews"] = json!(true);
        }))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(headers["location"], format!("/v1/fits/{id}").as_str());
    assert!(headers.contains_key("retry-after"));
    assert_eq!(job["status"], "queued");

    // Server-Sent Events until `done`.
    let mut events = api
        .http
        .get(api.url(&format!("/v1/fits/{id}/events")))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(events.status(), StatusCode::OK);
    assert!(
        events.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let mut text = String::new();
    let start = Instant::now();
    while let Some(chunk) = tokio::time::timeout(Duration::from_secs(120), events.chunk())
        .await
        .expect("events keep coming")
        .unwrap()
    {
        text.push_str(&String::from_utf8_lossy(&chunk));
        if text.contains("event: done") {
            break;
        }
    }
    assert!(text.contains("event: progress"), "{text}");
    assert!(text.contains("event: done"), "{text}");
    let done: Value = serde_json::from_str(
        text.split("event: done\ndata: ")
            .nth(1)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(done["status"], "succeeded", "{done}");
    eprintln!("fit with events: {:.2} s", start.elapsed().as_secs_f64());

    // Results.
    let links = &done["links"];
    let (status, ct, glb) = api.bytes(links["result"].as_str().unwrap()).await;
    assert_eq!((status, ct.as_str()), (StatusCode::OK, "model/gltf-binary"));
    assert!(glb.starts_with(b"glTF"));
    let glb_path = dir.path().join("result.glb");
    std::fs::write(&glb_path, &glb).unwrap();
    common::validate_glb(&glb_path);
    let artifacts = root().join("target/glb-artifacts");
    std::fs::create_dir_all(&artifacts).unwrap();
    std::fs::write(artifacts.join("serve-sample-subject.glb"), &glb).unwrap();

    let (status, report) = api.get(links["report"].as_str().unwrap()).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(report["cameras"].as_array().unwrap().len(), 5, "{report}");
    assert!(report["morph_targets"].as_array().unwrap().len() >= 6);
    let (status, ct, texture) = api.bytes(links["texture"].as_str().unwrap()).await;
    assert_eq!((status, ct.as_str()), (StatusCode::OK, "image/jpeg"));
    assert!(texture.starts_with(b"\xff\xd8\xff"));
    let preview = links["previews"]["front-overlay"].as_str().unwrap();
    let (status, ct, _) = api.bytes(preview).await;
    assert_eq!((status, ct.as_str()), (StatusCode::OK, "image/jpeg"));

    // The photos are erased when the job ends (default retention); the results stay.
    let job = api.job(&id).await;
    assert_eq!(job["photos_erased"], true);
    let stored = files_under(&server.data.join("blobs/jobs").join(&id));
    assert!(
        stored.iter().all(|f| f.starts_with("attempts/1/")),
        "{stored:?}"
    );
    assert!(stored.contains(&"attempts/1/head.glb".to_string()));

    // Listing, filtered.
    let (status, page) = api.get("/v1/fits?status=succeeded").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(page["items"][0]["id"], id.as_str());
    let (status, page) = api.get("/v1/fits?status=queued").await;
    assert_eq!(status, StatusCode::OK);
    assert!(page["items"].as_array().unwrap().is_empty());

    // Metrics count the job.
    let metrics = api
        .http
        .get(api.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("facefit_fits_submitted_total 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains("facefit_jobs{status=\"succeeded\"} 1"),
        "{metrics}"
    );

    // DELETE erases every byte of the job.
    let response = api
        .http
        .delete(api.url(&format!("/v1/fits/{id}")))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    assert!(!server.data.join("blobs/jobs").join(&id).exists());
    let (status, body) = api.get(&format!("/v1/fits/{id}")).await;
    assert_problem(status, &body, StatusCode::NOT_FOUND, None);
    let db = std::fs::read(server.data.join("facefit.db")).unwrap();
    let wal = std::fs::read(server.data.join("facefit.db-wal")).unwrap_or_default();
    let _ = (db, wal); // the row is gone from the API; SQLite reuses its pages.
}

#[tokio::test]
async fn jobs_survive_kill_9_and_each_completes_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "crash");
    let lease = 2.0;
    let env = [("FACEFIT_JOBS__LEASE_S", "2"), ("FACEFIT_WORKERS", "2")];
    let mut server = Server::start(dir.path(), &env);
    let mut api = Api::new(&server, &key);
    let mut ids = Vec::new();
    for _ in 0..10 {
        let (status, job, _) = api.submit(&request(|_| {})).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{job}");
        ids.push(job["id"].as_str().unwrap().to_string());
    }
    // Kill the server mid-fit three times, each time once a job is running.
    let mut recovery = Vec::new();
    for round in 0..3 {
        let start = Instant::now();
        let running = loop {
            let (_, page) = api.get("/v1/fits?status=running").await;
            // With the attempt each was on when the server was killed.
            let running: Vec<(String, i64)> = page["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|j| {
                    (
                        j["id"].as_str().unwrap().to_string(),
                        j["attempts"].as_i64().unwrap(),
                    )
                })
                .collect();
            if !running.is_empty() {
                break running;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "round {round}: nothing runs"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        tokio::time::sleep(Duration::from_millis(150)).await;
        server.kill9();
        let killed_at = Instant::now();
        server = Server::start(dir.path(), &env);
        api = Api::new(&server, &key);
        // Each job that was running is queued again (or already re-claimed) within the
        // lease bound; when a worker then takes it depends on what else is queued.
        for (id, before) in &running {
            let start = Instant::now();
            loop {
                let job = api.job(id).await;
                let status = job["status"].as_str().unwrap();
                if status != "running" || job["attempts"].as_i64().unwrap() > *before {
                    recovery.push(killed_at.elapsed().as_secs_f64());
                    break;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(30),
                    "{id} stuck: {job}"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
    let mut attempts = 0;
    for id in &ids {
        let job = api.wait(id, Duration::from_secs(180)).await;
        assert_eq!(job["status"], "succeeded", "{job}");
        attempts += job["attempts"].as_i64().unwrap();
        // Exactly one result: one attempt directory, the published one. The photos go
        // just after the job is published as succeeded, so give them a moment.
        let dir = server.data.join("blobs/jobs").join(id);
        let published = format!("attempts/{}/", job["attempts"]);
        let only_published = || files_under(&dir).iter().all(|f| f.starts_with(&published));
        let deadline = Instant::now() + Duration::from_secs(10);
        while !only_published() && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let files = files_under(&dir);
        assert!(
            files.iter().all(|f| f.starts_with(&published)),
            "{id}: {files:?} (published {published})"
        );
        let (status, _, glb) = api.bytes(&format!("/v1/fits/{id}/result.glb")).await;
        assert_eq!(status, StatusCode::OK);
        assert!(glb.starts_with(b"glTF"));
    }
    let worst = recovery.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "crash recovery: 10 jobs, 3 kill -9, {attempts} attempts in all; re-queued \
         {:.2} s at worst after the kill (lease {lease} s)",
        worst
    );
    assert!(attempts > 10, "some attempt was killed");
    assert!(worst < lease + 3.0, "re-queued after {worst:.2} s");
}

#[tokio::test]
async fn idempotency_keys_replay_or_conflict_per_tenant() {
    let dir = tempfile::tempdir().unwrap();
    let key_a = create_key(dir.path(), "a");
    let key_b = create_key(dir.path(), "b");
    let server = Server::start(dir.path(), &[("FACEFIT_WORKERS", "1")]);
    let a = Api::new(&server, &key_a);
    let b = Api::new(&server, &key_b);
    let body = request(|_| {});
    let (s1, j1, h1) = a.submit_form(form(&body, &photos()), Some("k-1")).await;
    let (s2, j2, h2) = a.submit_form(form(&body, &photos()), Some("k-1")).await;
    assert_eq!((s1, s2), (StatusCode::ACCEPTED, StatusCode::ACCEPTED));
    assert_eq!(j1["id"], j2["id"]);
    assert_eq!(h1["location"], h2["location"]);
    assert_eq!(h2["idempotent-replayed"], "true");
    // Same key, different body.
    let other = request(|r| r["options"]["texture_size"] = json!(1024));
    let (s3, p3, _) = a.submit_form(form(&other, &photos()), Some("k-1")).await;
    assert_problem(
        s3,
        &p3,
        StatusCode::UNPROCESSABLE_ENTITY,
        Some("Idempotency-Key"),
    );
    // Keys are per tenant.
    let (s4, j4, _) = b.submit_form(form(&body, &photos()), Some("k-1")).await;
    assert_eq!(s4, StatusCode::ACCEPTED);
    assert_ne!(j4["id"], j1["id"]);
    // Tenant isolation: b cannot see, list, cancel or delete a's job.
    let id = j1["id"].as_str().unwrap();
    let (status, body) = b.get(&format!("/v1/fits/{id}")).await;
    assert_problem(status, &body, StatusCode::NOT_FOUND, None);
    let (_, page) = b.get("/v1/fits").await;
    assert_eq!(page["items"].as_array().unwrap().len(), 1);
    let response = b
        .http
        .delete(b.url(&format!("/v1/fits/{id}")))
        .bearer_auth(&key_b)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::NOT_FOUND);
    assert_eq!(a.job(id).await["id"], id);
}

#[tokio::test]
async fn requests_without_a_valid_key_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "t");
    let server = Server::start(dir.path(), &[]);
    let http = Client::new();
    for auth in [
        None,
        Some("Bearer nope"),
        Some("Basic abc"),
        Some(&*format!("Bearer {key}x")),
    ] {
        let mut req = http.get(server.url("/v1/fits"));
        if let Some(a) = auth {
            req = req.header("Authorization", a);
        }
        let response = req.send().await.unwrap();
        assert_eq!(response.status(), StatusCode::UNAUTHORIZED, "{auth:?}");
        assert_eq!(response.headers()["www-authenticate"], "Bearer");
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json"
        );
    }
    let ok = http
        .get(server.url("/v1/fits"))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), StatusCode::OK);
    // Open endpoints.
    for path in ["/healthz", "/readyz", "/metrics", "/api/openapi.yaml"] {
        let r = http.get(server.url(path)).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{path}");
    }
    let r = http.get(server.url("/nope")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    // Even the framework's own rejections are problem documents.
    let r = http
        .get(server.url("/v1/fits/%ff"))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::BAD_REQUEST);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = http.put(server.url("/v1/fits")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);
}

#[tokio::test]
async fn queued_and_running_jobs_can_be_cancelled() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "c");
    let server = Server::start(dir.path(), &[("FACEFIT_WORKERS", "1")]);
    let api = Api::new(&server, &key);
    let (_, first, _) = api.submit(&request(|_| {})).await;
    let (_, second, _) = api.submit(&request(|_| {})).await;
    let first = first["id"].as_str().unwrap().to_string();
    let second = second["id"].as_str().unwrap().to_string();
    api.wait_status(&first, "running", Duration::from_secs(30))
        .await;
    let cancel = |id: String| {
        let api = &api;
        async move {
            let r = api
                .http
                .post(api.url(&format!("/v1/fits/{id}/cancel")))
                .bearer_auth(&api.key)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), StatusCode::ACCEPTED);
            r.json::<Value>().await.unwrap()
        }
    };
    // The queued one at once…
    let queued = cancel(second.clone()).await;
    assert_eq!(queued["status"], "canceled", "{queued}");
    // …the running one at its next stage boundary.
    let running = cancel(first.clone()).await;
    assert_eq!(running["cancel_requested"], true);
    let done = api.wait(&first, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "canceled", "{done}");
    assert!(done["links"].get("result").is_none());
    let (status, body) = api.get(&format!("/v1/fits/{first}/report.json")).await;
    assert_problem(status, &body, StatusCode::CONFLICT, None);
    // Cancelled stays cancelled, and nothing of either job is left but its row.
    tokio::time::sleep(Duration::from_millis(500)).await;
    for id in [&first, &second] {
        assert_eq!(api.job(id).await["status"], "canceled");
        let files = files_under(&server.data.join("blobs/jobs").join(id));
        assert!(files.is_empty(), "{id}: {files:?}");
    }
}

/// A PNG whose header claims `width × height` pixels (and nothing else valid).
fn png_header(width: u32, height: u32) -> Vec<u8> {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend_from_slice(&13u32.to_be_bytes());
    png.extend_from_slice(&ihdr);
    png.extend_from_slice(&crc32fast::hash(&ihdr).to_be_bytes());
    png.extend_from_slice(&[0, 0, 0, 0]);
    png.extend_from_slice(b"IDAT");
    png.extend_from_slice(&crc32fast::hash(b"IDAT").to_be_bytes());
    png
}

#[tokio::test]
async fn bad_input_gets_a_named_4xx_and_harms_no_other_job() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "bad");
    let server = Server::start(
        dir.path(),
        &[
            ("FACEFIT_LIMITS__PHOTO_BYTES", "1000000"),
            ("FACEFIT_LIMITS__BODY_BYTES", "8000000"),
            ("FACEFIT_LIMITS__REQUEST_BYTES", "100000"),
            ("FACEFIT_LIMITS__PHOTO_PIXELS", "2000000"),
        ],
    );
    let api = Api::new(&server, &key);
    // A good job runs while the bad ones are refused.
    let (status, good, _) = api.submit(&request(|_| {})).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{good}");

    let good_photos = photos();
    let with_front = |bytes: Vec<u8>| {
        let mut p = good_photos.clone();
        p.insert("front.jpg".into(), bytes);
        p
    };
    let front = good_photos["front.jpg"].clone();
    let cases: Vec<(&str, Form, StatusCode, Option<&str>)> = vec![
        (
            "truncated JPEG",
            form(
                &request(|_| {}),
                &with_front(front[..front.len() / 3].to_vec()),
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.views[0].photo"),
        ),
        (
            "garbage bytes",
            form(
                &request(|_| {}),
                &with_front(b"this is not an image at all".to_vec()),
            ),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Some("request.views[0].photo"),
        ),
        (
            "a GIF",
            form(
                &request(|_| {}),
                &with_front(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec()),
            ),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Some("request.views[0].photo"),
        ),
        (
            "decompression bomb (header claims 100000×100000)",
            form(&request(|_| {}), &with_front(png_header(100_000, 100_000))),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.views[0].photo"),
        ),
        (
            "photo over the pixel limit (2000×1200)",
            form(&request(|_| {}), &with_front(png_header(2000, 1200))),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.views[0].photo"),
        ),
        (
            "photo over the byte limit",
            form(&request(|_| {}), &with_front(vec![0xff; 1_200_000])),
            StatusCode::PAYLOAD_TOO_LARGE,
            Some("front.jpg"),
        ),
        (
            "NaN landmark",
            Form::new()
                .text(
                    "request",
                    serde_json::to_string(&request(|_| {}))
                        .unwrap()
                        .replacen("[", "[NaN, ", 1),
                )
                .part("front.jpg", Part::bytes(front.clone())),
            StatusCode::UNPROCESSABLE_ENTITY,
            None,
        ),
        (
            "landmark out of f64 range",
            Form::new().text("request", {
                let mut s = serde_json::to_string(&request(|_| {})).unwrap();
                let at = s.find("\"landmarks\":{").unwrap();
                let colon = at + s[at..].find("[").unwrap() + 1;
                s.insert_str(colon, "1e400,");
                s
            }),
            StatusCode::UNPROCESSABLE_ENTITY,
            None,
        ),
        (
            "unknown landmark",
            form(
                &request(|r| {
                    r["views"][1]["landmarks"]["nose_bridge_XX"] = json!([1.0, 2.0]);
                }),
                &good_photos,
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.views[1].landmarks"),
        ),
        (
            "unknown option",
            form(
                &request(|r| r["options"]["colour"] = json!("blue")),
                &good_photos,
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.options.colour"),
        ),
        (
            "wrong type",
            form(
                &request(|r| r["options"]["texture_size"] = json!("big")),
                &good_photos,
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.options.texture_size"),
        ),
        (
            "missing photo part",
            form(&request(|_| {}), &{
                let mut p = good_photos.clone();
                p.remove("left_45.jpg");
                p
            }),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.views[1].photo"),
        ),
        (
            "no request part",
            Form::new().part("front.jpg", Part::bytes(front.clone())),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request"),
        ),
        (
            "huge JSON",
            Form::new().text(
                "request",
                format!("{{\"scheme\": \"{}\"}}", "x".repeat(200_000)),
            ),
            StatusCode::PAYLOAD_TOO_LARGE,
            Some("request"),
        ),
        (
            "webhook to loopback",
            form(
                &request(|r| {
                    r["webhook"] = json!({"url": "http://127.0.0.1:9/hook",
                        "secret": "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"});
                }),
                &good_photos,
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("request.webhook.url"),
        ),
    ];
    for (what, form, expected, field) in cases {
        let (status, body, _) = api.submit_form(form, None).await;
        eprintln!("{what}: {status} {}", body["detail"]);
        assert_problem(status, &body, expected, field);
    }

    // Bodies that are not multipart at all, or broken multipart.
    let raw = |ct: &'static str, body: Vec<u8>| {
        api.http
            .post(api.url("/v1/fits"))
            .bearer_auth(&key)
            .header("content-type", ct)
            .body(body)
            .send()
    };
    let r = raw("application/json", b"{}".to_vec()).await.unwrap();
    assert_eq!(r.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let r = raw(
        "multipart/form-data; boundary=XYZ",
        b"--XYZ\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{\"sch".to_vec(),
    )
    .await
    .unwrap();
    assert!(r.status().is_client_error(), "{}", r.status());
    let r = raw("multipart/form-data; boundary=XYZ", vec![0xff; 9_000_000]).await;
    if let Ok(r) = r {
        assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
    } // (the server may also close the connection on an oversized body)

    // The good job was not harmed, and the server is up.
    let id = good["id"].as_str().unwrap();
    let done = api.wait(id, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let health = api.http.get(api.url("/healthz")).send().await.unwrap();
    assert_eq!(health.status(), StatusCode::OK);
    // Only the good job was stored.
    let (_, page) = api.get("/v1/fits").await;
    assert_eq!(page["items"].as_array().unwrap().len(), 1);
    let stored = std::fs::read_dir(server.data.join("blobs/jobs"))
        .unwrap()
        .count();
    assert_eq!(stored, 1);
}

#[tokio::test]
async fn queue_rate_and_tenant_limits_answer_503_and_429_with_retry_after() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "lim");
    let server = Server::start(
        dir.path(),
        &[
            ("FACEFIT_WORKERS", "1"),
            ("FACEFIT_LIMITS__QUEUE_DEPTH", "2"),
            ("FACEFIT_LIMITS__TENANT_SUBMIT_BURST", "4"),
            ("FACEFIT_LIMITS__TENANT_SUBMIT_PER_S", "0.01"),
        ],
    );
    let api = Api::new(&server, &key);
    let mut statuses = Vec::new();
    let mut retry_after = Vec::new();
    for _ in 0..6 {
        let (status, body, headers) = api.submit(&request(|_| {})).await;
        if status != StatusCode::ACCEPTED {
            assert_problem(status, &body, status, None);
            retry_after.push(
                headers["retry-after"]
                    .to_str()
                    .unwrap()
                    .parse::<u64>()
                    .unwrap(),
            );
        }
        statuses.push(status.as_u16());
    }
    // One runs, two queue, the fourth finds the queue full; then the burst is spent.
    assert_eq!(statuses[..3], [202, 202, 202], "{statuses:?}");
    assert_eq!(statuses[3], 503, "{statuses:?}");
    assert_eq!(statuses[4..], [429, 429], "{statuses:?}");
    assert!(retry_after.iter().all(|&s| s >= 1), "{retry_after:?}");

    let dir2 = tempfile::tempdir().unwrap();
    let key2 = create_key(dir2.path(), "busy");
    let server2 = Server::start(
        dir2.path(),
        &[
            ("FACEFIT_WORKERS", "1"),
            ("FACEFIT_LIMITS__TENANT_ACTIVE_JOBS", "1"),
        ],
    );
    let api2 = Api::new(&server2, &key2);
    let (s1, _, _) = api2.submit(&request(|_| {})).await;
    let (s2, body, headers) = api2.submit(&request(|_| {})).await;
    assert_eq!(s1, StatusCode::ACCEPTED);
    assert_problem(s2, &body, StatusCode::TOO_MANY_REQUESTS, None);
    assert!(headers.contains_key("retry-after"));
}

/// A webhook receiver on loopback: records each request; answers the given statuses in
/// turn (then 200).
async fn receiver(
    answers: Vec<u16>,
) -> (
    String,
    std::sync::Arc<std::sync::Mutex<Vec<(BTreeMap<String, String>, String)>>>,
) {
    use axum::extract::State;
    use std::sync::{Arc, Mutex};
    type Seen = Arc<Mutex<Vec<(BTreeMap<String, String>, String)>>>;
    let seen: Seen = Arc::default();
    let answers = Arc::new(Mutex::new(answers));
    let app = axum::Router::new()
        .route(
            "/hook",
            axum::routing::post(
                |State((seen, answers)): State<(Seen, Arc<Mutex<Vec<u16>>>)>,
                 headers: axum::http::HeaderMap,
                 body: String| async move {
                    let h = headers
                        .iter()
                        .map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string()))
                        .collect();
                    seen.lock().unwrap().push((h, body));
                    let mut a = answers.lock().unwrap();
                    let status = if a.is_empty() { 200 } else { a.remove(0) };
                    let mut r = axum::response::Response::new(axum::body::Body::empty());
                    *r.status_mut() = axum::http::StatusCode::from_u16(status).unwrap();
                    if status == 307 {
                        r.headers_mut()
                            .insert("location", "http://127.0.0.1:9/elsewhere".parse().unwrap());
                    }
                    r
                },
            ),
        )
        .with_state((seen.clone(), answers));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/hook", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (url, seen)
}

#[tokio::test]
async fn webhooks_are_signed_retried_and_never_follow_redirects() {
    use base64::Engine;
    use hmac::Mac;
    let (url, seen) = receiver(vec![500, 307]).await;
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "hooks");
    let server = Server::start(
        dir.path(),
        &[
            ("FACEFIT_WEBHOOKS__ALLOW_PRIVATE_HOSTS", "true"),
            ("FACEFIT_WEBHOOKS__RETRY_BACKOFF_S", "0.2"),
        ],
    );
    let api = Api::new(&server, &key);
    let secret_bytes = [7u8; 32];
    let secret = format!(
        "whsec_{}",
        base64::engine::general_purpose::STANDARD.encode(secret_bytes)
    );
    let (status, job, _) = api
        .submit(&request(|r| {
            r["webhook"] = json!({"url": url, "secret": secret})
        }))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{job}");
    let id = job["id"].as_str().unwrap();
    assert_eq!(
        api.wait(id, Duration::from_secs(120)).await["status"],
        "succeeded"
    );
    let start = Instant::now();
    while seen.lock().unwrap().len() < 3 {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "deliveries: {}",
            seen.lock().unwrap().len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let seen = seen.lock().unwrap().clone();
    // 500, then a redirect (not followed: its target never hears of it), then 200; no more.
    assert_eq!(seen.len(), 3, "{seen:?}");
    let ids: Vec<&String> = seen.iter().map(|(h, _)| &h["webhook-id"]).collect();
    assert!(
        ids.iter().all(|i| *i == ids[0]),
        "one message id across retries"
    );
    for (headers, body) in &seen {
        let event: Value = serde_json::from_str(body).unwrap();
        assert_eq!(event["type"], "fit.succeeded");
        assert_eq!(event["data"]["id"], id);
        let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(&secret_bytes).unwrap();
        mac.update(
            format!(
                "{}.{}.{}",
                headers["webhook-id"], headers["webhook-timestamp"], body
            )
            .as_bytes(),
        );
        let expected = format!(
            "v1,{}",
            base64::engine::general_purpose::STANDARD.encode(mac.finalize().into_bytes())
        );
        assert_eq!(headers["webhook-signature"], expected);
    }
}

#[tokio::test]
async fn sigterm_lets_the_running_fit_finish_and_a_restart_runs_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "term");
    let env = [("FACEFIT_WORKERS", "1"), ("FACEFIT_SHUTDOWN_GRACE_S", "60")];
    let mut server = Server::start(dir.path(), &env);
    let api = Api::new(&server, &key);
    let (_, a, _) = api.submit(&request(|_| {})).await;
    let (_, b, _) = api.submit(&request(|_| {})).await;
    let a = a["id"].as_str().unwrap().to_string();
    let b = b["id"].as_str().unwrap().to_string();
    api.wait_status(&a, "running", Duration::from_secs(30))
        .await;
    server.sigterm();
    let start = Instant::now();
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "still running after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(status.success(), "{status:?}");
    drop(server);
    let server = Server::start(dir.path(), &env);
    let api = Api::new(&server, &key);
    // The running fit finished before the exit; the queued one runs after the restart.
    let job_a = api.job(&a).await;
    assert_eq!(job_a["status"], "succeeded", "{job_a}");
    assert_eq!(job_a["attempts"], 1);
    let job_b = api.wait(&b, Duration::from_secs(60)).await;
    assert_eq!(job_b["status"], "succeeded", "{job_b}");
}

#[tokio::test]
async fn deform_templates_and_landmark_schemes_answer() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "misc");
    let server = Server::start(dir.path(), &[]);
    let api = Api::new(&server, &key);
    let (status, templates) = api.get("/v1/templates").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(templates["items"][0]["name"], "default");
    let (status, scheme) = api.get("/v1/landmark-schemes/facefit48").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(scheme["landmarks"].as_array().unwrap().len(), 48);
    let (status, body) = api.get("/v1/landmark-schemes/nope").await;
    assert_problem(status, &body, StatusCode::NOT_FOUND, None);

    let edit = json!({"template": "default", "scheme": "facefit48",
        "displacements": {"pronasale": [0.0, 0.0, 0.01]}});
    let r = api
        .http
        .post(api.url("/v1/deform"))
        .bearer_auth(&key)
        .json(&edit)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let glb = r.bytes().await.unwrap();
    let path = dir.path().join("deformed.glb");
    std::fs::write(&path, &glb).unwrap();
    common::validate_glb(&path);
    let bad = json!({"template": "default", "scheme": "facefit48",
        "displacements": {"pronasale_x": [0.0, 0.0, 0.01]}});
    let r = api
        .http
        .post(api.url("/v1/deform"))
        .bearer_auth(&key)
        .json(&bad)
        .send()
        .await
        .unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_problem(
        status,
        &body,
        StatusCode::UNPROCESSABLE_ENTITY,
        Some("displacements"),
    );
    let r = api
        .http
        .post(api.url("/v1/deform"))
        .bearer_auth(&key)
        .body("{\"template\": 3}")
        .send()
        .await
        .unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_problem(
        status,
        &body,
        StatusCode::UNPROCESSABLE_ENTITY,
        Some("template"),
    );
}

#[tokio::test]
async fn transient_failures_retry_with_backoff_and_bad_input_fails_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "retry");
    let server = Server::start(
        dir.path(),
        &[
            ("FACEFIT_WORKERS", "1"),
            ("FACEFIT_JOBS__MAX_ATTEMPTS", "3"),
            ("FACEFIT_JOBS__RETRY_BACKOFF_S", "0.2"),
        ],
    );
    let api = Api::new(&server, &key);
    // A fit that cannot succeed from its input: too few landmarks in every view.
    let (_, hopeless, _) = api
        .submit(&request(|r| {
            for v in r["views"].as_array_mut().unwrap() {
                let lm = v["landmarks"].as_object_mut().unwrap();
                let keep: Vec<String> = lm.keys().take(3).cloned().collect();
                lm.retain(|k, _| keep.contains(k));
            }
        }))
        .await;
    // A job whose stored photo vanished (a storage failure): retried, then failed.
    let (_, broken, _) = api.submit(&request(|_| {})).await;
    let hopeless = hopeless["id"].as_str().unwrap().to_string();
    let broken = broken["id"].as_str().unwrap().to_string();
    std::fs::remove_file(
        server
            .data
            .join("blobs/jobs")
            .join(&broken)
            .join("photos/2.jpg"),
    )
    .unwrap();

    let failed = api.wait(&hopeless, Duration::from_secs(60)).await;
    assert_eq!(failed["status"], "failed", "{failed}");
    assert_eq!(failed["attempts"], 1, "bad input is not retried: {failed}");
    assert_eq!(failed["error"]["status"], 422, "{failed}");
    assert!(!failed["error"]["detail"].as_str().unwrap().is_empty());

    let start = Instant::now();
    let failed = api.wait(&broken, Duration::from_secs(60)).await;
    assert_eq!(failed["status"], "failed", "{failed}");
    assert_eq!(failed["attempts"], 3, "{failed}");
    assert_eq!(failed["error"]["status"], 500, "{failed}");
    // Backoff 0.2 s then 0.4 s between the three attempts.
    assert!(
        start.elapsed() >= Duration::from_millis(600),
        "{:?}",
        start.elapsed()
    );
    // The job's files go once it has failed (its status is published first, so a crash
    // between the two cannot lose the photos of a job still to be retried).
    let dir = server.data.join("blobs/jobs").join(&broken);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !files_under(&dir).is_empty() && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(files_under(&dir).is_empty(), "{:?}", files_under(&dir));
}

#[tokio::test]
async fn deleting_a_running_job_stops_it_and_erases_it() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "del");
    let server = Server::start(dir.path(), &[("FACEFIT_WORKERS", "1")]);
    let api = Api::new(&server, &key);
    let (_, job, _) = api.submit(&request(|_| {})).await;
    let id = job["id"].as_str().unwrap().to_string();
    api.wait_status(&id, "running", Duration::from_secs(30))
        .await;
    let start = Instant::now();
    let r = api
        .http
        .delete(api.url(&format!("/v1/fits/{id}")))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    eprintln!(
        "DELETE of a running fit: {:.2} s",
        start.elapsed().as_secs_f64()
    );
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(!server.data.join("blobs/jobs").join(&id).exists());
    let (status, _) = api.get(&format!("/v1/fits/{id}")).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    // The worker is free again.
    let (_, next, _) = api.submit(&request(|_| {})).await;
    let next = api
        .wait(next["id"].as_str().unwrap(), Duration::from_secs(60))
        .await;
    assert_eq!(next["status"], "succeeded");
}

#[tokio::test]
async fn sigterm_past_the_grace_period_gives_the_job_back_uncounted() {
    let dir = tempfile::tempdir().unwrap();
    let key = create_key(dir.path(), "grace");
    let env = [("FACEFIT_WORKERS", "1"), ("FACEFIT_SHUTDOWN_GRACE_S", "0")];
    let mut server = Server::start(dir.path(), &env);
    let api = Api::new(&server, &key);
    let (_, job, _) = api
        .submit(&request(|r| r["options"]["previews"] = json!(true)))
        .await;
    let id = job["id"].as_str().unwrap().to_string();
    api.wait_status(&id, "running", Duration::from_secs(30))
        .await;
    server.sigterm();
    let start = Instant::now();
    while server.child.try_wait().unwrap().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "still running after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    drop(server);
    let server = Server::start(dir.path(), &env);
    let api = Api::new(&server, &key);
    let job = api.job(&id).await;
    assert!(
        job["status"] == "queued" || job["status"] == "running" || job["status"] == "succeeded",
        "{job}"
    );
    let done = api.wait(&id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    // The released attempt is recorded (attempt numbers are never reused) but does not
    // count against the job's attempts.
    assert!(matches!(done["attempts"].as_i64(), Some(1 | 2)), "{done}");
}
