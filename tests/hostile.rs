//! The daemon under hostile clients (issue 17): floods of idle and half-sent
//! connections, SIGTERM with event followers and half-sent requests
//! attached, and the small HTTP items (scheme case, declared body size,
//! bad UTF-8 in a path, slice names, the `Host` header, the warning on a
//! public listener without read auth).

use crate::common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::time::{Duration, Instant};

use common::daemon::Served;
use serde_json::Value;

/// Raises this process's soft open-file limit to its hard limit (the flood
/// below opens thousands of sockets) and returns it.
fn raise_own_fd_limit() -> u64 {
    use rustix::process::{Resource, Rlimit, getrlimit, setrlimit};
    let lim = getrlimit(Resource::Nofile);
    if lim.maximum.is_some() && lim.current != lim.maximum {
        setrlimit(
            Resource::Nofile,
            Rlimit {
                current: lim.maximum,
                maximum: lim.maximum,
            },
        )
        .expect("raising RLIMIT_NOFILE to the hard limit");
    }
    getrlimit(Resource::Nofile).current.unwrap_or(u64::MAX)
}

/// A config file for the simulated rig with `server` as its `[server]` table.
fn config(dir: &Path, server: &str) -> std::path::PathBuf {
    let path = dir.join("lamina.toml");
    std::fs::write(&path, format!("[server]\n{server}\n[rig]\nmock = true\n")).unwrap();
    path
}

fn addr_of(served: &Served) -> SocketAddr {
    served
        .base
        .strip_prefix("http://")
        .unwrap()
        .parse()
        .unwrap()
}

/// A TCP connection to the daemon, failing (not hanging) when the daemon
/// does not accept.
fn connect(addr: SocketAddr) -> TcpStream {
    TcpStream::connect_timeout(&addr, Duration::from_secs(5))
        .unwrap_or_else(|e| panic!("connecting to {addr}: {e}"))
}

/// Whether the daemon closed `s`: a read gives EOF or a reset within
/// `within` (and no answer).
fn closed_within(s: &mut TcpStream, within: Duration) -> Result<(), String> {
    s.set_read_timeout(Some(within)).unwrap();
    let mut buf = [0u8; 512];
    match s.read(&mut buf) {
        Ok(0) => Ok(()),
        Ok(n) => Err(format!(
            "answered: {:?}",
            String::from_utf8_lossy(&buf[..n])
        )),
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => Ok(()),
        Err(e) => Err(format!("still open: {e}")),
    }
}

/// One raw HTTP/1.1 exchange on a new connection (the request should say
/// `Connection: close`): (status, head, body), read to EOF within 10 s.
fn raw(addr: SocketAddr, request: &str) -> (u16, String, String) {
    let mut s = connect(addr);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut bytes = Vec::new();
    if let Err(e) = s.read_to_end(&mut bytes) {
        // A reset after a complete answer (unread request bytes) is fine.
        assert!(
            !bytes.is_empty() && e.kind() == std::io::ErrorKind::ConnectionReset,
            "reading the answer to {request:?}: {e}"
        );
    }
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let (head, body) = text
        .split_once("\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP answer to {request:?}: {text:?}"));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {head:?}"));
    (status, head.to_string(), body.to_string())
}

/// `GET path` with `headers` on a new connection → (status, JSON body).
fn get_with(addr: SocketAddr, path: &str, headers: &str) -> (u16, Value) {
    let (status, head, body) = raw(
        addr,
        &format!("GET {path} HTTP/1.1\r\n{headers}Connection: close\r\n\r\n"),
    );
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: application/json"),
        "GET {path}: not JSON: {head}\n{body}"
    );
    let v = serde_json::from_str(&body)
        .unwrap_or_else(|e| panic!("GET {path}: body is not JSON ({e}): {body:?}"));
    (status, v)
}

/// Waits until capture `id` has taken its first frame (it is running).
fn wait_running(served: &Served, id: &str) {
    served.follow(id, |kind, _| kind != "frame");
}

/// 2,000 idle connections and 300 half-sent requests against a daemon held
/// to 1,024 open files (the systemd default that the audit's flood
/// exhausted): `/healthz` answers at once, the capture that was running
/// ends `done`, and every one of the flood's connections is closed by the
/// daemon, the half-sent ones within the header timeout (500 ms here).
#[test]
fn a_flood_of_idle_and_half_sent_connections_stops_neither_health_nor_a_capture() {
    let own = raise_own_fd_limit();
    assert!(
        own >= 3000,
        "this test needs 3000 open files, the limit is {own}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let cfg = config(tmp.path(), "header_timeout_ms = 500");
    let served = Served::start_wrapped(
        &cache,
        &data,
        &cfg,
        &["prlimit".to_string(), "--nofile=1024".to_string()],
    );
    let addr = addr_of(&served);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    wait_running(&served, &id);

    let flood = Instant::now();
    let mut idle: Vec<TcpStream> = (0..2000).map(|_| connect(addr)).collect();
    let mut half: Vec<(TcpStream, Instant)> = (0..300)
        .map(|_| {
            let mut s = connect(addr);
            s.write_all(b"GET /api/v1/healthz HTTP/1.1\r\nHost: x")
                .unwrap();
            (s, Instant::now())
        })
        .collect();
    let opened = flood.elapsed();

    // One try, no retries: the answer must come now, flood or not.
    let client = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap();
    let asked = Instant::now();
    let health = client
        .get(format!("{}/api/v1/healthz", served.base))
        .send()
        .unwrap_or_else(|e| panic!("/healthz under the flood: {e}; {}", served.stderr()));
    let latency = asked.elapsed();
    assert_eq!(health.status().as_u16(), 200);
    let health: Value = health.json().unwrap();
    assert_eq!(health["status"], "ok", "{health}");

    let mut slowest = Duration::ZERO;
    for (i, (s, sent)) in half.iter_mut().enumerate() {
        closed_within(s, Duration::from_secs(5))
            .unwrap_or_else(|e| panic!("half-sent request {i}: {e}"));
        slowest = slowest.max(sent.elapsed());
    }
    for (i, s) in idle.iter_mut().enumerate() {
        closed_within(s, Duration::from_secs(5))
            .unwrap_or_else(|e| panic!("idle connection {i}: {e}"));
    }
    eprintln!(
        "flood: 2300 connections opened in {opened:?}; /healthz answered in {latency:?}; \
         the half-sent requests were all closed {slowest:?} after they were sent at most"
    );
    assert!(
        latency < Duration::from_secs(2),
        "/healthz took {latency:?}"
    );
    assert!(
        slowest < Duration::from_secs(5),
        "a half-sent request stayed open {slowest:?}"
    );

    let status = served.wait(&id);
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(status["progress"]["frames_done"], 54, "{status}");
    let log = served.stderr();
    assert!(
        !log.to_lowercase().contains("too many open files"),
        "the daemon ran out of descriptors:\n{log}"
    );
    assert!(
        log.contains("max_connections"),
        "no warning of the limit:\n{log}"
    );
}

/// SIGTERM with 20 event followers and 20 half-sent requests attached: the
/// followers' streams end (with a `shutdown` event, or the running job's
/// final state), the process
/// exits within 5 s (the header timeout is left at its 10 s default, so the
/// half-sent requests are not what closes by itself), and the capture that
/// was running is `interrupted` after a restart.
#[test]
fn sigterm_with_followers_and_half_sent_requests_exits_within_five_seconds() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let mut served = Served::start(&cache, &data, &[]);
    let addr = addr_of(&served);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    wait_running(&served, &id);
    // Queued behind it: its followers have nothing final coming, only the
    // shutdown.
    let queued = served.start_capture(r#"{"solve": {"skip": true}}"#);

    let mut followers: Vec<(String, BufReader<TcpStream>)> = (0..20)
        .map(|i| {
            let route = if i % 2 == 0 { "captures" } else { "jobs" };
            let id = if i < 10 { id.clone() } else { queued.clone() };
            let r = attach(addr, route, &id, Duration::from_secs(10));
            (id, r)
        })
        .collect();
    let _half: Vec<TcpStream> = (0..20)
        .map(|_| {
            let mut s = connect(addr);
            s.write_all(b"GET /api/v1/healthz HTTP/1.1\r\nHost: x")
                .unwrap();
            s
        })
        .collect();

    let pid = served.child.id();
    let asked = Instant::now();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let (tx, rx) = std::sync::mpsc::channel();
    let child = &mut served.child;
    let exit = std::thread::scope(|scope| {
        scope.spawn(move || {
            let _ = tx.send((child.wait(), Instant::now()));
        });
        match rx.recv_timeout(Duration::from_secs(10)) {
            Ok(r) => Some(r),
            Err(_) => {
                // Hung: end it so the test reports instead of waiting forever.
                let _ = std::process::Command::new("kill")
                    .args(["-KILL", &pid.to_string()])
                    .status();
                None
            }
        }
    });
    let Some((exit, at)) = exit else {
        panic!(
            "the daemon was still running 10 s after SIGTERM: {}",
            served.stderr()
        );
    };
    let took = at - asked;
    let exit = exit.unwrap();
    eprintln!("SIGTERM with 20 followers and 20 half-sent requests: exited {exit} after {took:?}");
    assert!(exit.success(), "daemon exited {exit}: {}", served.stderr());
    assert!(took < Duration::from_secs(5), "exit took {took:?}");

    // Every stream ended cleanly (its last chunk), not cut: the running
    // job's with its final state or the shutdown, whichever came first;
    // the queued job's with the shutdown.
    for (i, (job, r)) in followers.iter_mut().enumerate() {
        let mut rest = String::new();
        let _ = r.read_to_string(&mut rest);
        assert!(
            rest.ends_with("\r\n0\r\n\r\n"),
            "follower {i} of {job}: the stream was cut, not ended: {rest:?}"
        );
        let told = rest.contains("event: shutdown")
            || (*job == id && rest.contains(r#""state":"interrupted""#));
        assert!(told, "follower {i} of {job} was not told: {rest:?}");
        if *job == queued {
            assert!(rest.contains("event: shutdown"), "{rest:?}");
        }
    }
    drop(served);
    let served = Served::start(&cache, &data, &[]);
    let status = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(status["state"], "interrupted", "{status}");
}

/// Opens the event stream `/api/v1/{route}/{id}/events` on a raw
/// connection (reads time out after `timeout`) and reads its head.
fn attach(addr: SocketAddr, route: &str, id: &str, timeout: Duration) -> BufReader<TcpStream> {
    let mut s = connect(addr);
    s.set_read_timeout(Some(timeout)).unwrap();
    write!(
        s,
        "GET /api/v1/{route}/{id}/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let mut status = String::new();
    r.read_line(&mut status).unwrap();
    assert!(status.starts_with("HTTP/1.1 200"), "{status:?}");
    // The rest of the head: the stream is attached once it is read.
    loop {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        if line == "\r\n" {
            break;
        }
    }
    r
}

/// The SSE ids of a stream read to its end.
fn event_ids(mut r: BufReader<TcpStream>) -> Vec<u64> {
    let mut text = String::new();
    let _ = r.read_to_string(&mut text);
    text.lines()
        .filter_map(|l| l.strip_prefix("id: "))
        .map(|v| v.trim().parse().unwrap())
        .collect()
}

/// One figure of `GET /api/v1/metrics`.
fn metric(served: &Served, name: &str) -> f64 {
    let text = reqwest::blocking::get(format!("{}/api/v1/metrics", served.base))
        .unwrap()
        .text()
        .unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

/// 100 followers of a running capture get every event, in order, and what
/// they cost the job index does not grow with the events: each reads the
/// stored backlog once when it attaches, then follows the in-memory
/// broadcast (the audit's 500 followers made the solve 3× slower because
/// each one re-read the database on every event).
#[test]
fn event_followers_read_the_database_once_not_once_per_event() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let addr = addr_of(&served);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    wait_running(&served, &id);
    let before = metric(&served, "lamina_store_event_reads");
    let followers: Vec<_> = (0..100)
        .map(|_| {
            let r = attach(addr, "captures", &id, Duration::from_secs(60));
            std::thread::spawn(move || event_ids(r))
        })
        .collect();
    let streams: Vec<Vec<u64>> = followers.into_iter().map(|f| f.join().unwrap()).collect();
    let status = served.wait(&id);
    assert_eq!(status["state"], "done", "{status}");
    let reads = metric(&served, "lamina_store_event_reads") - before;
    // The whole log, replayed once after the end.
    let all = event_ids(attach(addr, "captures", &id, Duration::from_secs(60)));
    assert!(all.len() > 54, "{} events", all.len());
    for (i, ids) in streams.iter().enumerate() {
        assert!(!ids.is_empty(), "follower {i} got nothing");
        assert!(
            ids.windows(2).all(|w| w[0] < w[1]),
            "follower {i}: out of order {ids:?}"
        );
        // From where it joined to the end, nothing missing.
        let from = all.iter().position(|s| *s == ids[0]).unwrap();
        assert_eq!(ids[..], all[from..], "follower {i} missed events");
    }
    eprintln!(
        "100 followers of a capture of {} events: {reads} reads of stored events",
        all.len()
    );
    assert!(
        reads <= 2.0 * 100.0 + 2.0,
        "{reads} reads of stored events for 100 followers: followers re-read the database"
    );
}

/// Request bodies are JSON objects, and so is every struct inside them: the
/// audit's `[[3,4],3,5000,1.0,"x"]` started a capture with its fields taken
/// by position (getting around "unknown fields refused"). Refused with 422
/// `invalid_request` naming the place, and no job is created.
#[test]
fn json_arrays_are_refused_where_objects_are_required() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let token = served.token.clone();
    for (route, body, place) in [
        ("/api/v1/captures", r#"[[3,4],3,5000,1.0,"x"]"#, ""),
        ("/api/v1/captures", r#"{"solve": [true]}"#, "solve"),
        (
            "/api/v1/captures",
            r#"{"solve": [[5.0, 15.0], "hfi"]}"#,
            "solve",
        ),
        ("/api/v1/calibrations", r#"["align"]"#, ""),
        ("/api/v1/captures", "42", ""),
    ] {
        let (status, v) = served.post_raw(route, body, Some(&token));
        assert_eq!(status, 422, "{route} {body}: {v}");
        assert_eq!(v["error"], "invalid_request", "{route} {body}: {v}");
        let message = v["message"].as_str().unwrap();
        assert!(
            message.contains("expected a JSON object"),
            "{route} {body}: {message}"
        );
        assert!(message.starts_with(place), "{route} {body}: {message}");
    }
    let jobs = served.get_json("/api/v1/jobs");
    assert_eq!(jobs["total"], 0, "a refused body created a job: {jobs}");
    // The same fields as an object are taken.
    let id = served.start_capture(r#"{"pitches": [3, 4], "solve": {"skip": true}}"#);
    assert_eq!(served.wait(&id)["state"], "done");
}

/// A capture whose directory is deleted behind the daemon's back keeps its
/// record, but says so: its status carries `capture_deleted`, and its
/// frames and slices are 410 with that code, not a `done` with dead links.
#[test]
fn a_capture_deleted_behind_the_daemons_back_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let served = Served::start(&tmp.path().join("cache"), &data, &[]);
    let id = served.start_capture(r#"{"solve": {"depths": [5.0]}}"#);
    assert_eq!(served.wait(&id)["state"], "done");
    let (status, _) = served.get(&format!("/api/v1/captures/{id}/slices/0.png"));
    assert_eq!(status, 200);
    std::fs::remove_dir_all(data.join("captures").join(&id)).unwrap();
    let v = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(v["state"], "done", "{v}");
    assert_eq!(v["error"]["error"], "capture_deleted", "{v}");
    assert_eq!(v["links"]["slices"], serde_json::json!([]), "{v}");
    for path in [
        format!("/api/v1/captures/{id}/slices/0.png"),
        format!("/api/v1/captures/{id}/frames/3/0"),
        format!("/api/v1/captures/{id}/depth-profile"),
    ] {
        let (status, body) = served.get(&path);
        let body: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(status, 410, "{path}: {body}");
        assert_eq!(body["error"], "capture_deleted", "{path}: {body}");
    }
}

/// The small HTTP items: a lower-case `bearer` scheme is accepted, an
/// oversized `Content-Length` is refused at once, bad UTF-8 in a path and
/// non-canonical slice names are JSON errors, and on a loopback listener a
/// `Host` that names another machine is refused.
#[test]
fn the_http_layer_refuses_malformed_and_foreign_requests_in_json() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let served = Served::start(&cache, &tmp.path().join("data"), &[]);
    let addr = addr_of(&served);
    let host = format!("Host: {addr}\r\n");

    // RFC 9110: the scheme is case-insensitive.
    for scheme in ["BEARER", "bEaReR", "Bearer  "] {
        let r = served
            .http
            .post(format!("{}/api/v1/jobs/c-none/cancel", served.base))
            .header("authorization", format!("{scheme} {}", served.token))
            .send()
            .unwrap();
        let status = r.status().as_u16();
        let v: Value = r.json().unwrap();
        assert!(
            status != 401 && v["error"] != "missing_token" && v["error"] != "wrong_token",
            "{scheme:?}: {status} {v}"
        );
    }
    let r = served
        .http
        .post(format!("{}/api/v1/captures", served.base))
        .header("content-type", "application/json")
        .header("authorization", format!("bearer {}", served.token))
        .body(r#"{"solve": {"depths": [5, 15]}}"#)
        .send()
        .unwrap();
    let status = r.status().as_u16();
    let v: Value = r.json().unwrap();
    assert_eq!(status, 202, "lower-case bearer: {v}");
    let done = v["id"].as_str().unwrap().to_string();
    assert_eq!(served.wait(&done)["state"], "done");
    let (status, v) = served.post_raw(
        "/api/v1/captures",
        "{}",
        Some("not-the-token-but-long-enough"),
    );
    assert_eq!((status, v["error"].as_str()), (401, Some("wrong_token")));

    // A body declared far over max_body_bytes, never sent: answered now.
    let asked = Instant::now();
    let (status, head, body) = raw(
        addr,
        &format!(
            "POST /api/v1/captures HTTP/1.1\r\n{host}Authorization: Bearer {}\r\nContent-Type: application/json\r\nContent-Length: 10000000\r\n\r\n",
            served.token
        ),
    );
    let took = asked.elapsed();
    eprintln!("10 MB declared, none sent: {status} after {took:?}");
    assert_eq!(status, 413, "{head}\n{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["error"], "body_too_large", "{v}");
    assert!(took < Duration::from_secs(2), "{took:?}");

    // Invalid UTF-8 once percent-decoded, in every kind of route.
    for path in [
        "/api/v1/captures/%FF".to_string(),
        "/api/v1/captures/%FF/events".to_string(),
        "/api/v1/captures/%C3%28/depth-profile".to_string(),
        "/api/v1/jobs/%FF".to_string(),
        format!("/api/v1/captures/{done}/slices/%FF.tiff"),
    ] {
        let (status, v) = get_with(addr, &path, &host);
        assert_eq!(status, 400, "{path}: {v}");
        assert_eq!(v["error"], "invalid_path", "{path}: {v}");
        assert!(v["message"].is_string(), "{path}: {v}");
    }
    let (status, v) = get_with(addr, "/api/v1/jobs/%FF/cancel", &host);
    assert!(
        v["error"].is_string() && status >= 400,
        "a GET on a POST route: {status} {v}"
    );

    // A slice has one name: plain decimal digits.
    let (status, _) = served.get(&format!("/api/v1/captures/{done}/slices/0.tiff"));
    assert_eq!(status, 200);
    for name in [
        "+0.tiff",
        "00.tiff",
        "01.png",
        "-0.tiff",
        "%200.tiff",
        ".tiff",
    ] {
        let (status, v) = get_with(
            addr,
            &format!("/api/v1/captures/{done}/slices/{name}"),
            &host,
        );
        assert!(
            matches!(status, 400 | 404) && v["error"].is_string(),
            "{name}: {status} {v}"
        );
    }

    // DNS rebinding: a page from another name reaches 127.0.0.1 with its
    // own name as Host.
    let port = addr.port();
    for foreign in [
        format!("Host: evil.example:{port}\r\n"),
        "Host: evil.example\r\n".to_string(),
        format!("Host: 127.0.0.1.evil.example:{port}\r\n"),
        format!("Host: 10.0.0.7:{port}\r\n"),
        format!("Host: localhost.evil:{port}\r\n"),
    ] {
        let (status, v) = get_with(addr, "/api/v1/healthz", &foreign);
        assert_eq!(status, 421, "{foreign:?}: {v}");
        assert_eq!(v["error"], "host_not_allowed", "{v}");
    }
    let (status, v) = raw_json(
        addr,
        &format!(
            "GET http://evil.example/api/v1/captures HTTP/1.1\r\n{host}Connection: close\r\n\r\n"
        ),
    );
    assert_eq!(
        (status, v["error"].as_str()),
        (421, Some("host_not_allowed"))
    );
    for local in [
        format!("Host: 127.0.0.1:{port}\r\n"),
        format!("Host: localhost:{port}\r\n"),
        format!("Host: LocalHost:{port}\r\n"),
        format!("Host: [::1]:{port}\r\n"),
        "Host: 127.0.0.2\r\n".to_string(),
        format!("Host: lamina.localhost:{port}\r\n"),
    ] {
        let (status, v) = get_with(addr, "/api/v1/healthz", &local);
        assert_eq!(status, 200, "{local:?}: {v}");
    }
}

fn raw_json(addr: SocketAddr, request: &str) -> (u16, Value) {
    let (status, _, body) = raw(addr, request);
    (status, serde_json::from_str(&body).unwrap())
}

/// `[server] allowed_hosts` adds names to the loopback ones.
#[test]
fn allowed_hosts_are_accepted_on_a_loopback_listener() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), "allowed_hosts = [\"lamina.lab.example\"]");
    let served =
        Served::start_with_config(&tmp.path().join("cache"), &tmp.path().join("data"), &cfg);
    let addr = addr_of(&served);
    let (status, v) = get_with(addr, "/api/v1/healthz", "Host: Lamina.Lab.Example:443\r\n");
    assert_eq!(status, 200, "{v}");
    let (status, _) = get_with(addr, "/api/v1/healthz", "Host: other.lab.example\r\n");
    assert_eq!(status, 421);
}

/// Listening on a non-loopback address with unauthenticated reads is
/// allowed, but said at start; on loopback it is not.
#[test]
fn a_public_listener_without_read_auth_is_warned_about() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    for (listen, warned) in [("0.0.0.0:0", true), ("127.0.0.1:0", false)] {
        let data = tmp.path().join(listen.replace([':', '.'], "_"));
        let mut child = common::lamina(&cache)
            .args(["serve", "--mock", "--listen", listen, "--data-dir"])
            .arg(&data)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut banner = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut banner)
            .unwrap();
        assert!(banner.contains("serving on"), "{banner:?}");
        child.kill().unwrap();
        let out = child.wait_with_output().unwrap();
        let log = String::from_utf8_lossy(&out.stderr);
        assert_eq!(
            log.contains("auth_reads = false"),
            warned,
            "{listen}: {log}"
        );
    }
}

/// A daemon whose open-file limit cannot hold `max_connections` serves
/// fewer, says so at start, and still never runs out of descriptors.
#[test]
fn a_low_open_file_limit_lowers_the_connection_limit_with_a_warning() {
    raise_own_fd_limit();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), "max_connections = 1000");
    let served = Served::start_wrapped(
        &tmp.path().join("cache"),
        &tmp.path().join("data"),
        &cfg,
        &["prlimit".to_string(), "--nofile=400".to_string()],
    );
    let addr = addr_of(&served);
    // (400 - 160) / 2: a socket and a file per connection, plus the reserve.
    let _idle: Vec<TcpStream> = (0..600).map(|_| connect(addr)).collect();
    let (status, v) = get_with(addr, "/api/v1/healthz", &format!("Host: {addr}\r\n"));
    assert_eq!(status, 200, "{v}");
    let log = served.stderr();
    assert!(log.contains("serving at most 120 connections"), "{log}");
    assert!(!log.to_lowercase().contains("too many open files"), "{log}");
}

/// A request body that stops arriving ends with a JSON 400 after
/// `stall_timeout_ms`, instead of holding its connection.
#[test]
fn a_stalled_request_body_is_answered_after_the_stall_timeout() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), "stall_timeout_ms = 300");
    let served =
        Served::start_with_config(&tmp.path().join("cache"), &tmp.path().join("data"), &cfg);
    let addr = addr_of(&served);
    let asked = Instant::now();
    let (status, _, body) = raw(
        addr,
        &format!(
            "POST /api/v1/captures HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {}\r\nContent-Type: application/json\r\nContent-Length: 100\r\nConnection: close\r\n\r\n{{\"label\": ",
            served.token
        ),
    );
    let took = asked.elapsed();
    eprintln!("a body stalled after 10 of 100 bytes: {status} after {took:?}");
    assert_eq!(status, 400, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["error"], "invalid_body", "{v}");
    assert!(took < Duration::from_secs(3), "{took:?}");
}
