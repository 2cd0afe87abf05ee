//! The operator's console (issue 21) over HTTP: its embedded page, the
//! sign-in that trades the token for a session cookie (and what the cookie
//! may do), the idle rig's camera preview and test patterns, the thickness
//! map, and the deep-zoom tiles of a scan's mosaic checked against the
//! OME-TIFF itself; then the console in a real Chromium through WebDriver
//! (`tests/python/console_test.py`).

use std::path::Path;

use crate::common;
use crate::common::daemon::Served;

fn served(tmp: &Path, extra: &[&str]) -> Served {
    Served::start(&tmp.join("cache"), &tmp.join("data"), extra)
}

/// `method path` with optional cookie, `Origin` and JSON body → (status,
/// headers, body).
fn call(
    served: &Served,
    method: reqwest::Method,
    path: &str,
    cookie: Option<&str>,
    origin: Option<&str>,
    body: Option<&str>,
) -> (u16, reqwest::header::HeaderMap, Vec<u8>) {
    let mut req = served
        .http
        .request(method, format!("{}{path}", served.base));
    if let Some(c) = cookie {
        req = req.header("cookie", c);
    }
    if let Some(o) = origin {
        req = req.header("origin", o);
    }
    if let Some(b) = body {
        req = req
            .header("content-type", "application/json")
            .body(b.to_string());
    }
    let r = req.send().expect("request");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    (status, headers, r.bytes().unwrap().to_vec())
}

fn json(body: &[u8]) -> serde_json::Value {
    serde_json::from_slice(body)
        .unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(body)))
}

fn gray_png(bytes: &[u8]) -> image::GrayImage {
    image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .expect("a PNG")
        .into_luma8()
}

#[test]
fn the_console_page_is_embedded_and_the_token_buys_a_strict_http_only_session() {
    use reqwest::Method;
    let tmp = tempfile::tempdir().unwrap();
    let served = served(tmp.path(), &[]);

    let (status, headers, page) = call(&served, Method::GET, "/", None, None, None);
    assert_eq!(status, 200);
    assert!(
        headers["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    let csp = headers["content-security-policy"].to_str().unwrap();
    assert!(csp.contains("default-src 'self'"), "{csp}");
    let page = String::from_utf8(page).unwrap();
    assert!(page.contains("/console/app.js"), "{page}");
    assert!(
        !page.contains("http://") && !page.contains("https://"),
        "the page names no other site"
    );
    let (status, headers, js) = call(&served, Method::GET, "/console/app.js", None, None, None);
    assert_eq!(status, 200);
    assert!(
        headers["content-type"]
            .to_str()
            .unwrap()
            .contains("javascript")
    );
    assert_eq!(
        js,
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/console/app.js")).unwrap()
    );
    let etag = headers["etag"].to_str().unwrap().to_string();
    let r = served
        .http
        .get(format!("{}/console/app.js", served.base))
        .header("if-none-match", &etag)
        .send()
        .unwrap();
    assert_eq!(r.status().as_u16(), 304);
    for missing in [
        "/console/nothing.js",
        "/console/..%2Fsrc%2Fmain.rs",
        "/console/.hidden",
    ] {
        let (status, _, body) = call(&served, Method::GET, missing, None, None, None);
        assert_eq!(status, 404, "{missing}");
        assert_eq!(json(&body)["error"], "not_found", "{missing}");
    }

    let (_, _, state) = call(&served, Method::GET, "/api/v1/session", None, None, None);
    assert_eq!(
        json(&state),
        serde_json::json!({"token_required": true, "signed_in": false})
    );
    let (status, _, body) = call(
        &served,
        Method::POST,
        "/api/v1/session",
        None,
        None,
        Some(r#"{"token": "not-the-token"}"#),
    );
    assert_eq!(
        (status, json(&body)["error"].clone()),
        (401, "wrong_token".into())
    );
    let (status, headers, _) = call(
        &served,
        Method::POST,
        "/api/v1/session",
        None,
        Some("http://evil.example"),
        Some(&format!(r#"{{"token": "{}"}}"#, served.token)),
    );
    assert_eq!(status, 403, "a sign-in from another page");
    assert!(headers.get("set-cookie").is_none());
    let (status, headers, _) = call(
        &served,
        Method::POST,
        "/api/v1/session",
        None,
        Some(&served.base),
        Some(&format!(r#"{{"token": "{}"}}"#, served.token)),
    );
    assert_eq!(status, 204);
    let set_cookie = headers["set-cookie"].to_str().unwrap().to_string();
    for flag in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(set_cookie.contains(flag), "{set_cookie}");
    }
    let cookie = set_cookie.split(';').next().unwrap().to_string();
    assert!(
        cookie.starts_with("lamina_session=") && cookie.len() > 40,
        "{cookie}"
    );
    let (_, _, state) = call(
        &served,
        Method::GET,
        "/api/v1/session",
        Some(&cookie),
        None,
        None,
    );
    assert_eq!(json(&state)["signed_in"], true);

    // A write on the cookie needs the daemon's own Origin.
    let capture = r#"{"pitches": [4, 8], "solve": {"skip": true}}"#;
    for origin in [None, Some("http://evil.example"), Some("null")] {
        let (status, _, body) = call(
            &served,
            Method::POST,
            "/api/v1/captures",
            Some(&cookie),
            origin,
            Some(capture),
        );
        assert_eq!(
            (status, json(&body)["error"].clone()),
            (403, "cross_origin".into()),
            "Origin {origin:?}"
        );
    }
    let (status, _, body) = call(
        &served,
        Method::POST,
        "/api/v1/captures",
        Some(&format!("other=1; {cookie}")),
        Some(&served.base),
        Some(capture),
    );
    assert_eq!(status, 202, "{}", String::from_utf8_lossy(&body));
    let id = json(&body)["id"].as_str().unwrap().to_string();
    assert_eq!(served.wait(&id)["state"], "done");
    let jobs = served.get_json("/api/v1/jobs");
    assert_eq!(
        jobs["total"], 1,
        "only the same-origin write made a job: {jobs}"
    );

    // Signing out ends the session: the cookie no longer writes.
    let (status, headers, _) = call(
        &served,
        Method::DELETE,
        "/api/v1/session",
        Some(&cookie),
        Some(&served.base),
        None,
    );
    assert_eq!(status, 204);
    assert!(
        headers["set-cookie"]
            .to_str()
            .unwrap()
            .contains("Max-Age=0")
    );
    let (status, _, body) = call(
        &served,
        Method::POST,
        "/api/v1/captures",
        Some(&cookie),
        Some(&served.base),
        Some(capture),
    );
    assert_eq!(
        (status, json(&body)["error"].clone()),
        (401, "missing_token".into())
    );
}

#[test]
fn event_streams_take_the_session_cookie_when_reads_need_the_token() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("lamina.toml");
    std::fs::write(&config, "[rig]\nmock = true\n[server]\nauth_reads = true\n").unwrap();
    let served =
        Served::start_with_config(&tmp.path().join("cache"), &tmp.path().join("data"), &config);
    let id = served.start_capture(r#"{"pitches": [4], "solve": {"skip": true}}"#);
    let (status, _, _) = call(
        &served,
        reqwest::Method::GET,
        &format!("/api/v1/captures/{id}/events"),
        None,
        None,
        None,
    );
    assert_eq!(status, 401, "reads need the token here");
    let (_, headers, _) = call(
        &served,
        reqwest::Method::POST,
        "/api/v1/session",
        None,
        None,
        Some(&format!(r#"{{"token": "{}"}}"#, served.token)),
    );
    let cookie = headers["set-cookie"]
        .to_str()
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    let r = served
        .http
        .get(format!("{}/api/v1/captures/{id}/events", served.base))
        .header("cookie", &cookie)
        .send()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let text = r.text().unwrap();
    assert!(
        text.contains("event: state") && text.contains("\"done\""),
        "{text}"
    );
}

/// The raw frame the mock camera emitted as `frame_id` (`--mock-tap`).
fn tapped(tap: &Path, frame_id: u64) -> Vec<u16> {
    std::fs::read(tap.join(format!("frame-{frame_id}.u16")))
        .unwrap_or_else(|e| panic!("the camera never emitted frame {frame_id}: {e}"))
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect()
}

fn preview(served: &Served) -> (u16, Option<u64>, Vec<u8>) {
    let r = served
        .http
        .get(format!("{}/api/v1/camera/preview.png", served.base))
        .send()
        .unwrap();
    let id = r
        .headers()
        .get("x-frame-id")
        .map(|v| v.to_str().unwrap().parse().unwrap());
    (r.status().as_u16(), id, r.bytes().unwrap().to_vec())
}

fn show(served: &Served, body: &str) -> (u16, serde_json::Value) {
    served.post_raw(
        "/api/v1/projector/pattern",
        body,
        Some(&served.token.clone()),
    )
}

#[test]
fn the_preview_is_a_camera_frame_under_the_test_pattern_taken_only_while_the_rig_is_idle() {
    let tmp = tempfile::tempdir().unwrap();
    let tap = tmp.path().join("tap");
    let served = served(tmp.path(), &["--mock-tap", tap.to_str().unwrap()]);
    let devices = served.get_json("/api/v1/devices");

    let mut mean_of = Vec::new();
    for pattern in [
        r#"{"kind": "white"}"#,
        r#"{"kind": "black"}"#,
        r#"{"kind": "checker", "pitch": 12}"#,
    ] {
        let (status, echo) = show(&served, pattern);
        assert_eq!(status, 200, "{pattern}: {echo}");
        let (status, frame_id, png) = preview(&served);
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&png));
        let raw = tapped(&tap, frame_id.expect("X-Frame-Id"));
        let image = gray_png(&png);
        assert_eq!(image.len(), raw.len(), "{devices}");
        // The PNG is the raw frame, stretched: brighter raw, never darker PNG.
        let mut order: Vec<usize> = (0..raw.len()).collect();
        order.sort_by_key(|&i| raw[i]);
        let png = image.into_raw();
        assert!(
            order.windows(2).all(|w| png[w[0]] <= png[w[1]]),
            "{pattern}: the preview is not a monotone stretch of the frame"
        );
        mean_of.push(raw.iter().map(|&v| f64::from(v)).sum::<f64>() / raw.len() as f64);
    }
    let [white, black, checker] = mean_of[..] else {
        unreachable!()
    };
    // Under white at the default exposure the simulated camera clips; the
    // preview says how much, and a shorter exposure (a query) clears it.
    show(&served, r#"{"kind": "white"}"#);
    let clipped_at = |query: &str| {
        let r = served
            .http
            .get(format!("{}/api/v1/camera/preview.png{query}", served.base))
            .send()
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{query}");
        let id: u64 = r.headers()["x-frame-id"].to_str().unwrap().parse().unwrap();
        let exposure: u32 = r.headers()["x-exposure-us"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        let fraction: f64 = r.headers()["x-saturated-fraction"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        let raw = tapped(&tap, id);
        let counted = raw.iter().filter(|&&v| v == 4095).count() as f64 / raw.len() as f64;
        assert!(
            (fraction - counted).abs() < 1e-3,
            "{query}: {fraction} vs {counted}"
        );
        (exposure, fraction)
    };
    let (default_exposure, default_clipped) = clipped_at("");
    assert_eq!(default_exposure, 10_000);
    let (short, short_clipped) = clipped_at("?exposure_us=2000");
    assert_eq!(short, 2000);
    assert!(
        short_clipped < default_clipped,
        "clipped {default_clipped} at 10 ms, {short_clipped} at 2 ms"
    );
    for query in [
        "?exposure_us=0",
        "?exposure_us=2000000",
        "?gain=100",
        "?exposure=5",
    ] {
        let (status, body) = served.get(&format!("/api/v1/camera/preview.png{query}"));
        assert_eq!(
            (status, json(&body)["error"].clone()),
            (400, "invalid_query".into()),
            "{query}"
        );
    }
    assert!(white > 4.0 * black.max(1.0), "white {white}, black {black}");
    assert!(checker < white && checker > black, "checker {checker}");
    assert_eq!(
        show(&served, r#"{"kind": "checker"}"#).1["pitch"],
        8,
        "the default pitch"
    );

    for (body, code) in [
        (r#"{"kind": "white", "pitch": 4}"#, "invalid_request"),
        (r#"{"pitch": 4}"#, "invalid_request"),
        (r#"{"kind": "checker", "pitch": 0}"#, "invalid_request"),
        (r#"{"kind": "grey"}"#, "invalid_request"),
        (r#"[{"kind": "white"}]"#, "invalid_request"),
    ] {
        let (status, v) = show(&served, body);
        assert_eq!(
            (status, v["error"].as_str()),
            (422, Some(code)),
            "{body}: {v}"
        );
    }
    let (status, v) = served.post_raw("/api/v1/projector/pattern", r#"{"kind": "white"}"#, None);
    assert_eq!((status, v["error"].as_str()), (401, Some("missing_token")));

    // While a capture exposes, the preview and the patterns wait: 409.
    let id = served.start_capture(r#"{"exposure_us": 100000, "solve": {"skip": true}}"#);
    let mut refused = None;
    served.follow(&id, |kind, _| {
        if kind == "frame" && refused.is_none() {
            refused = Some((preview(&served), show(&served, r#"{"kind": "black"}"#)));
        }
        true
    });
    let ((status, _, body), (pattern_status, pattern_body)) = refused.expect("a frame event");
    assert_eq!(
        (status, json(&body)["error"].clone()),
        (409, "device_busy".into())
    );
    assert_eq!(
        (pattern_status, pattern_body["error"].clone()),
        (409, "device_busy".into())
    );
    let done = served.wait(&id);
    assert_eq!(done["state"], "done", "{done}");
    let (status, _, _) = preview(&served);
    assert_eq!(status, 200, "idle again");
}

#[test]
fn a_scan_mosaic_is_served_as_deep_zoom_tiles_equal_to_its_ome_tiff() {
    use tiff::decoder::{Decoder, DecodingResult};
    let tmp = tempfile::tempdir().unwrap();
    let served = served(tmp.path(), &[]);
    let (got, created) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 18], "y": [3, 12.6]}, "solve": {"depths": [5, 15], "thickness": true}}"#,
        Some(&served.token.clone()),
    );
    assert_eq!(got, 202, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    served.follow_events_of(&format!("/api/v1/scans/{id}/events"), |_, _| true);
    let mosaics = served.get_json(&format!("/api/v1/scans/{id}/mosaics"));
    let first = &mosaics[0];
    let pyramid = served.get_json(&format!("/api/v1/scans/{id}/mosaics/0/pyramid"));
    let levels = pyramid["levels"].as_array().unwrap();
    assert_eq!(
        levels.len() as u64,
        first["levels"].as_u64().unwrap(),
        "{pyramid}"
    );
    assert_eq!(levels[0]["width"], first["size_px"][0], "{pyramid}");
    assert_eq!(levels[0]["height"], first["size_px"][1], "{pyramid}");
    let tile = pyramid["tile_px"].as_u64().unwrap() as usize;
    let range = [
        pyramid["range"][0].as_f64().unwrap() as f32,
        pyramid["range"][1].as_f64().unwrap() as f32,
    ];
    assert!(range[1] > range[0], "{pyramid}");

    // Tile (0, 0) and the bottom-right tile of the full-resolution level,
    // against the OME-TIFF's main plane decoded whole.
    let path = served
        .data_dir
        .join("scans")
        .join(&id)
        .join(first["ome_tiff"].as_str().unwrap());
    let mut dec = Decoder::new(std::fs::File::open(&path).unwrap()).unwrap();
    let (width, height) = dec.dimensions().unwrap();
    let DecodingResult::F32(full) = dec.read_image().unwrap() else {
        panic!("float32")
    };
    let (columns, rows) = (
        levels[0]["columns"].as_u64().unwrap() as usize,
        levels[0]["rows"].as_u64().unwrap() as usize,
    );
    assert_eq!(columns, (width as usize).div_ceil(tile));
    for (col, row) in [(0, 0), (columns - 1, rows - 1)] {
        let (status, png) = served.get(&format!(
            "/api/v1/scans/{id}/mosaics/0/tiles/0/{col}/{row}.png"
        ));
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&png));
        let image = gray_png(&png);
        let w = tile.min(width as usize - col * tile);
        let h = tile.min(height as usize - row * tile);
        assert_eq!(image.dimensions(), (w as u32, h as u32), "tile {col},{row}");
        let mut worst = 0i32;
        for y in 0..h {
            for x in 0..w {
                let v = full[(row * tile + y) * width as usize + col * tile + x];
                let want = if v == 0.0 || !v.is_finite() {
                    0.0
                } else {
                    ((v - range[0]) / (range[1] - range[0])).clamp(0.0, 1.0) * 255.0
                };
                let got = image.get_pixel(x as u32, y as u32)[0];
                worst = worst.max((i32::from(got) - want.round() as i32).abs());
            }
        }
        assert!(
            worst <= 1,
            "tile {col},{row} differs from the OME-TIFF by {worst} levels"
        );
    }
    // The smallest level fits one tile.
    let last = levels.len() - 1;
    assert_eq!(
        (
            levels[last]["columns"].clone(),
            levels[last]["rows"].clone()
        ),
        (1.into(), 1.into())
    );
    let (status, png) = served.get(&format!(
        "/api/v1/scans/{id}/mosaics/0/tiles/{last}/0/0.png"
    ));
    assert_eq!(status, 200);
    assert_eq!(
        gray_png(&png).dimensions(),
        (
            levels[last]["width"].as_u64().unwrap() as u32,
            levels[last]["height"].as_u64().unwrap() as u32
        )
    );
    for (path, code) in [
        (
            format!("/api/v1/scans/{id}/mosaics/0/tiles/0/{columns}/0.png"),
            "mosaic_out_of_range",
        ),
        (
            format!(
                "/api/v1/scans/{id}/mosaics/0/tiles/{}/0/0.png",
                levels.len()
            ),
            "mosaic_out_of_range",
        ),
        (
            format!("/api/v1/scans/{id}/mosaics/0/tiles/0/0/0.tiff"),
            "not_found",
        ),
        (
            format!("/api/v1/scans/{id}/mosaics/99/pyramid"),
            "not_found",
        ),
        (
            format!("/api/v1/scans/{id}/mosaics/01/pyramid"),
            "not_found",
        ),
    ] {
        let (status, body) = served.get(&path);
        assert_eq!(
            (status, json(&body)["error"].clone()),
            (404, code.into()),
            "{path}"
        );
    }

    // The tiles' thickness maps: one capture's map as PNG and TIFF.
    let tiles = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    let capture = tiles[0]["capture_id"]
        .as_str()
        .unwrap_or_else(|| panic!("a tile's capture: {tiles}"))
        .to_string();
    let status = served.get_json(&format!("/api/v1/captures/{capture}"));
    let links = status["links"]["thickness"].as_array().unwrap().clone();
    assert_eq!(links.len(), 2, "{status}");
    let (code, png) = served.get(links[0].as_str().unwrap());
    assert_eq!(code, 200);
    assert!(png.starts_with(b"\x89PNG"));
    let (code, tiff) = served.get(links[1].as_str().unwrap());
    assert_eq!(code, 200);
    assert_eq!(
        tiff,
        std::fs::read(
            served
                .data_dir
                .join("captures")
                .join(&capture)
                .join("results/thickness.tiff")
        )
        .unwrap()
    );
}

#[test]
fn a_capture_without_thickness_answers_404_for_its_map_and_serves_its_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let served = served(tmp.path(), &[]);
    let id = served.start_capture(r#"{"pitches": [4, 8], "solve": {"depths": [5, 15]}}"#);
    assert_eq!(served.wait(&id)["state"], "done");
    let status = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(
        status["links"]["thickness"],
        serde_json::json!([]),
        "{status}"
    );
    // Its manifest, as written.
    let link = status["links"]["manifest"]
        .as_str()
        .expect("a manifest link");
    let (code, manifest) = served.get(link);
    assert_eq!(code, 200);
    assert_eq!(
        manifest,
        std::fs::read(
            served
                .data_dir
                .join("captures")
                .join(&id)
                .join("manifest.json")
        )
        .unwrap()
    );
    assert_eq!(json(&manifest)["format"], "lamina.capture/2");
    let (code, body) = served.get(&format!("/api/v1/captures/{id}/thickness.png"));
    let body = json(&body);
    assert_eq!((code, body["error"].clone()), (404, "not_found".into()));
    assert!(
        body["message"]
            .as_str()
            .unwrap()
            .contains("\"thickness\": true"),
        "{body}"
    );
}

/// Debian's `chromium` and `chromium-driver`, or `None` after saying why
/// the browser test is skipped (a failure under `scripts/test`, which
/// installs them).
fn chromium() -> Option<(&'static str, &'static str)> {
    let (browser, driver) = ("/usr/bin/chromium", "/usr/bin/chromedriver");
    if Path::new(browser).exists() && Path::new(driver).exists() {
        return Some((browser, driver));
    }
    assert!(
        std::env::var_os("LAMINA_REQUIRE_TEST_TOOLS").is_none(),
        "{browser} or {driver} is missing: scripts/test installs chromium and chromium-driver"
    );
    eprintln!("\n*** SKIPPED the console's browser test: no {browser} / {driver} ***\n");
    None
}

#[test]
fn the_console_in_chromium_signs_in_captures_opens_the_result_scans_and_reconnects() {
    let Some(python) = common::python::python("the console's browser test") else {
        return;
    };
    let Some((browser, driver)) = chromium() else {
        return;
    };
    // Screenshots of every page: test artefacts, kept after the run.
    let artefacts = Path::new(env!("CARGO_TARGET_TMPDIR")).join("console-screenshots");
    let _ = std::fs::remove_dir_all(&artefacts);
    std::fs::create_dir_all(&artefacts).unwrap();
    let out = std::process::Command::new(python)
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/console_test.py"
        ))
        .args(["--lamina", env!("CARGO_BIN_EXE_lamina")])
        .args(["--chromium", browser, "--chromedriver", driver])
        .arg("--artefacts")
        .arg(&artefacts)
        .output()
        .expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the browser test failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{stdout}");
    for page in [
        "signin-error",
        "rig",
        "capture-form",
        "jobs",
        "result",
        "scan",
        "mosaic",
        "reconnecting",
        "interrupted",
    ] {
        let path = artefacts.join(format!("{page}.png"));
        let shot = image::open(&path)
            .unwrap_or_else(|e| panic!("no screenshot {}: {e}", path.display()))
            .into_luma8();
        assert!(
            shot.width() >= 1000 && shot.height() >= 600,
            "{page}: {:?}",
            shot.dimensions()
        );
        let mut seen = [false; 256];
        for p in shot.pixels() {
            seen[p[0] as usize] = true;
        }
        let levels = seen.iter().filter(|s| **s).count();
        assert!(
            levels > 16,
            "{page}.png is nearly blank ({levels} grey levels)"
        );
    }
}
