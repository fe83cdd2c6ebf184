//! The HTTP side of `gidseg label`: the embedded page, and a JSON / binary API that needs the
//! session's token on every call.
//!
//! - `GET /` (and `/app.js`, `/style.css`): the page, from the binary; no token needed.
//! - `GET /api/session`: classes, scans, limits (JSON).
//! - `GET /api/scans/{i}/points?window=W`: scan `i` (with `W` scans each side) in the binary form of
//!   [`crate::points`].
//! - `GET /api/scans/{i}/labels`: its painted labels as the `.label` file holds them (u32 a point).
//! - `PUT /api/scans/{i}/labels`: saves them (same form); answers `{file, labelled}`.
//!
//! The token goes in the `x-gidseg-token` header (or a `token` query parameter). Errors are
//! `{"error": message}` with a 4xx status for a bad request, 5xx where a file failed.

use crate::session::{Failure, Session};
use axum::Router;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;
use std::net::SocketAddr;
use std::sync::Arc;

const INDEX_HTML: &str = include_str!("../web/index.html");
const APP_JS: &str = include_str!("../web/app.js");
const STYLE_CSS: &str = include_str!("../web/style.css");

/// The largest label upload: 4 bytes a point for 64 M points.
const MAX_BODY: usize = 256 << 20;

struct App {
    session: Session,
    token: String,
}

impl IntoResponse for Failure {
    fn into_response(self) -> Response {
        let status = match &self {
            Failure::BadRequest(_) => StatusCode::BAD_REQUEST,
            Failure::Conflict(_) => StatusCode::CONFLICT,
            Failure::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        if status.is_server_error() {
            tracing::error!("{}", self.message());
        }
        error(status, self.message())
    }
}

fn error(status: StatusCode, message: &str) -> Response {
    (status, axum::Json(serde_json::json!({ "error": message }))).into_response()
}

/// A fresh random token (128 bits, hex).
pub fn new_token() -> String {
    let bytes: [u8; 16] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The app's routes over `session`, needing `token` on every API call.
pub fn router(session: Session, token: String) -> Router {
    let app = Arc::new(App { session, token });
    let api = Router::new()
        .route("/session", get(session_info))
        .route("/scans/{i}/points", get(points))
        .route("/scans/{i}/labels", get(labels).put(save_labels))
        .fallback(|| async { error(StatusCode::NOT_FOUND, "no such API call") })
        .layer(middleware::from_fn_with_state(app.clone(), require_token))
        .layer(DefaultBodyLimit::max(MAX_BODY));
    Router::new()
        .route("/", get(|| async { page(INDEX_HTML, "text/html; charset=utf-8") }))
        .route("/app.js", get(|| async { page(APP_JS, "text/javascript; charset=utf-8") }))
        .route("/style.css", get(|| async { page(STYLE_CSS, "text/css; charset=utf-8") }))
        .nest("/api", api)
        .fallback(|| async { error(StatusCode::NOT_FOUND, "not found") })
        .with_state(app)
}

fn page(body: &'static str, kind: &'static str) -> Response {
    let mut r = body.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    // The page loads nothing from elsewhere.
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static("default-src 'self'; img-src 'self' data:; style-src 'self'"),
    );
    r
}

#[derive(Deserialize)]
struct TokenQuery {
    token: Option<String>,
}

/// Refuses an API call without the session's token (401) or with a wrong one (403).
async fn require_token(
    State(app): State<Arc<App>>,
    Query(q): Query<TokenQuery>,
    headers: HeaderMap,
    request: Request,
    next: Next,
) -> Response {
    let given = headers.get("x-gidseg-token").and_then(|v| v.to_str().ok()).map(str::to_string).or(q.token);
    match given {
        None => error(StatusCode::UNAUTHORIZED, "this call needs the session's token (printed with the URL)"),
        Some(t) if !same(t.as_bytes(), app.token.as_bytes()) => error(StatusCode::FORBIDDEN, "wrong token"),
        Some(_) => next.run(request).await,
    }
}

/// Compares in time independent of where the inputs differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A scan index from the URL (a clear 400 for anything else).
fn scan_index(app: &App, raw: &str) -> Result<usize, Failure> {
    let i: usize = raw.parse().map_err(|_| Failure::BadRequest(format!("{raw:?} is not a scan number")))?;
    if i >= app.session.scans() {
        return Err(Failure::BadRequest(format!("no scan {i}: the session has {} scans", app.session.scans())));
    }
    Ok(i)
}

/// Runs a file-bound step off the async threads.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, Failure> + Send + 'static) -> Result<T, Failure> {
    tokio::task::spawn_blocking(f).await.map_err(|e| Failure::Internal(format!("the request failed: {e}")))?
}

async fn session_info(State(app): State<Arc<App>>) -> Response {
    axum::Json(app.session.info()).into_response()
}

#[derive(Deserialize)]
struct PointsQuery {
    window: Option<usize>,
}

fn binary(bytes: Vec<u8>) -> Response {
    ([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response()
}

async fn points(
    State(app): State<Arc<App>>,
    UrlPath(i): UrlPath<String>,
    Query(q): Query<PointsQuery>,
) -> Result<Response, Failure> {
    let i = scan_index(&app, &i)?;
    let w = q.window.unwrap_or(0);
    Ok(binary(blocking(move || app.session.points(i, w)).await?))
}

async fn labels(State(app): State<Arc<App>>, UrlPath(i): UrlPath<String>) -> Result<Response, Failure> {
    let i = scan_index(&app, &i)?;
    let raw = blocking(move || app.session.labels(i)).await?;
    Ok(binary(raw.iter().flat_map(|l| l.to_le_bytes()).collect()))
}

async fn save_labels(
    State(app): State<Arc<App>>,
    UrlPath(i): UrlPath<String>,
    body: Bytes,
) -> Result<Response, Failure> {
    let i = scan_index(&app, &i)?;
    if !body.len().is_multiple_of(4) {
        return Err(Failure::BadRequest(format!(
            "{} bytes are not whole labels (4 bytes, little-endian uint32, a point)",
            body.len()
        )));
    }
    let raw: Vec<u32> = body.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let (file, labelled) = blocking(move || app.session.save_labels(i, raw)).await?;
    Ok(axum::Json(serde_json::json!({ "file": file.display().to_string(), "labelled": labelled })).into_response())
}

/// A server running on its own threads (see [`spawn`]).
pub struct Running {
    pub addr: SocketAddr,
    pub token: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<std::io::Result<()>>>,
}

impl Running {
    /// The page's address with the token.
    pub fn url(&self) -> String {
        format!("http://{}/?token={}", self.addr, self.token)
    }

    /// Stops taking requests, lets those in flight finish (so every save sent is written), and waits.
    pub fn stop(mut self) -> std::io::Result<()> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> std::io::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take() {
            Some(t) => t.join().unwrap_or_else(|_| Err(std::io::Error::other("the server thread panicked"))),
            None => Ok(()),
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// Serves `session` on `addr` (port 0: any free port) from a thread of its own, until stopped.
pub fn spawn(session: Session, addr: SocketAddr, threads: usize) -> std::io::Result<Running> {
    // Bound here, so that a taken port fails the call; served by a runtime of the thread's own
    // (the caller may be inside another runtime).
    let listener = std::net::TcpListener::bind(addr)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let token = new_token();
    let app = router(session, token.clone());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new().name("gidseg-label".into()).spawn(move || {
        let runtime =
            tokio::runtime::Builder::new_multi_thread().worker_threads(threads.max(1)).enable_all().build()?;
        runtime.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener)?;
            axum::serve(listener, app)
                .with_graceful_shutdown(async move {
                    let _ = stopped.await;
                })
                .await
        })
    })?;
    Ok(Running { addr, token, stop: Some(stop), thread: Some(thread) })
}
