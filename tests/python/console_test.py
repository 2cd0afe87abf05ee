"""End-to-end test of lamina's browser console (issue 21) in headless Chromium.

    python console_test.py --lamina target/debug/lamina --chromedriver /usr/bin/chromedriver \
        --chromium /usr/bin/chromium --artefacts DIR

Starts `lamina serve --mock` on a free loopback port with a fresh data
directory, drives the console with selenium (sign-in with a wrong then the
right token, a fast capture to `done`, its result page and the slice-0 TIFF
download compared byte for byte with the API, a 2 x 2 scan to four solved
tiles and its mosaic viewer, a slow capture interrupted by SIGKILL of the
daemon: "reconnecting", then `interrupted` once it is back), saves a
screenshot of every page into DIR, and checks that every request the pages
made went to the daemon's origin and to `/`, `/console/...` or `/api/v1/...`.
Exit status 0 when every check passed; else one line per failure and 1.
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import traceback
import urllib.parse

from console_helpers import Daemon, free_port  # noqa: E402  (same directory)

from selenium import webdriver
from selenium.common.exceptions import TimeoutException, WebDriverException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support import expected_conditions as EC
from selenium.webdriver.support.ui import WebDriverWait

FAILURES = []


def fail(msg):
    FAILURES.append(msg)
    print(f"FAIL: {msg}", flush=True)


def note(msg):
    print(f"  {msg}", flush=True)


class Browser:
    """Chromium under selenium, with every request URL the pages make recorded."""

    def __init__(self, chromedriver, chromium, profile, downloads):
        opts = webdriver.ChromeOptions()
        opts.binary_location = chromium
        for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                  "--no-first-run", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--disable-quic", "--window-size=1280,800",
                  f"--user-data-dir={profile}"]:
            opts.add_argument(a)
        opts.add_experimental_option("prefs", {
            "download.default_directory": downloads,
            "download.prompt_for_download": False,
            "download.directory_upgrade": True,
            "safebrowsing.enabled": False,
        })
        opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(chromedriver), options=opts)
        self.driver.set_page_load_timeout(30)
        self.driver.execute_cdp_cmd("Browser.setDownloadBehavior",
                                    {"behavior": "allow", "downloadPath": downloads, "eventsEnabled": True})
        self.requests = []   # (url, method, URL of the document that made it)
        self.responses = {}  # url -> last status
        self.console = []

    def drain(self):
        """Moves the performance log (requests, responses) into self."""
        try:
            entries = self.driver.get_log("performance")
        except WebDriverException:
            return
        for e in entries:
            try:
                m = json.loads(e["message"])["message"]
            except (ValueError, KeyError):
                continue
            method, p = m.get("method"), m.get("params", {})
            if method == "Network.requestWillBeSent":
                self.requests.append((p["request"]["url"], p["request"].get("method", ""), p.get("documentURL", "")))
            elif method == "Network.responseReceived":
                self.responses[p["response"]["url"]] = p["response"]["status"]
        try:
            for e in self.driver.get_log("browser"):
                self.console.append(e.get("message", ""))
        except WebDriverException:
            pass

    def wait(self, timeout, cond, what):
        try:
            return WebDriverWait(self.driver, timeout, poll_frequency=0.2).until(cond)
        except TimeoutException:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}") from None
        finally:
            self.drain()

    def shot(self, artefacts, name):
        try:
            self.driver.save_screenshot(os.path.join(artefacts, name))
        except WebDriverException as e:
            fail(f"screenshot {name}: {e}")

    def go(self, url):
        self.driver.get(url)

    def hash(self, h):
        self.driver.execute_script("location.hash = arguments[0];", h)

    def quit(self):
        try:
            self.drain()
            self.driver.quit()
        except WebDriverException:
            pass


UNLABELLED_JS = """
return [...document.querySelectorAll('input, select, textarea, button')]
  .filter((e) => e.offsetParent !== null)
  .filter((e) => e.tagName === 'BUTTON'
    ? !(e.textContent.trim() || e.getAttribute('aria-label'))
    : !((e.labels && e.labels.length) || e.getAttribute('aria-label') || e.getAttribute('aria-labelledby')))
  .map((e) => e.id || e.outerHTML.slice(0, 80));
"""


def labelled_and_fits_a_tablet(browser, artefacts, page):
    """Every visible control has a label; at a tablet's 820 x 1180 the page
    needs no sideways scrolling (and a screenshot shows it)."""
    drv = browser.driver
    unlabelled = drv.execute_script(UNLABELLED_JS)
    assert not unlabelled, f"{page}: controls without a label: {unlabelled}"
    drv.set_window_size(820, 1180)
    try:
        browser.wait(5, lambda d: d.execute_script("return window.innerWidth") <= 820, "the tablet viewport")
        overflow = drv.execute_script("return document.documentElement.scrollWidth - window.innerWidth")
        browser.shot(artefacts, f"{page}-tablet.png")
        assert overflow <= 1, f"{page}: {overflow} px wider than a tablet's viewport"
    finally:
        drv.set_window_size(1280, 800)
        browser.wait(5, lambda d: d.execute_script("return window.innerWidth") > 820, "the desktop viewport again")


def job_state(browser, job_id):
    """The text of the job row's `.job-state`, or None."""
    els = browser.driver.find_elements(By.CSS_SELECTOR, f'[data-job-id="{job_id}"] .job-state')
    try:
        return els[0].text.strip() if els else None
    except WebDriverException:
        return None


def wait_job(browser, job_id, states, timeout):
    browser.wait(timeout, lambda d: job_state(browser, job_id) in states,
                 f"job {job_id} to be {'/'.join(states)} (last seen {job_state(browser, job_id)!r})")


def id_from_hash(browser, prefix, timeout=20):
    def got(d):
        frag = urllib.parse.urlparse(d.current_url).fragment
        return frag[len(prefix):] if frag.startswith(prefix) and len(frag) > len(prefix) else False
    return browser.wait(timeout, got, f"the page to go to #{prefix}<id>")


def fill(browser, element_id, text):
    e = browser.driver.find_element(By.ID, element_id)
    e.clear()
    if text:
        e.send_keys(text)


def step(name, fn, *a):
    """Runs one check; a failure is recorded and the run goes on."""
    print(f"- {name}", flush=True)
    try:
        return fn(*a)
    except AssertionError as e:
        fail(f"{name}: {e}")
    except Exception as e:  # noqa: BLE001 - report every kind of breakage as a failure line
        fail(f"{name}: {type(e).__name__}: {e}")
        traceback.print_exc()
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lamina", required=True)
    ap.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--artefacts", required=True)
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = ap.parse_args()
    os.makedirs(args.artefacts, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="lamina-console-")
    data = os.path.join(tmp, "data")
    downloads = os.path.join(tmp, "downloads")
    profile = os.path.join(tmp, "profile")
    for d in (data, downloads, profile):
        os.makedirs(d)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = dict(os.environ)
    env.setdefault("LAMINA_CACHE_DIR", os.path.join(tmp, "cache"))
    env.pop("LAMINA_TOKEN", None)
    # The simulated rig; mosaics tiled 64 px, so that even a 2 x 2 scan's
    # mosaic has a pyramid of several levels for the deep-zoom viewer.
    config = os.path.join(tmp, "lamina.toml")
    with open(config, "w") as f:
        f.write("[rig]\nmock = true\n[scan]\nmosaic_tile_px = 64\n")
    daemon = Daemon(args.lamina, port, data, args.artefacts, env, config)
    browser = None
    try:
        daemon.start()
        browser = Browser(args.chromedriver, args.chromium, profile, downloads)
        run(browser, daemon, base, args.artefacts, downloads)
    except Exception as e:  # noqa: BLE001
        fail(f"setup: {type(e).__name__}: {e}")
        traceback.print_exc()
    finally:
        if browser:
            step("requests stay on the daemon's origin and its public API", check_requests, browser, base, daemon)
            with open(os.path.join(args.artefacts, "requests.txt"), "w") as f:
                for url, method, doc in browser.requests:
                    f.write(f"{method} {url} {browser.responses.get(url, '')} (from {doc})\n")
            with open(os.path.join(args.artefacts, "browser-console.txt"), "w") as f:
                f.write("\n".join(browser.console))
            browser.quit()
        daemon.stop()
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    if FAILURES:
        print(f"{len(FAILURES)} check(s) failed:")
        for f in FAILURES:
            print(f)
        return 1
    print("console_test: every check passed")
    return 0


def run(browser, daemon, base, artefacts, downloads):
    drv = browser.driver

    def sign_in():
        browser.go(base + "/")
        browser.wait(20, EC.visibility_of_element_located((By.ID, "token")), "the sign-in form")
        fill(browser, "token", "not-the-token")
        drv.find_element(By.ID, "sign-in").click()
        box = browser.wait(10, EC.visibility_of_element_located((By.ID, "sign-in-error")), "#sign-in-error")
        browser.wait(10, lambda d: box.text.strip() != "", "a message in #sign-in-error")
        assert box.get_attribute("role") == "alert", "#sign-in-error has no role=alert"
        note(f"wrong token: {box.text!r}")
        browser.shot(artefacts, "signin-error.png")
        fill(browser, "token", daemon.token)
        drv.find_element(By.ID, "sign-in").click()
        browser.wait(15, EC.visibility_of_element_located((By.ID, "nav-jobs")), "the navigation after signing in")
        browser.wait(10, EC.invisibility_of_element_located((By.ID, "token")), "the sign-in form to go")
        return True

    def rig():
        drv.find_element(By.ID, "nav-rig").click()
        browser.wait(20, lambda d: d.find_elements(By.CSS_SELECTOR, "#devices table tbody tr"), "the device table")
        browser.wait(20, lambda d: d.find_element(By.ID, "preview-status").text.strip() not in ("", "starting the preview…"),
                     "a preview status")
        note(f"preview: {drv.find_element(By.ID, 'preview-status').text!r}")
        browser.shot(artefacts, "rig.png")
        labelled_and_fits_a_tablet(browser, artefacts, "rig")

    def fast_capture():
        drv.find_element(By.ID, "nav-capture").click()
        browser.wait(10, EC.visibility_of_element_located((By.ID, "start-capture")), "the capture form")
        # A field the daemon refuses: its message is shown at the form, the page stays.
        fill(browser, "depths", "0.5")
        drv.find_element(By.ID, "start-capture").click()
        box = browser.wait(15, EC.visibility_of_element_located((By.ID, "capture-error")), "#capture-error")
        # The console shows the API's message with its code and status: "… (invalid_request, HTTP 422)".
        browser.wait(5, lambda d: "HTTP 422" in box.text and len(box.text) > len("(x, HTTP 422)"),
                     "the API's message and code in #capture-error")
        note(f"refused: {box.text!r}")
        assert "/capture" in drv.current_url, f"a refused capture left the form: {drv.current_url}"
        fill(browser, "depths", "5,15")
        fill(browser, "label", "console test, fast")
        browser.shot(artefacts, "capture-form.png")
        labelled_and_fits_a_tablet(browser, artefacts, "capture-form")
        drv.find_element(By.ID, "start-capture").click()
        cid = id_from_hash(browser, "/jobs/")
        note(f"capture {cid}")
        wait_job(browser, cid, {"done"}, 180)
        browser.shot(artefacts, "jobs.png")
        return cid

    def result(cid):
        link = browser.wait(10, EC.element_to_be_clickable((By.CSS_SELECTOR, f'[data-job-id="{cid}"] a.job-open')), "the result link")
        link.click()
        slider = browser.wait(30, EC.visibility_of_element_located((By.ID, "depth-slider")), "#depth-slider")
        browser.wait(30, lambda d: len(d.find_elements(By.CSS_SELECTOR, '.slice[data-loaded="true"]')) >= 2, "two slices drawn")
        before = drv.find_element(By.ID, "depth-value").text
        slider.send_keys(Keys.ARROW_RIGHT)
        browser.wait(5, lambda d: d.find_element(By.ID, "depth-value").text != before, "the depth shown to change")
        after = drv.find_element(By.ID, "depth-value").text
        note(f"slider: {before!r} -> {after!r}")
        assert "15" in after, f"the second slice should be at T = 15: {after!r}"
        # Zoom with the keyboard on the large view (the shared view of every slice).
        main_view = drv.find_element(By.ID, "slice-main")
        main_view.send_keys("+")
        browser.wait(20, lambda d: "selected" in d.find_element(By.ID, "depth-profile").text.lower()
                     or "no depth profile" in d.find_element(By.ID, "depth-profile").text.lower(), "the depth-profile section")
        browser.wait(20, lambda d: "Loading" not in d.find_element(By.ID, "thickness").text, "the thickness section")
        browser.wait(20, lambda d: "lamina 0." in d.find_element(By.ID, "settings").text
                     and "exposure_us" in d.find_element(By.ID, "settings").text, "the manifest's settings (software, exposure)")
        browser.shot(artefacts, "result.png")
        labelled_and_fits_a_tablet(browser, artefacts, "result")
        for f in os.listdir(downloads):
            os.remove(os.path.join(downloads, f))
        drv.find_element(By.ID, "download-slice-0").click()

        def downloaded(_):
            names = [n for n in os.listdir(downloads) if not n.endswith(".crdownload") and not n.startswith(".")]
            return names[0] if names else False
        name = browser.wait(60, downloaded, "the slice-0 TIFF in the download directory")
        path = os.path.join(downloads, name)
        want = daemon.get(f"/api/v1/captures/{cid}/slices/0.tiff")
        # Chromium renames the finished file into place; wait for all of it.
        browser.wait(30, lambda d: os.path.exists(path) and os.path.getsize(path) >= len(want),
                     f"{name} to reach {len(want)} bytes")
        got = open(path, "rb").read()
        assert got == want, f"downloaded {name} ({len(got)} bytes) differs from GET slices/0.tiff ({len(want)} bytes)"
        note(f"download {name}: {len(got)} bytes, equal to the API's")

    def scan():
        drv.find_element(By.ID, "nav-scans").click()
        browser.wait(10, EC.visibility_of_element_located((By.ID, "start-scan")), "the scan form")
        for k, v in (("scan-x0", "2"), ("scan-x1", "14"), ("scan-y0", "2"), ("scan-y1", "14"), ("scan-depths", "5,15")):
            fill(browser, k, v)
        drv.find_element(By.ID, "start-scan").click()
        sid = id_from_hash(browser, "/scans/")
        note(f"scan {sid}")
        browser.wait(30, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#tile-grid [data-tile]")) == 4, "4 tiles in the grid")

        def solved(d):
            return len(d.find_elements(By.CSS_SELECTOR, '#tile-grid [data-tile][data-state="solved"]')) == 4
        browser.wait(600, solved, "all 4 tiles solved")
        browser.shot(artefacts, "scan.png")
        labelled_and_fits_a_tablet(browser, artefacts, "scan")
        viewer = browser.wait(300, EC.visibility_of_element_located((By.ID, "mosaic-viewer")), "#mosaic-viewer")
        drv.execute_script("arguments[0].scrollIntoView({block: 'center'})", viewer)
        browser.wait(60, lambda d: int(viewer.get_attribute("data-tiles-loaded") or 0) >= 1, "a mosaic tile loaded")
        nonempty = drv.execute_script("""
            const c = arguments[0], ctx = c.getContext('2d');
            const d = ctx.getImageData(0, 0, c.width, c.height).data;
            for (let i = 0; i < d.length; i += 4) if (d[i] !== 17 || d[i + 1] !== 17 || d[i + 2] !== 17) return true;
            return false;""", viewer)
        assert nonempty, "the mosaic canvas shows nothing but its background"
        pyramid = {u: s for u, s in browser.responses.items() if u.endswith("/pyramid")}
        assert pyramid and all(s == 200 for s in pyramid.values()), f"the mosaic's pyramid was not served: {pyramid}"
        tile_ok = [u for u, s in browser.responses.items() if "/mosaics/" in u and "/tiles/" in u and s == 200]
        assert tile_ok, "no pyramid tile request (…/mosaics/{i}/tiles/{level}/{col}/{row}.png) answered 200"
        # The viewer draws the level its zoom needs (data-level): zoomed out
        # with the keyboard it takes a coarser one, and that level's tiles
        # are served.
        first_level = viewer.get_attribute("data-level")
        pyr = daemon.get_json(f"/api/v1/scans/{sid}/mosaics/0/pyramid")
        coarsest = str(len(pyr["levels"]) - 1)
        assert coarsest != "0", f"the test mosaic has one level only: {pyr}"
        for _ in range(20):
            if viewer.get_attribute("data-level") == coarsest:
                break
            viewer.send_keys("-")
        browser.wait(10, lambda d: viewer.get_attribute("data-level") == coarsest,
                     f"the viewer to draw level {coarsest} when zoomed out (it drew {first_level} at first)")

        def coarse_tile(_):
            browser.drain()
            return [u for u, s in browser.responses.items() if f"/tiles/{coarsest}/" in u and s == 200]
        browser.wait(30, coarse_tile, f"a tile of level {coarsest} answered 200")
        note(f"mosaic: {len(pyr['levels'])} levels; drew level {first_level}, then {coarsest} zoomed out")
        note(f"mosaic: {len(tile_ok)} tile request(s) answered 200, e.g. {tile_ok[0]}")
        browser.shot(artefacts, "mosaic.png")

    def interrupt():
        drv.find_element(By.ID, "nav-capture").click()
        browser.wait(10, EC.visibility_of_element_located((By.ID, "start-capture")), "the capture form")
        fill(browser, "depths", "")
        fill(browser, "label", "console test, slow")
        drv.find_element(By.ID, "start-capture").click()
        cid = id_from_hash(browser, "/jobs/")
        note(f"slow capture {cid}")
        wait_job(browser, cid, {"running", "solving"}, 120)
        daemon.kill()
        conn = browser.wait(30, lambda d: "reconnecting" in d.find_element(By.ID, "connection").text and d.find_element(By.ID, "connection"),
                            '#connection to say "reconnecting"')
        note(f"after SIGKILL: {conn.text!r}")
        browser.shot(artefacts, "reconnecting.png")
        daemon.start()
        wait_job(browser, cid, {"interrupted"}, 60)
        browser.wait(30, lambda d: "connected" in d.find_element(By.ID, "connection").text
                     and "reconnecting" not in d.find_element(By.ID, "connection").text, '#connection to say "connected"')
        browser.shot(artefacts, "interrupted.png")

    if not step("sign-in: wrong token shows #sign-in-error, right token signs in", sign_in):
        return  # nothing else can work signed out
    step("rig page", rig)
    cid = step("capture form: depths 5,15 until done", fast_capture)
    if cid:
        step("result page: slider, download of slice 0", result, cid)
    step("2 x 2 scan: 4 solved tiles, mosaic viewer", scan)
    step("SIGKILL mid-capture: reconnecting, then interrupted", interrupt)


def check_requests(browser, base, daemon):
    browser.drain()
    import re
    doc = daemon.get_json("/api/v1/openapi.json")
    public = [re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(p)) + "$") for p in doc["paths"]]
    assert browser.requests, "no request was recorded (performance log empty)"
    bad = []
    ours = 0
    for url, method, doc in browser.requests:
        if url.startswith(("data:", "about:")) or url.startswith("blob:" + base + "/"):
            continue
        # Chromium's own pages (the new-tab page before the first navigation)
        # load chrome:// resources; they are not the console's requests.
        internal = ("chrome://", "chrome-untrusted://", "chrome-extension://", "devtools://")
        if url.startswith(internal) and not doc.startswith(base):
            continue
        ours += 1
        u = urllib.parse.urlparse(url)
        origin = f"{u.scheme}://{u.netloc}"
        path = u.path
        if origin != base:
            bad.append(f"{method} {url} (another origin)")
        elif not (path == "/" or path.startswith("/console/") or path.startswith("/api/v1/")):
            bad.append(f"{method} {url} (outside /, /console/, /api/v1/)")
        elif path.startswith("/api/v1/") and not any(p.match(path) for p in public):
            bad.append(f"{method} {url} (not a route of the OpenAPI document)")
    assert not bad, f"{len(bad)} request(s) off limits: " + "; ".join(sorted(set(bad))[:10])
    assert ours, "no request of the console was recorded"
    note(f"{ours} requests, all to {base} under /, /console/, /api/v1/ (each API one a route of the OpenAPI document)")


if __name__ == "__main__":
    sys.exit(main())
