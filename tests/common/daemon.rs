//! A `lamina serve --mock` child process on a free loopback port, and the
//! HTTP helpers the daemon tests use (blocking reqwest, SSE reading).

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::Duration;

use serde_json::Value;

/// A running daemon; killed when dropped.
pub struct Served {
    /// The child.
    pub child: Child,
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// Its data directory.
    pub data_dir: PathBuf,
    /// The bearer token.
    pub token: String,
    /// The HTTP client.
    pub http: reqwest::blocking::Client,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
    /// Started under a wrapper in its own process group: drop kills the group.
    group: bool,
}

impl Served {
    /// Starts `lamina serve --mock --listen 127.0.0.1:0 --data-dir DATA EXTRA…`
    /// and waits for its "serving on" line.
    pub fn start(cache: &Path, data_dir: &Path, extra: &[&str]) -> Self {
        Self::start_with_env(cache, data_dir, extra, &[])
    }

    /// [`start`](Self::start) with extra environment variables.
    pub fn start_with_env(
        cache: &Path,
        data_dir: &Path,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        Self::launch(cache, data_dir, &[&["--mock"], extra].concat(), env)
    }

    /// `lamina serve --config CONFIG` on whatever rig the file names (real
    /// devices, or the simulated rig when it says `mock = true`).
    pub fn start_with_config(cache: &Path, data_dir: &Path, config: &Path) -> Self {
        Self::launch(
            cache,
            data_dir,
            &["--config", config.to_str().expect("UTF-8 path")],
            &[],
        )
    }

    /// [`start_with_config`](Self::start_with_config) with the daemon run by
    /// `wrapper…` (e.g. `umockdev-run --device … --`), in its own process
    /// group so that dropping kills the wrapper and the daemon.
    pub fn start_wrapped(cache: &Path, data_dir: &Path, config: &Path, wrapper: &[String]) -> Self {
        Self::launch_as(
            cache,
            data_dir,
            &["--config", config.to_str().expect("UTF-8 path")],
            &[],
            wrapper,
        )
    }

    fn launch(cache: &Path, data_dir: &Path, extra: &[&str], env: &[(&str, &str)]) -> Self {
        Self::launch_as(cache, data_dir, extra, env, &[])
    }

    fn launch_as(
        cache: &Path,
        data_dir: &Path,
        extra: &[&str],
        env: &[(&str, &str)],
        wrapper: &[String],
    ) -> Self {
        // `WATCHDOG_PID=$$` asks for the daemon's own pid, as systemd sets
        // it: a shell exports its pid and execs the daemon in its place.
        let own_pid = env.iter().any(|(k, v)| *k == "WATCHDOG_PID" && *v == "$$");
        let mut cmd = super::lamina(cache);
        if own_pid {
            let program = cmd.get_program().to_owned();
            cmd = std::process::Command::new("sh");
            cmd.args(["-c", "WATCHDOG_PID=$$ exec \"$0\" \"$@\""])
                .arg(program)
                .env("LAMINA_CACHE_DIR", cache)
                .env_remove("LAMINA_LOG")
                .env_remove("RUST_LOG");
        }
        if let Some((program, args)) = wrapper.split_first() {
            use std::os::unix::process::CommandExt;
            let lamina = cmd.get_program().to_owned();
            cmd = std::process::Command::new(program);
            cmd.args(args)
                .arg(lamina)
                .env("LAMINA_CACHE_DIR", cache)
                .env_remove("LAMINA_LOG")
                .env_remove("RUST_LOG")
                .process_group(0);
        }
        let mut child = cmd
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .envs(env.iter().copied().filter(|(k, _)| *k != "WATCHDOG_PID"))
            .env_remove("LAMINA_TOKEN")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("lamina serve starts");
        let stderr = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        {
            let mut pipe = child.stderr.take().unwrap();
            let sink = stderr.clone();
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = pipe.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    sink.lock()
                        .unwrap()
                        .push_str(&String::from_utf8_lossy(&buf[..n]));
                }
            });
        }
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines
            .next()
            .and_then(Result::ok)
            .unwrap_or_else(|| panic!("no banner; stderr: {}", stderr.lock().unwrap()));
        let base = first
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| panic!("no URL in banner {first:?}"))
            .to_string();
        // Keep draining stdout so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        let token = std::fs::read_to_string(data_dir.join("token"))
            .expect("the daemon wrote its token")
            .trim()
            .to_string();
        Self {
            child,
            base,
            data_dir: data_dir.to_path_buf(),
            token,
            http: reqwest::blocking::Client::builder()
                .timeout(Duration::from_secs(600))
                .build()
                .unwrap(),
            stderr,
            group: !wrapper.is_empty(),
        }
    }

    /// What the daemon logged so far.
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// `GET path` → (status, body bytes).
    pub fn get(&self, path: &str) -> (u16, Vec<u8>) {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .expect("GET");
        (r.status().as_u16(), r.bytes().unwrap().to_vec())
    }

    /// `GET path` as JSON, insisting on 200.
    pub fn get_json(&self, path: &str) -> Value {
        let (status, body) = self.get(path);
        assert_eq!(
            status,
            200,
            "GET {path}: {}",
            String::from_utf8_lossy(&body)
        );
        serde_json::from_slice(&body).unwrap()
    }

    /// The ground truth capture `id` recorded: the layers of the window of
    /// the simulated painting its camera looked at (`truth/layer_*.tiff`).
    pub fn truth(&self, id: &str) -> Vec<(f64, lamina_solver::Plane)> {
        let dir = lamina_capture::CaptureDir::open(&self.data_dir.join("captures").join(id))
            .expect("the capture directory");
        let truth: Vec<_> = dir
            .manifest
            .truth
            .iter()
            .map(|t| {
                (
                    t.depth_t,
                    lamina_capture::read_plane(&dir.path_of(&t.file)).expect("a truth layer"),
                )
            })
            .collect();
        assert_eq!(truth.len(), 2, "the built-in painting has two layers");
        truth
    }

    /// `POST path` with a raw body and the token → (status, JSON body).
    pub fn post_raw(&self, path: &str, body: &str, token: Option<&str>) -> (u16, Value) {
        let mut req = self
            .http
            .post(format!("{}{path}", self.base))
            .header("content-type", "application/json")
            .body(body.to_string());
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let r = req.send().expect("POST");
        let status = r.status().as_u16();
        let text = r.text().unwrap();
        let v = serde_json::from_str(&text)
            .unwrap_or_else(|_| panic!("POST {path}: non-JSON answer {status}: {text}"));
        (status, v)
    }

    /// Starts a capture; returns its id.
    pub fn start_capture(&self, body: &str) -> String {
        let (status, v) = self.post_raw("/api/v1/captures", body, Some(&self.token.clone()));
        assert_eq!(status, 202, "{v}");
        v["id"].as_str().unwrap().to_string()
    }

    /// Reads the SSE stream of `id` until the job is final, calling
    /// `on_event(kind, data)` for each event (return false to stop early).
    /// Returns the events seen.
    pub fn follow(
        &self,
        id: &str,
        on_event: impl FnMut(&str, &Value) -> bool,
    ) -> Vec<(u64, String, Value)> {
        self.follow_events(&format!("/api/v1/captures/{id}/events"), on_event)
    }

    /// [`follow`](Self::follow) for a job of any kind (`/api/v1/jobs/{id}/events`).
    pub fn follow_job(
        &self,
        id: &str,
        on_event: impl FnMut(&str, &Value) -> bool,
    ) -> Vec<(u64, String, Value)> {
        self.follow_events(&format!("/api/v1/jobs/{id}/events"), on_event)
    }

    /// [`follow`](Self::follow) on any event route (`/api/v1/scans/{id}/events`).
    pub fn follow_events_of(
        &self,
        route: &str,
        on_event: impl FnMut(&str, &Value) -> bool,
    ) -> Vec<(u64, String, Value)> {
        self.follow_events(route, on_event)
    }

    fn follow_events(
        &self,
        path: &str,
        mut on_event: impl FnMut(&str, &Value) -> bool,
    ) -> Vec<(u64, String, Value)> {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .expect("SSE");
        assert_eq!(r.status().as_u16(), 200);
        let mut seen = Vec::new();
        let (mut sid, mut kind, mut data) = (0u64, String::new(), String::new());
        for line in BufReader::new(r).lines() {
            let Ok(line) = line else { break };
            if line.is_empty() {
                if !kind.is_empty() {
                    let v: Value = serde_json::from_str(&data).unwrap();
                    seen.push((sid, kind.clone(), v.clone()));
                    if !on_event(&kind, &v) {
                        return seen;
                    }
                }
                kind.clear();
                data.clear();
            } else if let Some(x) = line.strip_prefix("id:") {
                sid = x.trim().parse().unwrap();
            } else if let Some(x) = line.strip_prefix("event:") {
                kind = x.trim().to_string();
            } else if let Some(x) = line.strip_prefix("data:") {
                data.push_str(x.trim_start());
            }
        }
        seen
    }

    /// Follows `id` to its final state and returns the status JSON.
    pub fn wait(&self, id: &str) -> Value {
        self.follow(id, |_, _| true);
        let s = self.get_json(&format!("/api/v1/captures/{id}"));
        let state = s["state"].as_str().unwrap();
        assert!(
            matches!(state, "done" | "failed" | "cancelled" | "interrupted"),
            "stream ended with {id} {state}"
        );
        s
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if self.group {
            let _ = std::process::Command::new("kill")
                .args(["-KILL", "--", &format!("-{}", self.child.id())])
                .status();
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
