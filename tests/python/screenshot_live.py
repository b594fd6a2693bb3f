"""Opens the recorder's live page in headless Chromium while an episode runs, waits until it has
drawn the map of a later tick, checks what it shows, and saves a screenshot (PNG).

    python screenshot_live.py URL OUT.png [--until-tick N]

Chromium is driven over the DevTools protocol (CDP) with `websockets`; it runs with a fresh
profile and no background networking (this machine's network is closed). Prints one JSON line:
what the page exposes in `window.ridematch`, and the stats table's text.
"""

import argparse
import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request

from websockets.sync.client import connect

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--hide-scrollbars", "--window-size=1280,800",
]


def page_target(port, deadline):
    """The DevTools WebSocket of Chromium's first page."""
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.load(r) if t["type"] == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit("Chromium's DevTools never answered")
        time.sleep(0.2)


class Cdp:
    def __init__(self, url):
        self.ws = connect(url, max_size=None)
        self.next_id = 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv(timeout=30))
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise SystemExit(f"{method}: {m['error']}")
                return m["result"]

    def evaluate(self, expression):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r["result"].get("value")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--until-tick", type=int, default=60)
    ap.add_argument("--timeout", type=float, default=60)
    args = ap.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        raise SystemExit("no chromium (Debian's package `chromium`; launch_scripts/test.sh installs it)")
    deadline = time.monotonic() + args.timeout
    # Chromium's helper processes may still write into the profile as it goes: ignore that.
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        port = 9222
        proc = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={port}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            cdp = Cdp(page_target(port, deadline))
            cdp.call("Page.enable")
            cdp.call("Page.navigate", url=args.url)
            seen = None
            while time.monotonic() < deadline:
                seen = cdp.evaluate("JSON.stringify(window.ridematch || null)")
                seen = json.loads(seen) if seen else None
                if seen and seen["mapTick"] >= args.until_tick and seen["statsTick"] >= args.until_tick:
                    break
                time.sleep(0.2)
            else:
                raise SystemExit(f"the page never drew tick {args.until_tick}: {seen}")
            table = cdp.evaluate("document.getElementById('stats').innerText")
            legend = cdp.evaluate("document.getElementById('legend').innerText")
            shot = cdp.call("Page.captureScreenshot", format="png")
            with open(args.out, "wb") as f:
                f.write(base64.b64decode(shot["data"]))
            print(json.dumps({"ridematch": seen, "stats": table, "legend": legend}))
        finally:
            # Chromium and every helper process it started (its own session).
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


if __name__ == "__main__":
    main()
