//! `lamina capture`: the command-line client of a running daemon. It starts a
//! capture, follows its event stream (SSE) with a progress bar, and on
//! `--out` downloads the slices, the depth profile and the result summary.
//!
//! The token comes from `--token`, `LAMINA_TOKEN`, or the `token` file a
//! local daemon keeps in its data directory, in that order.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args as ClapArgs;
use serde_json::{Value, json};

/// Arguments of `lamina capture`.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// The daemon's base URL.
    #[arg(long, default_value = "http://127.0.0.1:7878")]
    pub server: String,
    /// Bearer token (default: LAMINA_TOKEN, else the local daemon's token file).
    #[arg(long)]
    pub token: Option<String>,
    /// Wait for the capture to finish, showing progress.
    #[arg(long)]
    pub wait: bool,
    /// Download the results into this directory (implies --wait).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Label shown in listings.
    #[arg(long)]
    pub label: Option<String>,
    /// Pitches, px (e.g. `3-20` or `4,8,16`; default: the daemon's).
    #[arg(long)]
    pub pitches: Option<String>,
    /// Phases per pitch (default: the daemon's).
    #[arg(long)]
    pub phases: Option<u32>,
    /// Exposure, µs (default: the daemon's).
    #[arg(long)]
    pub exposure_us: Option<u32>,
    /// Camera gain (default: the daemon's).
    #[arg(long)]
    pub gain: Option<f64>,
    /// Depths to recover, e.g. `5,15` (default: select them automatically).
    #[arg(long)]
    pub depths: Option<String>,
    /// `model` or `hfi` (default: model).
    #[arg(long)]
    pub method: Option<String>,
    /// `given` (the daemon's medium) or `fit` (fit the medium to the
    /// capture's frames first, minutes; default: the daemon's `[medium] fit`).
    #[arg(long, value_enum)]
    pub medium: Option<crate::sequencer::plan::MediumMode>,
    /// Store the raw capture only; do not solve.
    #[arg(long)]
    pub no_solve: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub(crate) fn token_from(explicit: Option<&String>) -> Option<String> {
    if let Some(t) = explicit {
        return Some(t.clone());
    }
    token_fallback()
}

fn token(args: &Args) -> Option<String> {
    token_from(args.token.as_ref())
}

fn token_fallback() -> Option<String> {
    if let Ok(t) = std::env::var("LAMINA_TOKEN")
        && !t.is_empty()
    {
        return Some(t);
    }
    std::fs::read_to_string(crate::config::default_data_dir().join("token"))
        .ok()
        .map(|t| t.trim().to_string())
        .filter(|t| !t.is_empty())
}

fn request_body(args: &Args) -> Result<Value> {
    let mut body = json!({});
    if let Some(p) = &args.pitches {
        body["pitches"] = json!(super::parse_pitches(p)?);
    }
    if let Some(v) = args.phases {
        body["phases"] = json!(v);
    }
    if let Some(v) = args.exposure_us {
        body["exposure_us"] = json!(v);
    }
    if let Some(v) = args.gain {
        body["gain"] = json!(v);
    }
    if let Some(v) = &args.label {
        body["label"] = json!(v);
    }
    let mut solve = json!({});
    if let Some(d) = &args.depths {
        let d: Vec<f64> = d
            .split(',')
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .with_context(|| format!("depth '{t}' is not a number"))
            })
            .collect::<Result<_>>()?;
        solve["depths"] = json!(d);
    }
    if let Some(m) = &args.method {
        solve["method"] = json!(m);
    }
    if let Some(m) = args.medium {
        solve["medium"] = json!(m);
    }
    if args.no_solve {
        solve["skip"] = json!(true);
    }
    if solve.as_object().is_some_and(|o| !o.is_empty()) {
        body["solve"] = solve;
    }
    Ok(body)
}

/// The message of a JSON error answer, or the status.
pub(crate) fn api_error(resp: reqwest::blocking::Response) -> anyhow::Error {
    let status = resp.status();
    let text = resp.text().unwrap_or_default();
    match serde_json::from_str::<Value>(&text) {
        Ok(v) if v["error"].is_string() => anyhow::anyhow!(
            "the daemon answered {status}: {} ({})",
            v["message"].as_str().unwrap_or(""),
            v["error"].as_str().unwrap_or("")
        ),
        _ => anyhow::anyhow!("the daemon answered {status}: {text}"),
    }
}

/// Run `lamina capture`.
pub fn run(args: Args) -> Result<()> {
    let base = args.server.trim_end_matches('/').to_string();
    let client = reqwest::blocking::Client::builder()
        .connect_timeout(Duration::from_secs(5))
        .timeout(None)
        .build()?;
    let token = token(&args);
    let body = request_body(&args)?;
    let mut req = client.post(format!("{base}/api/v1/captures")).json(&body);
    if let Some(t) = &token {
        req = req.bearer_auth(t);
    }
    let resp = send(req)?;
    if !resp.status().is_success() {
        return Err(api_error(resp));
    }
    let created: Value = resp.json()?;
    let id = created["id"]
        .as_str()
        .context("the daemon's answer has no id")?
        .to_string();
    println!("capture {id} queued");
    if !args.wait && args.out.is_none() {
        println!("status  {base}/api/v1/captures/{id}");
        return Ok(());
    }
    let final_state = follow(&client, &base, &id, token.as_deref(), args.quiet)?;
    let status: Value = get_json(
        &client,
        &format!("{base}/api/v1/captures/{id}"),
        token.as_deref(),
    )?;
    if final_state != "done" {
        let e = &status["error"];
        bail!(
            "capture {id} ended {final_state}: {} ({})",
            e["message"].as_str().unwrap_or("no reason given"),
            e["error"].as_str().unwrap_or("-")
        );
    }
    if let Some(r) = status.get("result").filter(|r| !r.is_null()) {
        println!("depths  {}", r["depths"]);
        if r["selection"]["well_determined"] == false {
            println!(
                "warning {}",
                r["selection"]["message"]
                    .as_str()
                    .unwrap_or("the selected depths are ill-determined")
            );
        }
        if let Some(z) = r["truth_zncc"].as_array() {
            for s in z {
                println!(
                    "truth   T={} vs slice T={:.2}: ZNCC {:.4}, crosstalk {:.3}",
                    s["truth_depth"],
                    s["slice_depth"].as_f64().unwrap_or(f64::NAN),
                    s["zncc"].as_f64().unwrap_or(f64::NAN),
                    s["crosstalk"].as_f64().unwrap_or(f64::NAN)
                );
            }
        }
    }
    if let Some(out) = &args.out {
        download(&client, &base, &status, token.as_deref(), out)?;
        println!("results {}", out.display());
    }
    Ok(())
}

/// Sends a request to the daemon. A connection that cannot be made says
/// so, with where and how to start a daemon, in one line.
pub(crate) fn send(req: reqwest::blocking::RequestBuilder) -> Result<reqwest::blocking::Response> {
    req.send().map_err(|e| {
        if !e.is_connect() {
            return anyhow::Error::new(e);
        }
        let at = e
            .url()
            .map(|u| u.origin().ascii_serialization())
            .unwrap_or_default();
        let mut cause: &dyn std::error::Error = &e;
        while let Some(s) = cause.source() {
            cause = s;
        }
        anyhow::anyhow!(
            "cannot reach the daemon at {at} ({cause}): is it running? Start one with \
             `lamina serve`, or `lamina serve --mock` for the simulated rig"
        )
    })
}

/// `GET url` as JSON (an error answer is the error).
pub(crate) fn get_json(
    client: &reqwest::blocking::Client,
    url: &str,
    token: Option<&str>,
) -> Result<Value> {
    let mut req = client.get(url).timeout(Duration::from_secs(30));
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    let resp = send(req)?;
    if !resp.status().is_success() {
        return Err(api_error(resp));
    }
    Ok(resp.json()?)
}

/// Follows the SSE stream to a final state, reconnecting with
/// `Last-Event-ID` if the connection drops. Returns the final state.
fn follow(
    client: &reqwest::blocking::Client,
    base: &str,
    id: &str,
    token: Option<&str>,
    quiet: bool,
) -> Result<String> {
    let bar = crate::progress::counter_bar(quiet, 0, "capture");
    let status_url = format!("{base}/api/v1/captures/{id}");
    let state = follow_sse(
        client,
        &format!("{status_url}/events"),
        token,
        |event, data| Ok(handle(&bar, event, data)),
        || {
            // The stream ended without a final state: check, then resume.
            let status = get_json(client, &status_url, token)?;
            let state = status["state"].as_str().unwrap_or("");
            Ok(is_final(state).then(|| state.to_string()))
        },
    );
    bar.finish_and_clear();
    state
}

/// A state a job never leaves by itself.
pub(crate) fn is_final(state: &str) -> bool {
    matches!(state, "done" | "failed" | "cancelled" | "interrupted")
}

/// Reads the SSE stream at `url`, handing each event to `on_event(kind,
/// data)` until it returns a state; reconnects with `Last-Event-ID` if the
/// connection drops (after the server's `retry:` delay, 1 s until it sends
/// one), and when a stream ends without one asks `ended()` whether to stop
/// (with a state) or to reconnect.
///
/// The event stream format (multi-line `data:`, the one space after a
/// colon, `retry:`, comments) is parsed by `eventsource-stream`, over the
/// blocking response read in chunks and driven by `futures-executor`: the
/// CLI needs no async runtime for it.
pub(crate) fn follow_sse(
    client: &reqwest::blocking::Client,
    url: &str,
    token: Option<&str>,
    mut on_event: impl FnMut(&str, &str) -> Result<Option<String>>,
    mut ended: impl FnMut() -> Result<Option<String>>,
) -> Result<String> {
    use eventsource_stream::Eventsource;
    let mut last_id: Option<String> = None;
    let mut retry = Duration::from_secs(1);
    let mut failures = 0;
    loop {
        let mut req = client.get(url);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some(l) = &last_id {
            req = req.header("Last-Event-ID", l);
        }
        let resp = match req.send() {
            Ok(r) if r.status().is_success() => r,
            Ok(r) => return Err(api_error(r)),
            Err(e) if failures < 5 => {
                failures += 1;
                tracing::warn!("event stream: {e}; reconnecting in {retry:?}");
                std::thread::sleep(retry);
                continue;
            }
            Err(e) => return Err(e).context("following the event stream"),
        };
        let events = futures_util::stream::iter(Chunks(resp)).eventsource();
        for event in futures_executor::block_on_stream(events) {
            // A broken connection or a malformed stream: resume after the
            // last event received.
            let Ok(event) = event else { break };
            if !event.id.is_empty() {
                last_id = Some(event.id.clone());
            }
            if let Some(r) = event.retry {
                retry = r;
            }
            if let Some(state) = on_event(&event.event, &event.data)? {
                return Ok(state);
            }
        }
        if let Some(state) = ended()? {
            return Ok(state);
        }
    }
}

/// A blocking response as the chunks it arrives in.
struct Chunks(reqwest::blocking::Response);

impl Iterator for Chunks {
    type Item = std::io::Result<Vec<u8>>;

    fn next(&mut self) -> Option<Self::Item> {
        use std::io::Read;
        let mut buf = vec![0u8; 8192];
        match self.0.read(&mut buf) {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some(Ok(buf))
            }
            Err(e) => Some(Err(e)),
        }
    }
}

/// Updates the bar; returns the state when it is final.
fn handle(bar: &indicatif::ProgressBar, event: &str, data: &str) -> Option<String> {
    let v: Value = serde_json::from_str(data).ok()?;
    match event {
        "frame" => {
            bar.set_length(v["of"].as_u64().unwrap_or(0));
            bar.set_position(v["k"].as_u64().unwrap_or(0));
            bar.set_message(format!("frame, pitch {}", v["pitch_px"]));
        }
        "retake" => bar.println(format!("re-take: {}", v["reason"].as_str().unwrap_or(""))),
        "solve" => {
            bar.set_length(v["total"].as_u64().unwrap_or(0));
            bar.set_position(v["done"].as_u64().unwrap_or(0));
            bar.set_message(format!("solve: {}", v["stage"].as_str().unwrap_or("")));
        }
        "state" => {
            let s = v["state"].as_str().unwrap_or("").to_string();
            if is_final(&s) {
                return Some(s);
            }
            bar.set_message(s);
        }
        _ => {}
    }
    None
}

fn download(
    client: &reqwest::blocking::Client,
    base: &str,
    status: &Value,
    token: Option<&str>,
    out: &Path,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut urls: Vec<String> = status["links"]["slices"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|u| u.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    if let Some(p) = status["links"]["depth_profile"].as_str() {
        urls.push(p.to_string());
    }
    for url in urls {
        let name = match url.rsplit('/').next() {
            Some("depth-profile") => "depth_profile.json".to_string(),
            Some(n) => format!("slice_{n}"),
            None => continue,
        };
        let mut req = client
            .get(format!("{base}{url}"))
            .timeout(Duration::from_secs(60));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let resp = req.send().with_context(|| format!("GET {url}"))?;
        if !resp.status().is_success() {
            return Err(api_error(resp));
        }
        let bytes = resp.bytes()?;
        let path = out.join(&name);
        lamina_capture::write_atomic(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let summary = serde_json::to_string_pretty(status)?;
    lamina_capture::write_atomic(&out.join("capture.json"), summary.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufRead, BufReader, Write};
    use std::net::TcpListener;

    /// Serves two connections of a hand-written event stream: the first
    /// with a multi-line `data:`, a value with a leading space kept, a
    /// comment, `retry:` and a connection cut after event 2; the second (the
    /// client's resume) must carry `Last-Event-ID: 2`, and ends with a final
    /// state.
    #[test]
    fn follow_sse_reads_the_format_and_resumes_after_the_last_id() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/events", listener.local_addr().unwrap());
        let server = std::thread::spawn(move || {
            let mut resumed_after = None;
            for (n, conn) in listener.incoming().take(2).enumerate() {
                let mut conn = conn.unwrap();
                let mut reader = BufReader::new(conn.try_clone().unwrap());
                let mut line = String::new();
                loop {
                    line.clear();
                    reader.read_line(&mut line).unwrap();
                    if let Some(v) = line.to_ascii_lowercase().strip_prefix("last-event-id:") {
                        resumed_after = Some(v.trim().to_string());
                    }
                    if line == "\r\n" {
                        break;
                    }
                }
                let body = if n == 0 {
                    ": a comment\nretry: 10\n\nid: 1\nevent: frame\ndata: {\"k\":\ndata: 1}\n\nid: 2\nevent: note\ndata:  two spaces\n\n"
                } else {
                    "id: 3\nevent: state\ndata: {\"state\":\"done\"}\n\n"
                };
                write!(
                    conn,
                    "HTTP/1.1 200 OK\r\ncontent-type: text/event-stream\r\nconnection: close\r\n\r\n{body}"
                )
                .unwrap();
            }
            resumed_after
        });
        let client = reqwest::blocking::Client::new();
        let mut seen = Vec::new();
        let state = follow_sse(
            &client,
            &url,
            None,
            |kind, data| {
                seen.push((kind.to_string(), data.to_string()));
                Ok((kind == "state").then(|| "done".to_string()))
            },
            || Ok(None),
        )
        .unwrap();
        assert_eq!(state, "done");
        assert_eq!(
            seen,
            vec![
                ("frame".to_string(), "{\"k\":\n1}".to_string()),
                ("note".to_string(), " two spaces".to_string()),
                ("state".to_string(), "{\"state\":\"done\"}".to_string()),
            ]
        );
        assert_eq!(server.join().unwrap().as_deref(), Some("2"));
    }
}
