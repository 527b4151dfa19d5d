//! Webhooks: a signed POST to the client's URL when a job ends, per the Standard Webhooks
//! specification (`webhook-id`, `webhook-timestamp`, `webhook-signature: v1,<base64
//! HMAC-SHA256 of "id.timestamp.body">`). Deliveries are rows in the store, so they
//! survive restarts; each is retried with exponential backoff and never follows
//! redirects.

use std::net::IpAddr;
use std::time::Duration;

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use url::Host;

use crate::http::AppState;
use crate::storage::{Delivery, now_ms};

/// The `webhook-signature` value for a message.
pub fn sign(secret: &str, id: &str, timestamp: i64, payload: &str) -> Option<String> {
    let key = STANDARD.decode(secret.strip_prefix("whsec_")?).ok()?;
    let mut mac = Hmac::<Sha256>::new_from_slice(&key).ok()?;
    mac.update(format!("{id}.{timestamp}.{payload}").as_bytes());
    Some(format!(
        "v1,{}",
        STANDARD.encode(mac.finalize().into_bytes())
    ))
}

/// Loopback, private, link-local, shared and unspecified addresses, and `localhost`.
pub fn is_private_host(host: &Host<&str>) -> bool {
    match host {
        Host::Domain(d) => {
            let d = d.trim_end_matches('.').to_ascii_lowercase();
            d == "localhost" || d.ends_with(".localhost")
        }
        Host::Ipv4(ip) => is_private_ip(IpAddr::V4(*ip)),
        Host::Ipv6(ip) => is_private_ip(IpAddr::V6(*ip)),
    }
}

pub fn is_private_ip(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => {
            let [a, b, ..] = v4.octets();
            v4.is_loopback()
                || v4.is_private()
                || v4.is_link_local()
                || v4.is_unspecified()
                || v4.is_broadcast()
                || (a == 100 && (64..128).contains(&b))
        }
        IpAddr::V6(v6) => {
            let first = v6.segments()[0];
            v6.is_loopback()
                || v6.is_unspecified()
                || (first & 0xfe00) == 0xfc00
                || (first & 0xffc0) == 0xfe80
                || v6
                    .to_ipv4_mapped()
                    .is_some_and(|v4| is_private_ip(IpAddr::V4(v4)))
        }
    }
}

/// The HTTP client of webhook deliveries: no redirects, a timeout per delivery.
fn client_builder(timeout: Duration) -> reqwest::ClientBuilder {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .timeout(timeout)
        .user_agent(concat!("facefit/", env!("CARGO_PKG_VERSION")))
}

/// Delivers due webhooks until shutdown.
pub async fn deliver(app: AppState) {
    let config = &app.config.webhooks;
    let client = match client_builder(Duration::from_secs_f64(config.timeout_s)).build() {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(error = %e, "webhooks disabled: no HTTP client");
            return;
        }
    };
    let mut shutdown = app.shutdown.clone();
    loop {
        match app.store.due_deliveries(20).await {
            Ok(due) => {
                for d in due {
                    let Some(payload) = payload(&app, &d).await else {
                        continue;
                    };
                    let result = attempt(&client, &d, &payload, config).await;
                    let retry_at = (result.is_err()
                        && d.attempts + 1 < i64::from(config.max_attempts))
                    .then(|| {
                        let delay = config.retry_backoff_s * 2f64.powi(d.attempts.min(16) as i32);
                        now_ms() + (delay * 1000.0) as i64
                    });
                    match &result {
                        Ok(()) => {
                            tracing::info!(job = %d.job_id, url = %d.url, "webhook delivered")
                        }
                        Err(e) => tracing::warn!(
                            job = %d.job_id, url = %d.url, error = %e,
                            retry = retry_at.is_some(), "webhook failed"
                        ),
                    }
                    if let Err(e) = app.store.delivery_attempted(&d.id, result, retry_at).await {
                        tracing::error!(error = %e, "recording a webhook delivery");
                    }
                }
            }
            Err(e) => tracing::error!(error = %e, "reading due webhooks"),
        }
        tokio::select! {
            () = tokio::time::sleep(Duration::from_millis(500)) => {}
            _ = shutdown.changed() => return,
        }
    }
}

/// The body of a delivery: stored, or built from the job now (and stored, so retries
/// resend the same bytes). `None` when the job was erased meanwhile.
async fn payload(app: &AppState, d: &Delivery) -> Option<String> {
    if let Some(p) = &d.payload {
        return Some(p.clone());
    }
    let job = match app.store.job_by_id(&d.job_id).await {
        Ok(Some(job)) => job,
        Ok(None) => {
            let _ = app
                .store
                .delivery_attempted(&d.id, Err("the job was erased".into()), None)
                .await;
            return None;
        }
        Err(e) => {
            tracing::error!(error = %e, "reading a webhook's job");
            return None;
        }
    };
    let payload = serde_json::json!({
        "type": d.event,
        "timestamp": humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string(),
        "data": crate::http::fits::Resource::new(&job),
    })
    .to_string();
    app.store.set_payload(&d.id, &payload).await.ok()?;
    Some(payload)
}

async fn attempt(
    client: &reqwest::Client,
    d: &Delivery,
    payload: &str,
    config: &crate::config::WebhookConfig,
) -> Result<(), String> {
    let url = reqwest::Url::parse(&d.url).map_err(|e| format!("bad URL: {e}"))?;
    let mut pinned = None;
    if !config.allow_private_hosts {
        match url.host() {
            Some(Host::Domain(name)) => {
                // The name is resolved here and the connection pinned to the address
                // checked, so a name cannot be re-pointed at a private address between
                // the check and the connection.
                let port = url.port_or_known_default().unwrap_or(443);
                let addrs: Vec<std::net::SocketAddr> = tokio::net::lookup_host((name, port))
                    .await
                    .map_err(|e| format!("resolving {name}: {e}"))?
                    .collect();
                if let Some(a) = addrs.iter().find(|a| is_private_ip(a.ip())) {
                    return Err(format!("{name} resolves to the private address {}", a.ip()));
                }
                let first = *addrs
                    .first()
                    .ok_or_else(|| format!("{name} has no address"))?;
                pinned = Some((name.to_string(), first));
            }
            Some(host) if is_private_host(&host) => {
                return Err(format!("{host} is a private address"));
            }
            Some(_) => {}
            None => return Err("the URL has no host".into()),
        }
    }
    let pinned_client;
    let client = match pinned {
        Some((name, addr)) => {
            pinned_client = client_builder(Duration::from_secs_f64(config.timeout_s))
                .resolve(&name, addr)
                .build()
                .map_err(|e| e.to_string())?;
            &pinned_client
        }
        None => client,
    };
    let timestamp = now_ms() / 1000;
    let signature = sign(&d.secret, &d.id, timestamp, payload).ok_or("invalid secret")?;
    let response = client
        .post(url)
        .header("content-type", "application/json")
        .header("webhook-id", &d.id)
        .header("webhook-timestamp", timestamp.to_string())
        .header("webhook-signature", signature)
        .body(payload.to_string())
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let status = response.status();
    if status.is_success() {
        Ok(())
    } else {
        Err(format!("the receiver answered {status}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signatures_match_the_standard_webhooks_example() {
        // The example of the Standard Webhooks specification (spec/standard-webhooks.md).
        let secret = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw";
        let id = "msg_p5jXN8AQM9LWM0D4loKWxJek";
        let payload = r#"{"test": 2432232314}"#;
        assert_eq!(
            sign(secret, id, 1614265330, payload).as_deref(),
            Some("v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE=")
        );
        assert_eq!(sign("nope", id, 1, payload), None);
    }

    #[test]
    fn private_addresses_are_recognised() {
        for ip in [
            "127.0.0.1",
            "10.1.2.3",
            "192.168.0.1",
            "169.254.1.1",
            "100.64.0.1",
            "::1",
            "fd00::1",
            "fe80::1",
            "::ffff:10.0.0.1",
            "0.0.0.0",
        ] {
            assert!(is_private_ip(ip.parse().unwrap()), "{ip}");
        }
        for ip in ["93.184.216.34", "2606:2800:220:1::1", "100.128.0.1"] {
            assert!(!is_private_ip(ip.parse().unwrap()), "{ip}");
        }
        assert!(is_private_host(&Host::Domain("LOCALHOST.")));
        assert!(!is_private_host(&Host::Domain("example.com")));
    }
}
