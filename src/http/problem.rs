//! RFC 9457 problem details: every error the API returns, as
//! `application/problem+json`, naming the field at fault where there is one.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct Problem {
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    #[serde(serialize_with = "status_code")]
    pub status: StatusCode,
    pub detail: String,
    /// The request field (`views[2].landmarks`), multipart part or header at fault.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    #[serde(skip)]
    pub retry_after_s: Option<u64>,
}

fn status_code<S: serde::Serializer>(s: &StatusCode, out: S) -> Result<S::Ok, S::Error> {
    out.serialize_u16(s.as_u16())
}

/// The `type` URI of a problem kind.
pub fn type_uri(kind: &str) -> String {
    format!("urn:facefit:problem:{kind}")
}

impl Problem {
    pub fn new(status: StatusCode, kind: &str, title: &str, detail: impl Into<String>) -> Problem {
        Problem {
            kind: type_uri(kind),
            title: title.to_string(),
            status,
            detail: detail.into(),
            field: None,
            retry_after_s: None,
        }
    }

    pub fn at(mut self, field: impl Into<String>) -> Problem {
        self.field = Some(field.into());
        self
    }

    pub fn retry_after(mut self, seconds: u64) -> Problem {
        self.retry_after_s = Some(seconds.max(1));
        self
    }

    /// 422: the request is well-formed but a value is wrong.
    pub fn invalid(field: impl Into<String>, detail: impl Into<String>) -> Problem {
        Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-request",
            "The request has an invalid value",
            detail,
        )
        .at(field)
    }

    pub fn not_found(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::NOT_FOUND, "not-found", "Not found", detail)
    }

    /// 500: facefit is at fault. The detail is logged, not shown.
    pub fn internal(error: &dyn std::fmt::Display) -> Problem {
        tracing::error!(%error, "internal error");
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "Internal error",
            "facefit failed to handle the request; it has been logged. Try again later.",
        )
    }

    pub fn unavailable(detail: impl Into<String>, retry_after_s: u64) -> Problem {
        Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            "Service unavailable",
            detail,
        )
        .retry_after(retry_after_s)
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self).expect("a problem serialises");
        let mut response = (self.status, body).into_response();
        let headers = response.headers_mut();
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(s) = self.retry_after_s {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        response
    }
}

impl From<crate::storage::StoreError> for Problem {
    /// A busy database (every connection taken, or locked past the busy timeout) is a
    /// 503 to retry; anything else is facefit's fault.
    fn from(e: crate::storage::StoreError) -> Problem {
        use crate::storage::StoreError;
        let busy = match &e {
            StoreError::Db(sqlx::Error::PoolTimedOut) => true,
            StoreError::Db(sqlx::Error::Database(d)) => {
                matches!(d.code().as_deref(), Some("5" | "6" | "517" | "262"))
            }
            _ => false,
        };
        if busy {
            tracing::warn!(error = %e, "database busy");
            Problem::unavailable("the database is busy; try again shortly", 1)
        } else {
            Problem::internal(&e)
        }
    }
}

/// A problem document as stored with a failed job (its `status` is the HTTP status the
/// cause would have had: 422 for bad input, 500 for facefit's own failures).
pub fn stored(kind: &str, title: &str, detail: &str) -> String {
    let status = if kind == "invalid-request" {
        StatusCode::UNPROCESSABLE_ENTITY
    } else {
        StatusCode::INTERNAL_SERVER_ERROR
    };
    serde_json::to_string(&Problem::new(status, kind, title, detail)).expect("serialises")
}
