//! The daemon's HTTP server: its own accept loop over hyper (HTTP/1.1)
//! calling the axum router through tower, so that nobody who can open a
//! socket can stop the daemon: at most `[server] max_connections`
//! connections (over it the one idle the longest is closed to make room),
//! request headers within `header_timeout_ms`, bodies and answers that stall
//! closed after `stall_timeout_ms`, and a shutdown that drops whatever is
//! left after `shutdown_timeout_ms`. `lamina serve` and `lamina bench` both
//! serve through it.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Result;

use crate::config;

/// Connections the kernel queues for `accept` (capped by
/// `net.core.somaxconn`): a burst of connections waits there, costing no
/// descriptor, instead of being dropped and retried a second later
/// (`TcpListener::bind` queues 128).
const LISTEN_BACKLOG: u32 = 1024;

/// The listening socket (`SO_REUSEADDR`, as `TcpListener::bind` sets it).
pub fn bind(addr: std::net::SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    let socket = if addr.is_ipv4() {
        tokio::net::TcpSocket::new_v4()?
    } else {
        tokio::net::TcpSocket::new_v6()?
    };
    socket.set_reuseaddr(true)?;
    socket.bind(addr)?;
    socket.listen(LISTEN_BACKLOG)
}

/// The HTTP server's limits (`[server]`).
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    max_connections: usize,
    header_timeout: Duration,
    stall_timeout: Duration,
    shutdown_timeout: Duration,
}

/// Sockets beyond `max_connections` that may still be closing (closed to
/// make room, not yet dropped): the server never holds more than
/// `max_connections + CLOSING_SLACK`; past that, new connections wait in the
/// kernel's backlog, which costs no descriptor.
const CLOSING_SLACK: usize = 32;

/// Descriptors the daemon needs besides its connections: the job index
/// (database, WAL, shared memory, lock), devices, the runtime, the log,
/// frames being written.
const RESERVED_FDS: usize = 128;

/// Descriptors `max` connections may need: a socket each and a file each
/// may be sent at the same time, plus [`CLOSING_SLACK`] and [`RESERVED_FDS`].
/// `systemd/lamina.service` sets `LimitNOFILE=` from the same sum.
fn fds_needed(max: usize) -> usize {
    2 * max + CLOSING_SLACK + RESERVED_FDS
}

impl Limits {
    /// From `[server]`, with `max_connections` lowered (and a warning) to
    /// what the process's open-file limit can hold, so that a flood of
    /// connections can never make the daemon run out of descriptors.
    pub fn new(s: &config::ServerConfig) -> Result<Self> {
        let mut max_connections = s.max_connections;
        let limit = rustix::process::getrlimit(rustix::process::Resource::Nofile).current;
        if let Some(limit) = limit.and_then(|l| usize::try_from(l).ok())
            && fds_needed(max_connections) > limit
        {
            let fit = limit.saturating_sub(fds_needed(0)) / 2;
            if fit < 8 {
                anyhow::bail!(
                    "the open-file limit is {limit}, too low for the HTTP server (it needs {} for 8 connections); raise it (LimitNOFILE= in the unit, `ulimit -n`)",
                    fds_needed(8)
                );
            }
            tracing::warn!(
                "[server] max_connections = {max_connections} needs {} file descriptors but the limit is {limit}: serving at most {fit} connections (raise LimitNOFILE= or `ulimit -n`)",
                fds_needed(max_connections)
            );
            max_connections = fit;
        }
        Ok(Self {
            max_connections,
            header_timeout: Duration::from_millis(s.header_timeout_ms),
            stall_timeout: Duration::from_millis(s.stall_timeout_ms),
            shutdown_timeout: Duration::from_millis(s.shutdown_timeout_ms),
        })
    }
}

/// Serves `app` on `listener` until `shutdown` resolves, then stops
/// accepting, closes the connections with no request under way, lets the
/// others finish (event streams end by themselves on shutdown) for at most
/// `shutdown_timeout`, and drops whatever is left.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    app: axum::Router,
    limits: Limits,
    shutdown: impl std::future::Future<Output = ()>,
) {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let conns = Arc::new(Connections::new(limits.max_connections));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut tasks = tokio::task::JoinSet::new();
    let sockets = Arc::new(tokio::sync::Semaphore::new(
        limits.max_connections + CLOSING_SLACK,
    ));
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        .keep_alive(true);
    tokio::pin!(shutdown);
    loop {
        while tasks.try_join_next().is_some() {}
        let permit = tokio::select! {
            biased;
            () = &mut shutdown => break,
            p = sockets.clone().acquire_owned() => p.expect("the socket semaphore is never closed"),
        };
        let accepted = tokio::select! {
            biased;
            () = &mut shutdown => break,
            r = listener.accept() => r,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            // The peer gave up before we took it: nothing to do.
            Err(e) if is_connection_error(&e) => continue,
            Err(e) => {
                // Out of descriptors or memory: wait instead of spinning on
                // the same error; what is open closes meanwhile.
                conns.warn_accept(&e);
                tokio::select! {
                    biased;
                    () = &mut shutdown => break,
                    () = tokio::time::sleep(Duration::from_millis(100)) => continue,
                }
            }
        };
        let Some(conn) = conns.admit() else {
            refuse(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let io = TokioIo::new(StallIo::new(stream, limits.stall_timeout));
        let service = Tracked {
            router: app.clone(),
            conn: conn.clone(),
            stall_timeout: limits.stall_timeout,
        };
        let watched = graceful.watch(http.serve_connection(io, service));
        let leave = Leave(conns.clone(), conn.id);
        tasks.spawn(async move {
            let _permit = permit;
            let _leave = leave;
            tokio::select! {
                r = watched => {
                    if let Err(e) = r {
                        tracing::debug!("HTTP connection: {e}");
                    }
                }
                () = conn.close.notified() => {}
            }
        });
    }
    drop(listener);
    conns.close_idle();
    let busy = conns.open();
    if busy > 0 {
        tracing::info!(
            "{busy} HTTP request(s) under way get {:?} to finish",
            limits.shutdown_timeout
        );
    }
    if tokio::time::timeout(limits.shutdown_timeout, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!(
            "{} HTTP connection(s) still busy after {:?}; dropping them",
            conns.open(),
            limits.shutdown_timeout
        );
    }
    tasks.shutdown().await;
}

/// An `accept` error that concerns only the connection being accepted.
fn is_connection_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionRefused | ConnectionAborted | ConnectionReset | Interrupted | WouldBlock
    )
}

/// Answers a connection the server has no room for with a minimal 503 (if
/// the socket takes it at once) and closes it.
fn refuse(stream: tokio::net::TcpStream) {
    let body = serde_json::to_vec(&crate::api::error::ErrorBody {
        error: "too_many_connections".into(),
        message: "every connection the daemon allows ([server] max_connections) has a request under way; retry shortly".into(),
    })
    .unwrap_or_default();
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n",
        body.len()
    );
    let _ = stream.try_write(&[head.as_bytes(), &body].concat());
}

/// One open connection.
#[derive(Debug)]
struct Conn {
    id: u64,
    /// Requests under way: from its headers to the end of its answer.
    busy: std::sync::atomic::AtomicUsize,
    /// When it last had no request under way, ms after `epoch`.
    idle_since_ms: std::sync::atomic::AtomicU64,
    epoch: std::time::Instant,
    /// Closes it at once (to make room, or at shutdown).
    close: tokio::sync::Notify,
}

impl Conn {
    fn now_ms(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX)
    }
}

/// The open connections, and the connection limit.
#[derive(Debug)]
struct Connections {
    max: usize,
    epoch: std::time::Instant,
    next_id: std::sync::atomic::AtomicU64,
    open: std::sync::Mutex<std::collections::HashMap<u64, Arc<Conn>>>,
    /// Closed to make room, and refused, since the last warning.
    shed: std::sync::Mutex<Shed>,
}

#[derive(Debug, Default)]
struct Shed {
    closed: u64,
    refused: u64,
    /// When the limit was last logged.
    warned: Option<std::time::Instant>,
    /// When an accept error was last logged.
    accept_warned: Option<std::time::Instant>,
}

/// How often the connection limit and accept errors are logged, at most.
const WARN_EVERY: Duration = Duration::from_secs(10);

impl Connections {
    fn new(max: usize) -> Self {
        Self {
            max,
            epoch: std::time::Instant::now(),
            next_id: Default::default(),
            open: Default::default(),
            shed: Default::default(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, std::collections::HashMap<u64, Arc<Conn>>> {
        self.open.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How many are open.
    fn open(&self) -> usize {
        self.lock().len()
    }

    /// Registers a new connection. At the limit, the connection idle the
    /// longest (no request under way) is closed to make room; `None` when
    /// every one has a request under way.
    fn admit(&self) -> Option<Arc<Conn>> {
        let mut open = self.lock();
        let mut shed = false;
        if open.len() >= self.max {
            let victim = open
                .values()
                .filter(|c| c.busy.load(Ordering::SeqCst) == 0)
                .min_by_key(|c| c.idle_since_ms.load(Ordering::SeqCst))
                .map(|c| c.id);
            match victim.and_then(|id| open.remove(&id)) {
                Some(v) => {
                    v.close.notify_one();
                    shed = true;
                }
                None => {
                    drop(open);
                    self.note(false);
                    return None;
                }
            }
        }
        let conn = Arc::new(Conn {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            busy: Default::default(),
            idle_since_ms: Default::default(),
            epoch: self.epoch,
            close: tokio::sync::Notify::new(),
        });
        conn.idle_since_ms.store(conn.now_ms(), Ordering::SeqCst);
        open.insert(conn.id, conn.clone());
        drop(open);
        if shed {
            self.note(true);
        }
        Some(conn)
    }

    /// Counts a connection closed to make room (`closed`) or refused, and
    /// logs the counts at most every [`WARN_EVERY`].
    fn note(&self, closed: bool) {
        let mut s = self.shed.lock().unwrap_or_else(|e| e.into_inner());
        if closed {
            s.closed += 1;
        } else {
            s.refused += 1;
        }
        if s.warned.is_none_or(|t| t.elapsed() >= WARN_EVERY) {
            tracing::warn!(
                "HTTP connection limit ([server] max_connections = {}) reached: closed {} idle connection(s) to make room, refused {} (every connection busy)",
                self.max,
                s.closed,
                s.refused
            );
            s.closed = 0;
            s.refused = 0;
            s.warned = Some(std::time::Instant::now());
        }
    }

    /// Logs an accept error, at most every [`WARN_EVERY`].
    fn warn_accept(&self, e: &std::io::Error) {
        let mut s = self.shed.lock().unwrap_or_else(|e| e.into_inner());
        if s.accept_warned.is_none_or(|t| t.elapsed() >= WARN_EVERY) {
            tracing::warn!("accepting an HTTP connection: {e}; retrying in 100 ms");
            s.accept_warned = Some(std::time::Instant::now());
        }
    }

    /// Closes every connection with no request under way (at shutdown).
    fn close_idle(&self) {
        let mut open = self.lock();
        open.retain(|_, c| {
            let busy = c.busy.load(Ordering::SeqCst) > 0;
            if !busy {
                c.close.notify_one();
            }
            busy
        });
    }
}

/// Takes its connection out of [`Connections`] when the connection's task
/// ends (or is aborted).
struct Leave(Arc<Connections>, u64);

impl Drop for Leave {
    fn drop(&mut self) {
        self.0.lock().remove(&self.1);
    }
}

/// A request under way on a connection, from its headers until its answer
/// has been sent (or dropped).
#[derive(Debug)]
struct Busy(Arc<Conn>);

impl Busy {
    fn enter(conn: Arc<Conn>) -> Self {
        conn.busy.fetch_add(1, Ordering::SeqCst);
        Self(conn)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        if self.0.busy.fetch_sub(1, Ordering::SeqCst) == 1 {
            self.0
                .idle_since_ms
                .store(self.0.now_ms(), Ordering::SeqCst);
        }
    }
}

/// The router as one connection's hyper service: marks the connection busy
/// for each request and bounds how long its body may stall.
#[derive(Clone, Debug)]
struct Tracked {
    router: axum::Router,
    conn: Arc<Conn>,
    stall_timeout: Duration,
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

impl hyper::service::Service<hyper::Request<hyper::body::Incoming>> for Tracked {
    type Response = hyper::Response<Answer>;
    type Error = std::convert::Infallible;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>,
    >;

    fn call(&self, req: hyper::Request<hyper::body::Incoming>) -> Self::Future {
        let busy = Busy::enter(self.conn.clone());
        let timeout = self.stall_timeout;
        let req = req.map(|body| axum::body::Body::new(StallBody::new(body, timeout)));
        let router = self.router.clone();
        Box::pin(async move {
            let answer = tower::ServiceExt::oneshot(router, req).await?;
            Ok(answer.map(|body| Answer { body, _busy: busy }))
        })
    }
}

/// An answer's body, holding its connection [`Busy`] until it is sent.
#[derive(Debug)]
struct Answer {
    body: axum::body::Body,
    _busy: Busy,
}

impl http_body::Body for Answer {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        std::pin::Pin::new(&mut self.get_mut().body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// A request body that fails once no byte of it has come for its timeout
/// (the handler's extractor answers `invalid_body`).
struct StallBody {
    body: hyper::body::Incoming,
    timeout: Duration,
    sleep: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl StallBody {
    fn new(body: hyper::body::Incoming, timeout: Duration) -> Self {
        Self {
            body,
            timeout,
            sleep: None,
        }
    }
}

impl http_body::Body for StallBody {
    type Data = axum::body::Bytes;
    type Error = BoxError;

    fn poll_frame(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        use std::task::Poll;
        let this = self.get_mut();
        match std::pin::Pin::new(&mut this.body).poll_frame(cx) {
            Poll::Ready(frame) => {
                this.sleep = None;
                Poll::Ready(frame.map(|r| r.map_err(Into::into)))
            }
            Poll::Pending => {
                let timeout = this.timeout;
                let sleep = this
                    .sleep
                    .get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
                match sleep.as_mut().poll(cx) {
                    Poll::Ready(()) => Poll::Ready(Some(Err(format!(
                        "no byte of the request body came for {timeout:?} ([server] stall_timeout_ms)"
                    )
                    .into()))),
                    Poll::Pending => Poll::Pending,
                }
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// A connection's socket whose writes fail once the client has taken no
/// byte for `timeout` (it stopped reading an answer or an event stream).
struct StallIo {
    io: tokio::net::TcpStream,
    timeout: Duration,
    write_stall: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl StallIo {
    fn new(io: tokio::net::TcpStream, timeout: Duration) -> Self {
        Self {
            io,
            timeout,
            write_stall: None,
        }
    }

    /// `r`, a write's outcome, or a timeout once writes have been pending
    /// for `timeout` in a row.
    fn bound<T>(
        &mut self,
        cx: &mut std::task::Context<'_>,
        r: std::task::Poll<std::io::Result<T>>,
    ) -> std::task::Poll<std::io::Result<T>> {
        use std::task::Poll;
        if r.is_ready() {
            self.write_stall = None;
            return r;
        }
        let timeout = self.timeout;
        let sleep = self
            .write_stall
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
        match sleep.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!(
                    "the client took no byte of the answer for {timeout:?} ([server] stall_timeout_ms)"
                ),
            ))),
            Poll::Pending => Poll::Pending,
        }
    }
}

impl tokio::io::AsyncRead for StallIo {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().io).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for StallIo {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        let r = std::pin::Pin::new(&mut this.io).poll_write(cx, buf);
        this.bound(cx, r)
    }

    fn poll_write_vectored(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        let r = std::pin::Pin::new(&mut this.io).poll_write_vectored(cx, bufs);
        this.bound(cx, r)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let r = std::pin::Pin::new(&mut this.io).poll_flush(cx);
        this.bound(cx, r)
    }

    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let r = std::pin::Pin::new(&mut this.io).poll_shutdown(cx);
        this.bound(cx, r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An answer the client stops reading: once the socket's buffers are
    /// full, the write fails after the stall timeout instead of waiting
    /// forever (hyper then drops the connection).
    #[tokio::test]
    async fn a_write_the_client_does_not_take_fails_after_the_stall_timeout() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = tokio::net::TcpStream::connect(listener.local_addr().unwrap())
            .await
            .unwrap();
        let (server, _) = listener.accept().await.unwrap();
        let mut io = StallIo::new(server, Duration::from_millis(200));
        let chunk = vec![0u8; 256 * 1024];
        let started = std::time::Instant::now();
        let mut written = 0usize;
        let error = loop {
            let r = std::future::poll_fn(|cx| {
                tokio::io::AsyncWrite::poll_write(std::pin::Pin::new(&mut io), cx, &chunk)
            })
            .await;
            match r {
                Ok(n) => written += n,
                Err(e) => break e,
            }
        };
        assert_eq!(error.kind(), std::io::ErrorKind::TimedOut, "{error}");
        assert!(written > 0);
        assert!(started.elapsed() < Duration::from_secs(10));
        drop(client);
    }

    #[test]
    fn the_descriptor_budget_matches_the_unit_file() {
        let unit = include_str!("../systemd/lamina.service");
        let limit: usize = unit
            .lines()
            .find_map(|l| l.strip_prefix("LimitNOFILE="))
            .expect("the unit sets LimitNOFILE=")
            .trim()
            .parse()
            .unwrap();
        let default = config::ServerConfig::default().max_connections;
        assert!(
            limit >= 4 * fds_needed(default),
            "LimitNOFILE={limit} leaves too little room over {} for the default {default} connections",
            fds_needed(default)
        );
        assert!(unit.contains(&format!(
            "2 x {default} + {CLOSING_SLACK} + {RESERVED_FDS} = {}",
            fds_needed(default)
        )));
    }
}
