//! Live events: every scan change and rig change goes to one broadcast channel; SSE endpoints
//! filter it. Streams end on shutdown (so a graceful shutdown is not held open by clients) and a
//! scan's stream ends after its terminal state.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use futures_util::stream::{self, Stream};
use serde::Serialize;
use tokio::sync::broadcast::error::RecvError;

use super::model::Scan;
use super::{Ctx, RigStatus};

/// One live event.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", content = "data", rename_all = "snake_case")]
pub enum Event {
    /// A scan changed (state or progress): the whole record.
    Scan(Box<Scan>),
    /// The rig changed.
    Rig(Box<RigStatus>),
}

/// Which events a stream forwards.
#[derive(Debug, Clone)]
pub enum Filter {
    /// Everything.
    All,
    /// One scan's events; ends after its terminal state.
    Scan(String),
    /// Rig events.
    Rig,
}

fn to_sse(event: &Event) -> SseEvent {
    let (name, data) = match event {
        Event::Scan(s) => ("scan", serde_json::to_string(s)),
        Event::Rig(r) => ("rig", serde_json::to_string(r)),
    };
    SseEvent::default()
        .event(name)
        .data(data.unwrap_or_else(|_| "{}".into()))
}

/// An SSE response: first the current state (`initial`), then live events passing `filter`.
pub fn sse(
    ctx: &Arc<Ctx>,
    initial: Vec<Event>,
    filter: Filter,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    struct St {
        rx: tokio::sync::broadcast::Receiver<Event>,
        shutdown: tokio::sync::watch::Receiver<bool>,
        pending: std::collections::VecDeque<Event>,
        filter: Filter,
        done: bool,
    }
    let st = St {
        rx: ctx.events.subscribe(),
        shutdown: ctx.shutdown.clone(),
        pending: initial.into(),
        filter,
        done: false,
    };
    let stream = stream::unfold(st, |mut st| async move {
        loop {
            if st.done {
                return None;
            }
            if let Some(event) = st.pending.pop_front() {
                if let (Filter::Scan(_), Event::Scan(s)) = (&st.filter, &event) {
                    st.done = s.state.is_terminal();
                }
                return Some((Ok(to_sse(&event)), st));
            }
            if *st.shutdown.borrow() {
                return None;
            }
            let received = tokio::select! {
                r = st.rx.recv() => r,
                _ = st.shutdown.changed() => return None,
            };
            match received {
                Ok(event) => {
                    let pass = match (&st.filter, &event) {
                        (Filter::All, _) => true,
                        (Filter::Scan(id), Event::Scan(s)) => &s.id == id,
                        (Filter::Rig, Event::Rig(_)) => true,
                        _ => false,
                    };
                    if pass {
                        st.pending.push_back(event);
                    }
                }
                // A slow client skips what it missed; the next event carries the whole state.
                Err(RecvError::Lagged(n)) => {
                    return Some((Ok(SseEvent::default().comment(format!("lagged {n}"))), st))
                }
                Err(RecvError::Closed) => return None,
            }
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}
