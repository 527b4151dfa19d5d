//! The fit job's state machine: every status change of a job is one of these transitions
//! (the diagram is in ARCHITECTURE.md). The store applies them with a `WHERE status = …`
//! guard, so a transition that lost a race changes nothing.
//!
//! ```text
//!            submit
//!              │
//!              ▼        claim (attempt n+1)
//!   ┌────▶ queued ───────────────────────▶ running ──── succeed ─────▶ succeeded
//!   │        │                              │ │ │      (canceled instead if a cancel
//!   │        │                              │ │ │       request arrived meanwhile)
//!   │        │  ▲                           │ │ │
//!   │ cancel │  └── retry (transient error, │ │ └── fail (bad input, or
//!   │        │      lease expired, released)│ │        attempts exhausted) ─▶ failed
//!   │        ▼                              │ │
//!   │     canceled ◀──── cancel observed ───┘ │
//!   │                    (between stages, or  │
//!   │                     at lease expiry)    │
//!   └─────────────────────────────────────────┘
//! ```
//! `DELETE` is not a transition: it cancels, then erases the job and its row.

use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl Status {
    pub const ALL: [Status; 5] = [
        Status::Queued,
        Status::Running,
        Status::Succeeded,
        Status::Failed,
        Status::Canceled,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Succeeded => "succeeded",
            Status::Failed => "failed",
            Status::Canceled => "canceled",
        }
    }

    /// Succeeded, failed or canceled: nothing changes any more.
    pub fn is_final(self) -> bool {
        matches!(self, Status::Succeeded | Status::Failed | Status::Canceled)
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Status {
    type Err = String;
    fn from_str(s: &str) -> Result<Status, String> {
        Status::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| format!("unknown status {s:?}"))
    }
}

/// What happened to a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A worker took the job (a new attempt starts).
    Claim,
    /// The attempt finished and its result was published.
    Succeed,
    /// The client's input cannot be fitted: no retry.
    BadInput,
    /// The attempt failed for a reason that may pass (an internal error, a crash).
    TransientFailure,
    /// The attempt's worker stopped renewing its lease (crashed, killed, hung).
    LeaseExpired,
    /// The worker gave the job back (graceful shutdown).
    Released,
    /// The client asked to cancel.
    CancelRequested,
    /// The worker saw the cancel request between stages and stopped.
    CancelObserved,
}

/// Facts about the job that decide where an event leads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Facts {
    /// The client asked to cancel (a running job finishes its stage first).
    pub cancel_requested: bool,
    /// The attempts so far (not counting those given back at shutdown) reached the
    /// configured maximum.
    pub attempts_exhausted: bool,
}

/// The status after `event`, or `None` when the event does not apply in `from` (a late
/// heartbeat, a second cancel, a result from a worker that lost its lease…).
pub fn next(from: Status, event: Event, facts: Facts) -> Option<Status> {
    use Event as E;
    use Status as S;
    match (from, event) {
        (S::Queued, E::Claim) => Some(S::Running),
        (S::Queued, E::CancelRequested) => Some(S::Canceled),
        // A cancel that arrived after the last stage boundary still wins: the files are
        // discarded rather than published.
        (S::Running, E::Succeed) => Some(if facts.cancel_requested {
            S::Canceled
        } else {
            S::Succeeded
        }),
        (S::Running, E::BadInput) => Some(S::Failed),
        (S::Running, E::CancelObserved) => Some(S::Canceled),
        // Cancelling a running job only raises the flag; the worker stops at the next
        // stage boundary (or the job is cancelled when its lease runs out).
        (S::Running, E::CancelRequested) => Some(S::Running),
        (S::Running, E::TransientFailure | E::LeaseExpired | E::Released) => {
            Some(if facts.cancel_requested {
                S::Canceled
            } else if facts.attempts_exhausted && event != E::Released {
                S::Failed
            } else {
                S::Queued
            })
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EVENTS: [Event; 8] = [
        Event::Claim,
        Event::Succeed,
        Event::BadInput,
        Event::TransientFailure,
        Event::LeaseExpired,
        Event::Released,
        Event::CancelRequested,
        Event::CancelObserved,
    ];

    fn all_facts() -> impl Iterator<Item = Facts> {
        [false, true].into_iter().flat_map(|c| {
            [false, true].into_iter().map(move |a| Facts {
                cancel_requested: c,
                attempts_exhausted: a,
            })
        })
    }

    #[test]
    fn final_states_never_change() {
        for s in Status::ALL.into_iter().filter(|s| s.is_final()) {
            for e in EVENTS {
                for f in all_facts() {
                    assert_eq!(next(s, e, f), None, "{s} + {e:?}");
                }
            }
        }
    }

    #[test]
    fn only_a_running_job_succeeds_and_a_cancel_request_is_never_lost() {
        for s in Status::ALL {
            for e in EVENTS {
                for f in all_facts() {
                    let to = next(s, e, f);
                    if to == Some(Status::Succeeded) {
                        assert_eq!((s, e), (Status::Running, Event::Succeed));
                    }
                    // Once cancel is requested, only cancellation (or a failure of the
                    // input) can end the job.
                    if f.cancel_requested && s == Status::Running {
                        assert!(
                            matches!(to, None | Some(Status::Running | Status::Canceled))
                                || e == Event::BadInput,
                            "{s} + {e:?} with {f:?} → {to:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn crashes_retry_until_the_attempts_run_out_but_shutdown_never_fails_a_job() {
        let fresh = Facts {
            cancel_requested: false,
            attempts_exhausted: false,
        };
        let spent = Facts {
            attempts_exhausted: true,
            ..fresh
        };
        assert_eq!(
            next(Status::Running, Event::LeaseExpired, fresh),
            Some(Status::Queued)
        );
        assert_eq!(
            next(Status::Running, Event::LeaseExpired, spent),
            Some(Status::Failed)
        );
        assert_eq!(
            next(Status::Running, Event::Released, spent),
            Some(Status::Queued)
        );
        assert_eq!(
            next(Status::Queued, Event::CancelRequested, fresh),
            Some(Status::Canceled)
        );
        for s in Status::ALL {
            assert_eq!(s.name().parse::<Status>(), Ok(s));
        }
    }
}
