"""The viewer page (viewer.html): what it holds, read without a browser, and how it behaves in headless
Chromium driven over the DevTools protocol (skipped where Chromium is absent).

The run folder is synthetic (numpy only, no simulation): a triangular lattice with an expanding pulse
in frames.npz, three receivers with decaying coda traces, and fit.json written by the `fit` verb.
"""
import base64
import fcntl
import io
import json
import os
import re
import select
import shutil
import subprocess
import time

import numpy as np
import pytest
from PIL import Image

from taichigran import cli
from taichigran.analysis import envelope as env
from taichigran.analysis import rte
from taichigran.errors import UserError
from taichigran.io.runfolder import load_frames
from taichigran.viz import viewer
from taichigran.viz.movie import scale_samples
from taichigran.viz.raster import ColourScale, Raster, field_values, frame_extent

D = 0.7e-3          # grain diameter (m)
NF = 60             # frames
SIZE = 256          # px, longer side of the wavefield


def make_run(path, nx=40, ny=30, nf=NF):
    """frames.npz (a pulse spreading from the centre at 300 m/s, with noise), traces.npz (three receivers, groups
    [0, 1, 1], a 400 kHz coda decaying after its arrival), summary.json."""
    rng = np.random.default_rng(7)
    j, i = np.divmod(np.arange(nx * ny), nx)
    xy = np.stack([(i + 0.5 * (j % 2) + 0.5) * D, (j * np.sqrt(3) / 2 + 0.5) * D], axis=1)
    box = np.array([0.0, 0.0, (nx + 0.5) * D, ((ny - 1) * np.sqrt(3) / 2 + 1) * D])
    src = int(np.argmin(np.hypot(*(xy - box.reshape(2, 2).mean(0)).T)))
    dist = np.hypot(*(xy - xy[src]).T)
    t = np.linspace(0.0, 59e-6, nf)
    amp = 1e-3 * np.exp(-(((dist[None] - 300.0 * t[:, None]) / (1.5 * D)) ** 2))
    unit = (xy - xy[src]) / np.maximum(dist, 1e-12)[:, None]
    vel = (amp[..., None] * unit[None] + 1e-6 * rng.standard_normal((nf, len(xy), 2))).astype(np.float32)
    disp = (np.cumsum(vel, axis=0) * (t[1] - t[0])).astype(np.float32)
    rec = np.array([int(np.argmin(np.hypot(*(xy - xy[src] - off).T))) for off in ([4 * D, 0], [0, 3 * D], [-3 * D, 0])])
    np.savez(path / "frames.npz", t=t, velocity=vel, displacement=disp, xy=xy, radius=np.full(len(xy), D / 2),
             boundary=np.zeros(len(xy), np.int8), source_id=src, receiver_ids=rec, box=box)
    tt = np.arange(1600) * 5e-8
    # amplitude sqrt(E) of Eq. 2's diffuse energy for l = 1.5 mm at 958 m/s on a 400 kHz carrier
    coda = np.sqrt(rte.energy_density(dist[rec][:, None], tt[None, :], 1.5e-3, 958.0))
    tv = 1e-6 * coda[..., None] * np.sin(2 * np.pi * 4e5 * tt[None, :, None] + rng.uniform(0, 6, (3, 1, 2)))
    np.savez(path / "traces.npz", t=tt, velocity=tv, receiver_xy=xy[rec], receiver_grain_xy=xy[rec], receiver_ids=rec,
             receiver_group=[0, 1, 1], receiver_distance=dist[rec], source_xy=xy[src], source_id=src,
             realisation=[0, 0, 0], frequency=4e5)
    summary = {"scene": {"name": "synthetic", "boundary": {"kind": "absorbing"}, "source": {"frequency": 4e5},
                         "receivers": [{"name": "east"}, {"name": "ring"}],
                         "fit": {"model": "free", "velocity": 958.0, "sensitivity": False}},
               "box": box.tolist(), "grain_mass": 1.02e-3, "theory": {"vp_eq10": 1200.0}}
    (path / "summary.json").write_text(json.dumps(summary))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = make_run(tmp_path_factory.mktemp("viewer"))
    assert cli.main(["fit", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def full(run):
    """The page of ``run`` with the default budget, and what it holds."""
    return viewer.build_page(run, size=SIZE)


def page_data(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="data">(.*?)</script>', page, re.S)
    return json.loads(m.group(1))


def png(b64) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))))


def expected_rgb(run, field, k, size=SIZE):
    """The frame as the rasteriser colours it (uint8 [H, W, 3]): what the page must draw."""
    f = load_frames(run)
    raster = Raster(f["xy"], f["radius"], frame_extent(f["xy"], f["radius"], f["box"]), size)
    scale = ColourScale.for_field(field, scale_samples(f, field))
    return scale.palette()[raster.index_image(scale.index(field_values(field, f["velocity"][k], f["displacement"][k])))]


# -- the page without a browser ----------------------------------------------------------------------

def test_page_holds_every_frame_and_field_exactly(run, full):
    page, info = full
    data = page_data(page)
    f = load_frames(run)
    assert info["frames"] == NF and data["frames"] == list(range(NF)) and not data["notes"]
    assert [F["name"] for F in data["fields"]] == list(viewer.VIEW_FIELDS)
    raster = Raster(f["xy"], f["radius"], frame_extent(f["xy"], f["radius"], f["box"]), SIZE)
    ids = png(data["pixels"]).astype(np.int64)
    assert np.array_equal((ids[..., 0] << 16) | (ids[..., 1] << 8) | ids[..., 2], raster.ids)
    for F in data["fields"]:
        scale = ColourScale.for_field(F["name"], scale_samples(f, F["name"]))
        want = np.stack([scale.index(field_values(F["name"], f["velocity"][k], f["displacement"][k]))
                         for k in range(NF)])
        got = png(F["png"]).reshape(NF, -1)[:, :raster.n]
        assert np.array_equal(got, want), F["name"]
    assert not re.search(r"https?://|src=\"(?!data:)", page), "the page must fetch nothing"


def test_budget_keeps_every_kth_frame_and_says_so(run, full):
    page, info = full
    data = page_data(page)
    fixed = len(viewer._page({**data, "fields": [], "t": [], "frames": [], "notes": []}).encode()) + 2000
    frames = info["bytes"] - fixed    # bytes of all six fields' frames
    budget = fixed + int(0.6 * frames)
    page, info = viewer.build_page(run, size=SIZE, budget=budget)
    assert info["bytes"] <= budget and info["fields"] == list(viewer.VIEW_FIELDS)
    data = page_data(page)
    k = data["frames"][1]
    assert k > 1 and data["frames"] == list(range(0, NF, k)) and len(data["t"]) == info["frames"]
    assert any(f"every {k}" in n and f"of {NF}" in n for n in data["notes"])
    page, info = viewer.build_page(run, size=SIZE, budget=fixed + frames // 4)
    kept = info["fields"]
    assert info["bytes"] <= fixed + frames // 4 and kept == list(viewer.VIEW_FIELDS[:len(kept)])
    assert 1 <= len(kept) < len(viewer.VIEW_FIELDS) and (info["frames"] >= viewer.MIN_FRAMES or len(kept) == 1)
    assert any(n.startswith("fields ") and "u_y" in n for n in info["notes"])
    with pytest.raises(UserError, match="budget"):
        viewer.build_page(run, size=SIZE, budget=fixed // 2)


def test_fit_numbers_and_curve_reproduce_fit_json(run, full):
    fit = json.loads((run / "fit.json").read_text())
    data = page_data(full[0])
    tr = np.load(run / "traces.npz")
    t = tr["t"]
    dt = t[1] - t[0]
    energy = env.envelope(tr["velocity"], dt, mass=1.02e-3)
    for entry, shown in zip(fit["groups"], data["fit"]["groups"]):
        assert shown["name"] == entry["name"] and shown["members"] == ([0] if entry["group"] == 0 else [1, 2])
        f, m = entry["fits"]["free"], shown["models"][0]
        assert m["mean_free_path"] == f["mean_free_path"] and m["interval"] == f["interval"]
        # the drawn curve is W E(l) of the fit: its log misfit on the fit's samples is fit.json's
        idx = shown["members"]
        n = env.smoothing_samples(f["smoothing"], dt)
        smooth = env.moving_average(energy[idx].mean(0), n)
        keep = np.flatnonzero((t >= f["window"][0]) & (t <= f["window"][1]) & (smooth > 0))[::max(1, n // 4)]
        geometry = {"distances": tr["receiver_distance"][idx]}
        curve = viewer.fit_model(f, t[keep], geometry, dt)
        assert np.sqrt(np.mean(np.log(smooth[keep] / curve) ** 2)) == pytest.approx(f["misfit"], rel=1e-6)


@pytest.fixture(scope="module")
def bare(run, tmp_path_factory):
    """A run folder with frames.npz only: the page shows the wavefield alone."""
    path = tmp_path_factory.mktemp("bare")
    shutil.copy(run / "frames.npz", path / "frames.npz")
    return path


def test_page_of_frames_alone(bare):
    data = page_data(viewer.build_page(bare, size=SIZE)[0])
    assert data["traces"] is None and data["fit"] is None and len(data["t"]) == NF


def test_write_viewer_and_render_verb(run, tmp_path, capsys):
    out = viewer.write_viewer(run, out=tmp_path / "v.html", size=SIZE)
    assert out.stat().st_size < viewer.DEFAULT_BUDGET and "viewer:" in capsys.readouterr().err
    with pytest.raises(UserError, match="frames.npz"):
        viewer.build_page(tmp_path)
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    assert cli.main(["render", str(folder), "--format", "html", "--size", "128", "--budget", "0.3", "--quiet"]) == 0
    page = (folder / "viewer.html").read_text()
    assert len(page.encode()) <= 0.3e6 and page_data(page)["width"] == 128
    assert cli.main(["render", str(folder), "--format", "html", "--budget", "0.01"]) == 2
    assert "budget" in capsys.readouterr().err


SCENE = """name = "tiny"
[packing]
width = 8.0e-3
height = 6.0e-3
[source]
position = [4.0e-3, 3.0e-3]
[[receivers]]
position = [6.0e-3, 3.0e-3]
[run]
duration = 8e-6
arch = "cpu"
[output]
frame_interval = 1e-6
"""


def test_scene_writes_the_viewer_beside_the_movie(tmp_path):
    (tmp_path / "tiny.toml").write_text(SCENE)
    assert cli.main(["scene", str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert (tmp_path / "run" / "movie_vmag.gif").is_file()
    data = page_data((tmp_path / "run" / "viewer.html").read_text())
    assert data["title"] == "tiny" and len(data["t"]) == len(np.load(tmp_path / "run" / "frames.npz")["t"])


# -- the page in headless Chromium --------------------------------------------------------------------

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


class DevTools:
    """Headless Chromium over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON
    messages ending in NUL, commands on fd 3, replies and events on fd 4); standard library only."""

    def __init__(self, exe, profile):
        # the child's ends above fd 9, so that bash's 3<&N 4>&M cannot overwrite one with the other
        low_r, self.cmd_w = os.pipe()
        self.out_r, low_w = os.pipe()
        cmd_r, out_w = fcntl.fcntl(low_r, fcntl.F_DUPFD, 10), fcntl.fcntl(low_w, fcntl.F_DUPFD, 10)
        os.close(low_r)
        os.close(low_w)
        args = ["--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe", "--no-first-run",
                "--hide-scrollbars", "--mute-audio", f"--user-data-dir={profile}", "about:blank"]
        self.proc = subprocess.Popen(["bash", "-c", f'exec "$0" "$@" 3<&{cmd_r} 4>&{out_w}', exe, *args],
                                     pass_fds=(cmd_r, out_w), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(cmd_r)
        os.close(out_w)
        self.buf, self.next_id, self.events, self.session = b"", 0, [], None

    def send(self, method, timeout=15.0, **params):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if self.session and not method.startswith("Target."):
            msg["sessionId"] = self.session
        os.write(self.cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            if "method" in reply:
                self.events.append(reply)

    def _read(self, deadline):
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.out_r], [], [], left)[0]:
                raise TimeoutError("Chromium did not answer")
            chunk = os.read(self.out_r, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed the pipe")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def js(self, expression):
        r = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def open(self, url, width=1000, height=1200):
        target = self.send("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Runtime", "Log", "Page", "Network"):
            self.send(f"{domain}.enable")
        self.send("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        self.send("Page.navigate", url=url)
        deadline = time.monotonic() + 15
        while self.js("document.body && document.body.dataset.ready") != "1":
            assert time.monotonic() < deadline, f"page not ready: {self.js('document.body.innerText')}"
            time.sleep(0.05)

    def errors(self):
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e["method"] == "Runtime.exceptionThrown":
                out.append(p["exceptionDetails"].get("exception", {}).get("description", str(p)))
            elif e["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(str(p.get("args")))
            elif e["method"] == "Log.entryAdded" and p["entry"].get("level") == "error":
                out.append(p["entry"].get("text"))
        return out

    def requests(self):
        return [e["params"]["request"]["url"] for e in self.events if e["method"] == "Network.requestWillBeSent"]

    def close(self):
        self.proc.kill()
        self.proc.wait()
        os.close(self.cmd_w)
        os.close(self.out_r)


# the wavefield image inside the canvas, as a PNG data URL (margins M of the page's script)
WAVE_PIXELS = """(() => { const c = document.createElement('canvas'), w = D.width, h = D.height;
  c.width = w; c.height = h;
  c.getContext('2d').drawImage(document.getElementById('wave'), M.left, M.top, w, h, 0, 0, w, h);
  return c.toDataURL('image/png'); })()"""


@pytest.fixture(scope="module")
def browser(run, full, tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Chromium not found (Debian: apt-get install chromium); the viewer's browser test needs it")
    page = tmp_path_factory.mktemp("page") / "viewer.html"
    page.write_text(full[0], encoding="utf-8")
    b = DevTools(CHROMIUM, tmp_path_factory.mktemp("chromium-profile"))
    try:
        b.open(page.resolve().as_uri())
        yield b
    finally:
        b.close()


def shown(b) -> np.ndarray:
    return png(b.js(WAVE_PIXELS).split(",", 1)[1])[..., :3]


def unmarked(b):
    """Pixels of the wavefield away from the source and receiver marks (the marks are drawn on top)."""
    h, w = b.js("[D.height, D.width]")
    yy, xx = np.mgrid[:h, :w] + 0.5
    keep = np.ones((h, w), bool)
    for x, y in b.js("[D.source_pixel].concat(D.traces.pixel)"):
        keep &= np.hypot(xx - x, yy - y) > 10
    return keep


def test_browser_draws_the_rasterised_frame(browser, run, tmp_path):
    shot = base64.b64decode(browser.send("Page.captureScreenshot", format="png")["data"])
    (tmp_path / "viewer.png").write_bytes(shot)
    assert Image.open(io.BytesIO(shot)).size == (1000, 1200)
    keep = unmarked(browser)
    for k in (0, 12):
        set_control(browser, "slider", k, "input")
        assert browser.js("document.body.dataset.frame") == str(k)
        assert np.array_equal(shown(browser)[keep], expected_rgb(run, "vmag", k)[keep]), f"frame {k}"
    assert browser.errors() == [] and browser.js("document.getElementById('error').textContent") == ""
    assert all(u.startswith(("file:", "data:")) for u in browser.requests()), browser.requests()


def set_control(b, name, value, event):
    """Set the page's control ``name`` as a user does: its value, then the event it fires."""
    b.js(f"(() => {{ const e = document.getElementById('{name}'); e.value = {value};"
         f" e.dispatchEvent(new Event('{event}')); }})()")


def test_browser_slider_keys_field_and_receiver_click(browser, run):
    set_control(browser, "slider", 3, "input")
    before = shown(browser)
    for key, code in (("ArrowRight", 39), ("ArrowRight", 39)):
        for kind in ("keyDown", "keyUp"):
            browser.send("Input.dispatchKeyEvent", type=kind, key=key, code=key, windowsVirtualKeyCode=code)
    assert browser.js("document.body.dataset.frame") == "5"
    assert not np.array_equal(shown(browser), before), "the frame did not change"
    set_control(browser, "field", 1, "change")
    keep = unmarked(browser)
    assert np.array_equal(shown(browser)[keep], expected_rgb(run, "vx", 5)[keep])
    x, y = browser.js("(() => { const b = document.getElementById('wave').getBoundingClientRect();"
                      " return [b.left + M.left + D.traces.pixel[2][0], b.top + M.top + D.traces.pixel[2][1]]; })()")
    for kind in ("mousePressed", "mouseReleased"):
        browser.send("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
    assert browser.js("document.body.dataset.receiver") == "2"
    assert browser.js("document.getElementById('receiver').value") == "2"
    assert "ring" in browser.js("document.querySelector('#fit tr.sel').textContent")
    table = browser.js("document.getElementById('fit').innerText")
    for g in json.loads((run / "fit.json").read_text())["groups"]:   # l and its interval, in mm
        assert all(f"{1e3 * x:#.3g}" in table for x in [g["mean_free_path"], *g["interval"]]), table
    assert browser.errors() == []


def test_browser_page_of_frames_alone(browser, bare):
    browser.open(viewer.write_viewer(bare, size=SIZE, progress=False).resolve().as_uri())
    assert browser.js("document.getElementById('trace').style.display") == "none"
    set_control(browser, "slider", 7, "input")
    assert browser.js("document.body.dataset.frame") == "7" and browser.errors() == []
