//! API keys: `Authorization: Bearer ff_<id>_<secret>`. The database keeps the SHA-256 of
//! the secret only; the key id finds the row and the hashes are compared in constant
//! time. Verified keys are cached in memory (keys are never changed in place, so the
//! cache cannot go stale; new keys are found on a miss).

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use axum::extract::FromRequestParts;
use axum::http::StatusCode;
use axum::http::request::Parts;

use super::AppState;
use super::problem::Problem;
use crate::storage::{Store, sha256};

/// The tenant a request is authenticated as.
#[derive(Debug, Clone)]
pub struct Tenant(pub Arc<str>);

/// A key id's tenant and the SHA-256 of its secret.
type KeyEntry = (Arc<str>, [u8; 32]);

#[derive(Default)]
pub struct KeyCache {
    keys: RwLock<HashMap<String, KeyEntry>>,
}

impl KeyCache {
    /// The tenant of `key`, or `None` when the key is unknown or its secret is wrong.
    pub async fn tenant(&self, store: &Store, key: &str) -> Result<Option<Arc<str>>, Problem> {
        let Some((id, secret)) = key
            .strip_prefix("ff_")
            .and_then(|rest| rest.split_once('_'))
        else {
            return Ok(None);
        };
        let digest = sha256(secret.as_bytes());
        let cached = self
            .keys
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .cloned();
        let entry = match cached {
            Some(entry) => entry,
            None => {
                let Some((tenant, stored)) = store.key(id).await? else {
                    return Ok(None);
                };
                let Ok(stored) = <[u8; 32]>::try_from(stored.as_slice()) else {
                    return Ok(None);
                };
                let entry = (Arc::<str>::from(tenant), stored);
                self.keys
                    .write()
                    .unwrap_or_else(|e| e.into_inner())
                    .insert(id.to_string(), entry.clone());
                entry
            }
        };
        Ok(constant_time_eq(&entry.1, &digest).then_some(entry.0))
    }
}

/// Equality of two digests in time independent of where they differ.
fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    std::hint::black_box(a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y))) == 0
}

fn unauthorized(detail: &str) -> Problem {
    Problem::new(
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        "Authentication required",
        detail,
    )
    .at("Authorization")
}

impl FromRequestParts<AppState> for Tenant {
    type Rejection = axum::response::Response;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Tenant, Self::Rejection> {
        use axum::response::IntoResponse;
        let reject = |p: Problem| {
            let mut r = p.into_response();
            r.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
            r
        };
        let Some(value) = parts.headers.get(axum::http::header::AUTHORIZATION) else {
            return Err(reject(unauthorized(
                "send an API key as `Authorization: Bearer <key>`; \
                 `facefit keys create --data DIR --tenant NAME` makes one",
            )));
        };
        let key = value
            .to_str()
            .ok()
            .and_then(|v| v.split_once(' '))
            // The scheme name is case-insensitive (RFC 9110 §11.1).
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, key)| key.trim())
            .ok_or_else(|| {
                reject(unauthorized(
                    "the Authorization header is not `Bearer <key>`",
                ))
            })?;
        match state.keys.tenant(&state.store, key).await {
            Ok(Some(tenant)) => Ok(Tenant(tenant)),
            Ok(None) => Err(reject(unauthorized("the API key is not valid"))),
            Err(p) => Err(p.into_response()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digests_compare_equal_only_when_equal() {
        let a = sha256(b"one");
        let mut b = a;
        assert!(constant_time_eq(&a, &b));
        b[31] ^= 1;
        assert!(!constant_time_eq(&a, &b));
        assert!(!constant_time_eq(&a, &sha256(b"two")));
    }
}
