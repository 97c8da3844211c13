#!/usr/bin/env python3
"""Screenshot a running Rerun web viewer in headless Chromium (stdlib only).

Usage (normally driven by scripts/screenshot-rrd.sh, which starts the viewer server):

    screenshot_rrd.py --url URL --out OUT.png [--width W] [--height H]
                      [--timeout SECS] [--timeline NAME] [--time T|end|keep]
                      [--hide-panels] [--theme dark|light] [--gl swiftshader|vulkan] [-v]

Chromium is driven over the DevTools protocol on a pipe (--remote-debugging-pipe,
fds 3/4, NUL-separated JSON), so neither selenium, chromedriver nor a websocket
library is needed. WebGL is rendered in software (ANGLE on SwiftShader).

Readiness: capture the viewer's WebHandle (hooked on `WebHandle.prototype.start`), wait
until it reports an active recording whose time range on the requested timeline has
stopped changing for --stable seconds, set time / playback / panels through the handle,
then take screenshots until two consecutive ones are identical (the view has settled)
or the deadline passes. Console errors are printed to stderr.

Exit status: 0 = screenshot of the loaded recording; 2 = the viewer never showed the data
(or panicked) -- a PNG of whatever was on screen is still written; 1 = other failure.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

CHROMIUM_CANDIDATES = ("/usr/lib/chromium/chromium", "chromium", "chromium-browser",
                       "google-chrome", "google-chrome-stable")

# Software WebGL: ANGLE on SwiftShader. --enable-unsafe-swiftshader is required since
# Chrome 137 for SwiftShader-backed WebGL; --ignore-gpu-blocklist keeps WebGL enabled.
GL_FLAGS = {
    "swiftshader": ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    "--ignore-gpu-blocklist"],
    # WebGPU on SwiftShader's Vulkan (use with the URL param renderer=webgpu). With rerun
    # 0.36.3 the viewer panics at start-up: createBuffer of 32 MiB with mappedAtCreation
    # is "too large for the implementation". Kept for trying newer versions.
    "vulkan": ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist", "--enable-unsafe-webgpu",
               "--enable-features=Vulkan,WebGPU", "--use-webgpu-adapter=swiftshader"],
}


def log(msg: str) -> None:
    print(f"[screenshot_rrd] {msg}", file=sys.stderr, flush=True)


class Cdp:
    """Minimal DevTools-protocol client over Chromium's --remote-debugging-pipe."""

    def __init__(self, proc: subprocess.Popen, wfd: int, rfd: int, verbose: bool):
        self.proc, self.wfd, self.rfd, self.verbose = proc, wfd, rfd, verbose
        self.buf = b""
        self.next_id = 0
        self.session: str | None = None
        self.errors: list[str] = []

    def _send(self, method: str, params: dict | None = None, session: str | None = None) -> int:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        data = json.dumps(msg).encode() + b"\0"
        while data:
            n = os.write(self.wfd, data)
            data = data[n:]
        return self.next_id

    def _read_msg(self, deadline: float) -> dict:
        import select
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("DevTools pipe: no answer in time")
            r, _, _ = select.select([self.rfd], [], [], min(left, 1.0))
            if not r:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"chromium exited with code {self.proc.returncode}")
                continue
            chunk = os.read(self.rfd, 1 << 20)
            if not chunk:
                raise RuntimeError("DevTools pipe closed (chromium died?)")
            self.buf += chunk
        raw, self.buf = self.buf.split(b"\0", 1)
        return json.loads(raw)

    def _event(self, msg: dict) -> None:
        method = msg.get("method", "")
        p = msg.get("params", {})
        text = None
        level = ""
        if method == "Runtime.consoleAPICalled":
            level = p.get("type", "")
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
        elif method == "Runtime.exceptionThrown":
            level = "exception"
            d = p.get("exceptionDetails", {})
            text = d.get("exception", {}).get("description") or d.get("text")
        elif method == "Log.entryAdded":
            e = p.get("entry", {})
            level, text = e.get("level", ""), e.get("text", "")
            if e.get("url"):
                text += f" ({e['url']})"
        if text is None:
            return
        # Expected offline noise: Google fonts in index.html, the viewer's telemetry
        # (tel.rerun.io) -- all outside hosts are made unresolvable on purpose.
        noise = ("ERR_NAME_NOT_RESOLVED" in text or text.startswith("TypeError: Failed to fetch")
                 or "not implemented in web backend" in text)
        if level in ("error", "exception", "assert") and not noise:
            self.errors.append(text)
        if level == "debug" and self.verbose < 2:  # wgpu/naga/datafusion chatter
            return
        if self.verbose or (level in ("error", "exception", "assert") and not noise):
            log(f"console.{level}: {text if self.verbose else text.splitlines()[0][:300]}")

    def call(self, method: str, params: dict | None = None, timeout: float = 30.0,
             session: str | None = "page") -> dict:
        sess = self.session if session == "page" else session
        mid = self._send(method, params, sess)
        deadline = time.monotonic() + timeout
        while True:
            msg = self._read_msg(deadline)
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self._event(msg)

    def pump(self, seconds: float) -> None:
        """Process events for a while (console messages)."""
        deadline = time.monotonic() + seconds
        try:
            while True:
                msg = self._read_msg(deadline)
                if "method" in msg:
                    self._event(msg)
        except TimeoutError:
            pass

    def eval(self, expr: str, timeout: float = 30.0):
        r = self.call("Runtime.evaluate", {"expression": expr, "returnByValue": True,
                                           "awaitPromise": True}, timeout=timeout)
        if "exceptionDetails" in r:
            raise RuntimeError(f"JS error: {r['exceptionDetails'].get('text')}: "
                               f"{r.get('result', {}).get('description')}")
        return r.get("result", {}).get("value")


# index.html's `window._handle` is the (undefined) result of `start()`, so capture the
# WebHandle instance ourselves: `wasm_bindgen` (a global `let` from re_viewer.js) exists
# once parsing is done, well before the wasm has downloaded and `start()` is called.
HOOK_JS = r"""
document.addEventListener("DOMContentLoaded", () => {
  try {
    const p = wasm_bindgen.WebHandle.prototype, start = p.start;
    p.start = function (...args) { window.__rrHandle = this; return start.apply(this, args); };
  } catch (e) { console.error("screenshot_rrd: could not hook WebHandle: " + e); }
});
"""

STATE_JS = r"""
(() => {
  const h = window.__rrHandle || window._handle;
  const center = document.getElementById("center_text");
  const out = {started: !!h, center: center ? center.innerText.slice(0, 300) : null};
  if (!h) return out;
  try {
    out.panicked = h.has_panicked();
    if (out.panicked) { out.panic = h.panic_message(); return out; }
    const rid = h.get_active_recording_id();
    out.rid = rid ?? null;
    if (rid) {
      out.timeline = h.get_active_timeline(rid) ?? null;
      const tl = %(timeline)s || out.timeline;
      out.wanted = tl;
      if (tl) {
        const r = h.get_timeline_time_range(rid, tl);
        out.range = r ? {min: Number(r.min), max: Number(r.max)} : null;
        const t = h.get_time_for_timeline(rid, tl);
        out.time = t == null ? null : Number(t);
      }
    }
  } catch (e) { out.err = String(e); }
  return out;
})()
"""


def find_chromium(explicit: str | None) -> str:
    for c in ([explicit] if explicit else []) + list(CHROMIUM_CANDIDATES):
        p = c if os.path.isabs(c) else shutil.which(c)
        if p and os.access(p, os.X_OK):
            return p
    sys.exit("screenshot_rrd: chromium not found (apt-get install -y chromium)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", required=True, help="web viewer URL (with ?url=rerun+http://.../proxy)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--timeout", type=float, default=60.0, help="overall bound in seconds")
    ap.add_argument("--stable", type=float, default=3.0,
                    help="seconds the timeline's range must stay unchanged to count as loaded")
    ap.add_argument("--settle", type=float, default=2.0, help="min seconds to let the view render after data arrived")
    ap.add_argument("--timeline", default=None, help="timeline to make active (default: viewer's choice)")
    ap.add_argument("--time", default="end", help="time on that timeline: a number, 'end', or 'keep'")
    ap.add_argument("--hide-panels", action="store_true", help="hide blueprint/selection/time panels")
    ap.add_argument("--theme", choices=("dark", "light"), default="dark",
                    help="prefers-color-scheme the viewer sees (it follows the system theme)")
    ap.add_argument("--gl", choices=sorted(GL_FLAGS), default="swiftshader")
    ap.add_argument("--chromium", default=os.environ.get("CHROMIUM"))
    ap.add_argument("--verbose", "-v", action="count", default=0,
                    help="print console output and state polling (twice: also console.debug)")
    a = ap.parse_args()

    t0 = time.monotonic()
    deadline = t0 + a.timeout
    profile = tempfile.mkdtemp(prefix="shot-chromium-")
    # pipes: we write to chromium's fd 3, read from its fd 4
    to_chr_r, to_chr_w = os.pipe()
    from_chr_r, from_chr_w = os.pipe()
    args = [find_chromium(a.chromium), "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
            *GL_FLAGS[a.gl],
            f"--window-size={a.width},{a.height}", "--hide-scrollbars", "--force-device-scale-factor=1",
            "--no-first-run", "--no-default-browser-check", "--disable-extensions",
            "--disable-background-networking", "--disable-sync", "--disable-component-update",
            "--disable-default-apps", "--mute-audio", "--metrics-recording-only",
            "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
            "--disable-backgrounding-occluded-windows",
            # No network outside loopback: fail external lookups (Google fonts in the
            # viewer's index.html) at once instead of waiting on DNS.
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1, EXCLUDE localhost",
            f"--user-data-dir={profile}", "--remote-debugging-pipe", "about:blank"]
    if a.verbose:
        log("exec: " + " ".join(args))

    def child_fds():
        # Chromium expects the pipe on fds 3 (its input) and 4 (its output) exactly;
        # move both out of the way first so the two dup2 calls cannot clobber each other.
        r, w = os.dup(to_chr_r), os.dup(from_chr_w)
        os.dup2(r, 3)
        os.dup2(w, 4)

    # close_fds=False: the fds from os.pipe()/os.dup() are non-inheritable anyway
    # (PEP 446); only the dup2'ed 3 and 4 reach chromium.
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL if not a.verbose else None,
                            stderr=subprocess.DEVNULL if not a.verbose else None,
                            preexec_fn=child_fds, close_fds=False,
                            start_new_session=True)
    os.close(to_chr_r)
    os.close(from_chr_w)

    def kill_chromium(*_):
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
        shutil.rmtree(profile, ignore_errors=True)

    def on_signal(signum, _frame):
        kill_chromium()
        sys.exit(128 + signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    cdp = Cdp(proc, to_chr_w, from_chr_r, a.verbose)
    rc = 1
    try:
        targets = cdp.call("Target.getTargets", session=None)["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        cdp.session = cdp.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True},
                               session=None)["sessionId"]
        for dom in ("Page.enable", "Runtime.enable", "Log.enable"):
            cdp.call(dom)
        cdp.call("Emulation.setDeviceMetricsOverride",
                 {"width": a.width, "height": a.height, "deviceScaleFactor": 1, "mobile": False})
        cdp.call("Emulation.setEmulatedMedia",
                 {"features": [{"name": "prefers-color-scheme", "value": a.theme}]})
        # Report whether WebGL / WebGPU exist at all (cheap diagnostics).
        gl = cdp.eval("""(() => { const c = document.createElement('canvas');
            const g = c.getContext('webgl2'); if (!g) return 'no webgl2';
            const e = g.getExtension('WEBGL_debug_renderer_info');
            return e ? g.getParameter(e.UNMASKED_RENDERER_WEBGL) : g.getParameter(g.RENDERER); })()""")
        log(f"webgl2 renderer: {gl}; webgpu: {cdp.eval('!!navigator.gpu')}")
        cdp.call("Page.addScriptToEvaluateOnNewDocument", {"source": HOOK_JS})
        cdp.call("Page.navigate", {"url": a.url})
        log(f"navigating to {a.url}")

        timeline_js = json.dumps(a.timeline) if a.timeline else "null"
        state_js = STATE_JS % {"timeline": timeline_js}
        state: dict = {}
        ready_at = None
        configured = False
        last_key, key_since = None, time.monotonic()
        started_at = None
        while time.monotonic() < deadline:
            cdp.pump(0.5)
            try:
                state = cdp.eval(state_js, timeout=10) or {}
            except (RuntimeError, TimeoutError) as e:  # page mid-navigation or busy
                state = {"err": str(e)}
            if a.verbose:
                log(f"{time.monotonic() - t0:5.1f}s state: {json.dumps(state)[:200]}")
            if state.get("started") and started_at is None:
                started_at = time.monotonic()
                log(f"viewer app started after {started_at - t0:.1f}s")
            if state.get("panicked"):
                log(f"viewer panicked: {state.get('panic')}")
                break
            # Loaded = the time range on the timeline has stopped growing for --stable s
            # (the gRPC proxy stream never "ends", so there is no completion signal).
            key = (state.get("rid"), state.get("wanted"), json.dumps(state.get("range")))
            if key != last_key:
                last_key, key_since = key, time.monotonic()
            stable = time.monotonic() - key_since >= a.stable
            if state.get("rid") and state.get("range") and stable and not configured:
                rid = state["rid"]
                tl = state["wanted"]
                js = [f"const h = window.__rrHandle || window._handle, rid = {json.dumps(rid)}, tl = {json.dumps(tl)};",
                      "h.set_playing(rid, false);"]
                if a.timeline:
                    js.append("h.set_active_timeline(rid, tl);")
                if a.time == "end":
                    js.append(f"h.set_time_for_timeline(rid, tl, {state['range']['max']});")
                elif a.time != "keep":
                    js.append(f"h.set_time_for_timeline(rid, tl, {float(a.time)});")
                if a.hide_panels:
                    js += [f"h.override_panel_state('{p}', 'hidden');"
                           for p in ("top", "blueprint", "selection", "time")]
                try:
                    cdp.eval("(() => {" + "".join(js) + "})()")
                except RuntimeError as e:
                    log(f"could not set time/panels: {e}")
                configured = True
                ready_at = time.monotonic()
                log(f"data loaded after {ready_at - t0:.1f}s: recording {rid}, timeline {tl} "
                    f"range {state['range']}")
            if ready_at is not None and time.monotonic() - ready_at >= a.settle:
                break
        if ready_at is None:
            log(f"viewer did not show data within {a.timeout:.0f}s; last state: {state}")

        # Take screenshots until two consecutive ones are identical (view settled).
        prev = None
        png = None
        while True:
            png = base64.b64decode(cdp.call("Page.captureScreenshot", {"format": "png"},
                                            timeout=max(5.0, deadline - time.monotonic() + 5))["data"])
            if png == prev or time.monotonic() >= deadline:
                break
            prev = png
            cdp.pump(1.0)
        with open(a.out, "wb") as f:
            f.write(png)
        log(f"wrote {a.out} ({len(png)} bytes) after {time.monotonic() - t0:.1f}s"
            + ("" if png == prev else " (view had not settled)"))
        if cdp.errors:
            log(f"{len(cdp.errors)} console error(s); first: {cdp.errors[0][:300]}")
        rc = 0 if ready_at is not None else 2
    except (RuntimeError, TimeoutError, StopIteration) as e:
        log(f"failed: {e}")
    finally:
        try:
            cdp.call("Browser.close", session=None, timeout=3)
        except Exception:
            pass
        kill_chromium()
    return rc


if __name__ == "__main__":
    sys.exit(main())
