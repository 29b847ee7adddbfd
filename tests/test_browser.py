"""The viewer page in a real headless Chromium (Playwright): upload the 3DMatch pair, register, look at the result.

Needs the `playwright` package (test extra) and a Chromium: Playwright's own download if present, else the
system one (Debian: `apt-get install chromium`, which `make system-deps` does; or set CHROMIUM_PATH). Skips
with the reason when either is missing, when the trained model or the real data is absent. Writes a full-page
screenshot to tests/artifacts/viewer.png.
"""
from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from typing import Iterator

import numpy as np
import pytest

from tests.conftest import ROOT, TRAINED

pytestmark = pytest.mark.realdata
ARTIFACTS = ROOT / "tests" / "artifacts"
PAIR = ("cloud_bin_1.ply", "cloud_bin_0.ply")            # source, target
BACKGROUND = np.array([0x0F, 0x14, 0x20]) / 255.0        # the view's clear colour (service/static/view.js)
# software WebGL in headless mode (no GPU): ANGLE on SwiftShader
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def chromium_candidates() -> list[str | None]:
    """Executables to try in order; None means Playwright's own downloaded browser."""
    out: list[str | None] = []
    if os.environ.get("CHROMIUM_PATH"):
        out.append(os.environ["CHROMIUM_PATH"])
    out.append(None)
    # Debian's /usr/bin/chromium is a shell wrapper around /usr/lib/chromium/chromium
    for path in ("/usr/lib/chromium/chromium", *(shutil.which(n) for n in
                 ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"))):
        if path and os.access(path, os.X_OK) and path not in out:
            out.append(path)
    return out


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    with sync_api.sync_playwright() as p:
        errors = []
        for exe in chromium_candidates():
            try:
                b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
            except Exception as e:  # noqa: BLE001 - missing download, wrong binary: try the next one
                errors.append(f"{exe or 'playwright chromium'}: {str(e).splitlines()[0]}")
                continue
            yield b
            b.close()
            return
        pytest.skip("no Chromium could be launched (apt-get install chromium, `playwright install chromium`, "
                    "or set CHROMIUM_PATH); tried: " + "; ".join(errors))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    if not (TRAINED / "manifest.json").exists():
        pytest.skip(f"trained model not found at {TRAINED}")
    port = free_port()
    log_path = tmp_path_factory.mktemp("server") / "server.log"
    env = {**os.environ, "DIFFREG_MODEL_DIR": str(TRAINED), "DIFFREG_ORT_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(ROOT)}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port)],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                pytest.fail(f"the server exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(base + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"the server was not ready within 60 s:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.3)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def decode_png(data: bytes) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3]


def canvas_pixels(page: object) -> np.ndarray:
    url = page.evaluate("() => document.querySelector('canvas#view').toDataURL('image/png')")
    assert url.startswith("data:image/png;base64,")
    return decode_png(base64.b64decode(url.split(",", 1)[1]))


def wait_for_colours(page: object, timeout_s: float = 15.0) -> np.ndarray:
    """The canvas once both clouds are drawn (the next animation frame may lag on a loaded machine)."""
    t_end = time.monotonic() + timeout_s
    while True:
        img = canvas_pixels(page)
        _, orange, blue = colour_counts(img)
        if (orange > 1000 and blue > 1000) or time.monotonic() > t_end:
            return img
        page.wait_for_timeout(200)


def colour_counts(img: np.ndarray) -> tuple[int, int, int]:
    """(pixels not background, orange-ish pixels, blue-ish pixels)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    not_bg = int((np.abs(img - BACKGROUND).max(-1) > 0.08).sum())
    orange = int(((r > 0.55) & (r - b > 0.3) & (g > 0.2)).sum())
    blue = int(((b > 0.4) & (b - r > 0.25)).sum())
    return not_bg, orange, blue


def test_viewer_registers_the_3dmatch_pair(browser, server, real_dir):
    kitchen = real_dir / "3dmatch_redkitchen"
    page = browser.new_page(viewport={"width": 1440, "height": 1100})
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
    page.on("console", lambda m: problems.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
    try:
        page.goto(server + "/")
        assert page.title() == "diffreg viewer"
        page.wait_for_function("() => document.querySelector('#model').dataset.ready === 'true'", timeout=10_000)
        assert page.locator("canvas#view").is_visible()
        assert page.locator("#register").is_disabled()

        page.set_input_files("#source-file", str(kitchen / PAIR[0]))
        page.set_input_files("#target-file", str(kitchen / PAIR[1]))
        page.wait_for_function("() => ['source', 'target'].every(r => / points · PLY/.test("
                               "document.querySelector(`#${r}-info`).textContent))", timeout=20_000)
        # 268,977 points: over the display limit, so the page shows a thinned cloud
        assert "showing" in page.locator("#source-info").inner_text()
        before = wait_for_colours(page)
        assert colour_counts(before)[1] > 1000 and colour_counts(before)[2] > 1000, "preview not drawn"

        page.click("#register")
        page.wait_for_function("() => document.body.dataset.result === 'ready' || "
                               "!document.querySelector('#error').hidden", timeout=60_000)
        assert page.locator("#error").is_hidden(), page.locator("#error").inner_text()

        # the 4x4 transformation, as shown
        rows = page.locator("#transformation tr")
        assert rows.count() == 4
        shown = np.array([[float(c) for c in rows.nth(i).locator("td").all_inner_texts()] for i in range(4)])
        assert shown.shape == (4, 4)
        np.testing.assert_allclose(shown[3], [0, 0, 0, 1])
        np.testing.assert_allclose(shown[:3, :3] @ shown[:3, :3].T, np.eye(3), atol=1e-4)
        result = page.evaluate("() => window.diffregViewer.state.result")
        np.testing.assert_allclose(shown, np.array(result["transformation"]), atol=1e-6)
        amb = float(page.locator("#ambiguity").inner_text())
        assert 0.0 <= amb <= 1.0
        assert page.locator("#hypotheses tbody tr").count() == len(result["hypotheses"]) >= 1
        assert page.locator("#timings tbody tr").count() >= 5
        steps = result["step_transformations"]
        assert len(steps) == result["num_steps"] >= 1

        # the WebGL canvas shows both clouds (and the correspondence lines)
        after = wait_for_colours(page)
        not_bg, orange, blue = colour_counts(after)
        assert not_bg > 0.02 * after.shape[0] * after.shape[1], f"canvas nearly empty ({not_bg} pixels)"
        assert orange > 1000 and blue > 1000, (orange, blue)

        # step through the DDIM iterations: the source takes the pose of step 1
        page.locator("#step-slider").fill("0")
        assert page.locator("#step-label").inner_text() == f"step 1 / {len(steps)}"
        assert page.locator("#pose-step").is_checked()
        pose = page.evaluate("() => window.diffregViewer.viewer.pose")
        np.testing.assert_allclose(pose, steps[0])
        page.locator("#step-slider").fill(str(len(steps) - 1))
        np.testing.assert_allclose(page.evaluate("() => window.diffregViewer.viewer.pose"), steps[-1])

        # a confidence cut hides the weaker correspondence lines
        total = len(page.evaluate("() => window.diffregViewer.viewer.corr.data"))
        assert page.locator("#corr-count").inner_text() == f"{total} / {total} lines"
        page.locator("#min-confidence").fill("0.25")
        kept = int(page.locator("#corr-count").inner_text().split(" / ")[0])
        assert 0 < kept < total

        page.check("#pose-final")
        np.testing.assert_allclose(page.evaluate("() => window.diffregViewer.viewer.pose"), result["transformation"])
        page.wait_for_timeout(300)   # a frame or two with the final pose
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "viewer.png"), full_page=True)
        assert not problems, problems
    finally:
        page.close()


def test_viewer_shows_problem_json(browser, server, real_dir, tmp_path):
    """A bad upload: the page shows the service's problem+json title and detail."""
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\n4 5 6\n")                 # 2 points: below min_points
    page = browser.new_page()
    try:
        page.goto(server + "/")
        page.set_input_files("#source-file", str(bad))
        page.set_input_files("#target-file", str(real_dir / "3dmatch_redkitchen" / PAIR[1]))
        page.click("#register")
        page.wait_for_selector("#error:not([hidden])", timeout=30_000)
        text = page.locator("#error").inner_text()
        assert "(422)" in text and "source" in text and "request id" in text, text
        assert page.locator("#results").is_hidden()
    finally:
        page.close()


def test_viewer_reads_dropped_files(browser, server, rng):
    """Two files dropped on the page become source and target; XYZ text and NPY are read in the browser with
    the server's rules (header and comment lines skipped), so correspondence indices line up."""
    src = rng.uniform(-1, 1, (500, 3))
    tgt = rng.uniform(-1, 1, (700, 3)).astype("<f4")
    text = "x y z\n# a comment\n" + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in src) + "\n"
    npy = io.BytesIO()
    np.save(npy, tgt)
    page = browser.new_page()
    try:
        page.goto(server + "/")
        page.evaluate("""([text, npy]) => {
            const bin = Uint8Array.from(atob(npy), (c) => c.charCodeAt(0));
            const dt = new DataTransfer();
            dt.items.add(new File([text], 'a.xyz'));
            dt.items.add(new File([bin], 'b.npy'));
            document.dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
        }""", [text, base64.b64encode(npy.getvalue()).decode()])
        page.wait_for_function("() => / points · NPY/.test(document.querySelector('#target-info').textContent)"
                               " && / points · TEXT/.test(document.querySelector('#source-info').textContent)")
        assert "500 points" in page.locator("#source-info").inner_text()
        assert "700 points" in page.locator("#target-info").inner_text()
        got_src = np.array(page.evaluate("() => Array.from(window.diffregViewer.viewer.source.full)")).reshape(-1, 3)
        got_tgt = np.array(page.evaluate("() => Array.from(window.diffregViewer.viewer.target.full)")).reshape(-1, 3)
        np.testing.assert_allclose(got_src, src, atol=1e-6)
        np.testing.assert_array_equal(got_tgt, tgt)
        assert page.locator("#register").is_enabled()
    finally:
        page.close()


def test_static_files_and_page_are_served(server):
    with urllib.request.urlopen(server + "/") as r:
        html = r.read().decode()
        assert r.headers["content-type"].startswith("text/html")
    assert 'id="source-file"' in html and "static/app.js" in html
    for path in ("static/app.js", "static/vendor/three/three.module.min.js", "static/vendor/three/LICENSE"):
        with urllib.request.urlopen(f"{server}/{path}") as r:
            assert r.status == 200
    try:
        urllib.request.urlopen(server + "/static/nope.js")
    except urllib.error.HTTPError as e:
        assert e.code == 404 and json.loads(e.read())["status"] == 404
    else:
        raise AssertionError("expected 404")
