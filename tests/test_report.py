"""The quality report (issue 16) on a short synthetic walk, with and without ground truth.

``batch.py --json --report --truth`` runs the pipeline once and writes the report with Workbench
stills; the same result read back from its JSON gives the report without truth (the pure-Python
path, no renders). The report must hold every section, embed every image, and show the JSON's
numbers (scores recomputed here from the JSON and the ground truth). Then a real browser
(Debian's chromium, headless, through playwright) loads both reports and the index page: no
console errors, every image decodes, the screenshot is not blank, the sections and the numbers
are in the page's DOM. The browser test is skipped only when chromium cannot be found.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

import batch
from core.capture.meshes import open_capture
from core.formats.result import read_result
from core.output import evaluate, report
from core.synthetic import captures as synthetic

pytestmark = pytest.mark.blender
pytest.importorskip("bpy")

FRAMES = 12
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync"]


class Page(HTMLParser):
    """Sections, images, table cells (``data-key``/``data-value`` per row) and cards."""

    def __init__(self, text: str):
        super().__init__()
        self.sections, self.images, self.tables, self.cards = [], [], {}, {}
        self.links, self._table, self._row, self._card, self._td = [], None, None, None, None
        self.data_json = None
        self._script = False
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a.get("id"))
        elif tag == "img":
            self.images.append(a.get("src", ""))
        elif tag == "link" or tag == "a":
            self.links.append(a.get("href", ""))
        elif tag == "table":
            self._table = self.tables.setdefault(a.get("class", ""), [])
        elif tag == "tr" and self._table is not None:
            self._row = {"cells": []}
            self._table.append(self._row)
        elif tag == "td" and self._row is not None:
            self._td = a
            self._row["cells"].append([a, ""])
        elif tag == "div" and "data-card" in a:
            self._card = a["data-card"]
        elif tag == "script" and a.get("id") == "report-data":
            self._script = True

    def handle_endtag(self, tag):
        if tag == "table":
            self._table = None
        elif tag == "tr":
            self._row = None
        elif tag == "td":
            self._td = None
        elif tag == "div":
            self._card = None
        elif tag == "script":
            self._script = False

    def handle_data(self, data):
        if self._td is not None and self._row is not None:
            self._row["cells"][-1][1] += data
        if self._card is not None:
            self.cards[self._card] = data
        if self._script:
            self.data_json = json.loads(data)

    def rows(self, table: str) -> list:
        """Each body row as {data-key or column number: (data-value or text, text)}."""
        out = []
        for row in self.tables.get(table, []):
            if not row["cells"]:
                continue
            cells = {}
            for k, (attrs, text) in enumerate(row["cells"]):
                cells[attrs.get("data-key", k)] = (attrs.get("data-value", text), text.strip())
            out.append(cells)
        return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    synthetic.write_capture(out / "capture", synthetic.walk(frames=FRAMES), jobs=2)
    paths = {"meshes": out / "capture" / "meshes", "truth": out / "capture" / "ground_truth.json",
             "json": out / "result.json", "report": out / "report.html",
             "plain": out / "plain.html", "index": out / "index.html"}
    stdout, stderr = io.StringIO(), io.StringIO()
    status = batch.main(["batch.py", "--meshes", str(paths["meshes"]), "--json",
                         str(paths["json"]), "--report", str(paths["report"]), "--truth",
                         str(paths["truth"]), "--jobs", "2"], out=stdout, err=stderr)
    assert status == 0, stderr.getvalue()
    result = read_result(paths["json"])
    report.write_report(paths["plain"], result)
    report.write_index(paths["index"], [
        {"name": "walk", "report": paths["report"], "r_detection": 0.5, "e_dist": 0.0123,
         "joints": 24, "frames": FRAMES, "seconds": 12.5},
        {"name": "walk (no truth)", "report": paths["plain"]}])
    return {"paths": paths, "result": result, "json": json.loads(paths["json"].read_text()),
            "truth": evaluate.read_ground_truth(paths["truth"]), "stdout": stdout.getvalue()}


def close(shown, exact, digits):
    """A cell's exact value equals ``exact`` (the JSON rounds positions to micrometres) and its
    text is that value to ``digits``."""
    value, text = shown
    assert float(value) == pytest.approx(exact, abs=1e-5)
    assert abs(float(text) - exact) <= 0.5 * 10 ** -digits + 1e-5


def test_every_section_with_truth_and_all_but_truth_without(run):
    page = Page(run["paths"]["report"].read_text())
    plain = Page(run["paths"]["plain"].read_text())
    assert page.sections == list(report.SECTIONS)
    assert plain.sections == [s for s in report.SECTIONS if s != "truth"]
    # Workbench stills in the batch report; the pure-Python report says it has none
    assert "Without Blender" not in run["paths"]["report"].read_text()
    assert "Without Blender" in run["paths"]["plain"].read_text()


def test_images_are_embedded_pngs_and_nothing_is_fetched(run):
    from PIL import Image
    for name, minimum in (("report", 6 + report.WORST_FRAMES), ("plain", 6)):
        page = Page(run["paths"][name].read_text())
        assert len(page.images) >= minimum
        for src in page.images:
            assert src.startswith("data:image/png;base64,")
            image = Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1])))
            assert image.size[0] > 100 and image.size[1] > 100
            assert np.asarray(image.convert("L"), float).std() > 5.0  # not a blank picture
        assert all(link.startswith("data:") for link in page.links)


def test_truth_figures_equal_the_scores_of_the_json(run):
    page = Page(run["paths"]["report"].read_text())
    score = evaluate.score_sequence(run["result"], run["truth"])
    means = {row[0][1]: row for row in page.rows("means")}
    assert set(means) == {"all", "coherent", "contact"}
    for subset, row in means.items():
        m = score.mean(subset)
        assert int(row[1][1]) == m["frames"]
        if m["frames"]:
            close(row["r_detection"], m["r_detection"], 3)
            close(row["e_dist"], m["e_dist"], 4)
            close(row["chamfer"], m["chamfer"], 4)
    assert page.cards["R_detection"] == f"{score.mean()['r_detection']:.3f}"
    assert page.cards["E_dist"] == f"{score.mean()['e_dist']:.4f}"
    per_frame = page.rows("per-frame")
    assert [int(r[0][1]) for r in per_frame] == run["truth"].frames
    for row, s in zip(per_frame, score.per_frame):
        close(row["r_detection"], s.r_detection, 3)
        close(row["e_dist"], s.e_dist, 4)
    joints = evaluate.score_joints(run["result"], run["truth"])
    per_joint = page.rows("per-joint")
    assert [r[0][1] for r in per_joint] == run["truth"].joint_names
    for m, row in enumerate(per_joint):
        close(row["detected"], joints.detected[:, m].mean(), 3)
        close(row["e_dist"], joints.e_dist[:, m].mean(), 4)
    # the worst frames are those with the largest E_dist
    worst = page.data_json["truth"]["worst_frames"]
    e = np.array([s.e_dist for s in score.per_frame])
    assert sorted(e[[run["truth"].frames.index(f) for f in worst]]) == sorted(e)[-len(worst):]
    assert f"{score.mean()['r_detection']:.3f}" in run["stdout"]  # batch printed the same


def test_run_timeline_and_confidence_equal_the_json(run):
    data = run["json"]
    for name in ("report", "plain"):
        page = Page(run["paths"][name].read_text())
        embedded = page.data_json
        assert embedded["frames"] == data["frames"]
        assert embedded["joints"] == [j["name"] for j in data["joints"]]
        assert embedded["topology"] == data["topology"]
        assert embedded["rest_frame"] == data["rest_frame"]
        intervals = page.rows("intervals")
        assert [(int(r[1][1]), int(r[2][1]), r[3][1] == "yes") for r in intervals] == \
            [(i["start"], i["end"], i["coherent"]) for i in data["intervals"]]
        weights = np.array(data["observation_weights"])
        observed = (weights > 0) & ~np.array(data["rejected"], bool)
        rows = page.rows("confidence")
        assert [r[0][1] for r in rows] == embedded["joints"]
        for j, row in enumerate(rows):
            close(row["observed"], observed[:, j].mean(), 3)
            close(row["coherent"], (weights[:, j] >= 1.0).mean(), 3)
        stages = {r[0][1]: r for r in page.rows("timings")}
        assert list(stages) == list(data["timings"]["stages"])
        for stage, row in stages.items():
            close(row[stage], data["timings"]["stages"][stage], 2)
        bones = page.rows("bones")
        assert len(bones) == len(data["joints"]) - 1
        for row in bones:  # one fixed length per bone on every frame
            assert float(row[2][0]) < 1e-5
    capture = open_capture(str(run["paths"]["meshes"]))
    digest = hashlib.sha1()
    for i in range(len(capture.frames)):
        digest.update(str(capture.fingerprint(i)).encode())
    assert data["input"]["fingerprint"] == digest.hexdigest()
    assert digest.hexdigest() in run["paths"]["report"].read_text()


def test_observation_weights_and_lengths_in_the_json(run):
    data = run["json"]
    n_f, n_j = len(data["frames"]), len(data["joints"])
    weights = np.array(data["observation_weights"])
    assert weights.shape == (n_f, n_j) and weights.min() >= 0 and weights.max() <= 1
    filled = np.array(data["filled"], bool)
    rejected = np.array(data["rejected"], bool)
    assert np.all(filled[weights <= 0]) and np.all(filled[rejected])  # never observed: filled
    lengths = np.array([[np.nan if v is None else v for v in row]
                        for row in data["observed_lengths"]])
    assert np.all(np.isnan(lengths[:, 0]))  # the root has no bone
    fitted = run["result"].bone_lengths()[0]
    seen = np.isfinite(lengths[:, 1:])
    assert seen.mean() > 0.5  # a walk in view: most bones are observed on most frames
    # the fit's bone lengths are robust statistics of the observed ones
    observed = [np.median(lengths[:, j][np.isfinite(lengths[:, j])])
                for j in range(1, n_j) if seen[:, j - 1].any()]
    fitted = [fitted[j] for j in range(1, n_j) if seen[:, j - 1].any()]
    assert np.median(np.abs(np.subtract(observed, fitted)) / fitted) < 0.1


def test_index_links_the_reports(run):
    page = Page(run["paths"]["index"].read_text())
    assert page.links[1:] == ["report.html", "plain.html"]
    rows = page.rows("index")
    close(rows[0]["r_detection"], 0.5, 3)
    close(rows[0]["e_dist"], 0.0123, 4)
    assert rows[1]["r_detection"] == ("", "-")


def test_truth_file_missing_exits_2_with_one_line(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    status = batch.main(["batch.py", "--meshes", str(tmp_path / "m"), "--report",
                         str(tmp_path / "r.html"), "--truth", str(tmp_path / "none.json")])
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"batch.py: --truth: {tmp_path / 'none.json'} not found"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


# ---------------------------------------------------------------------------------------------
# in a real browser

def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("chromium not found (Debian's chromium package; .ci/run installs it)")
    return path


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    executable = chromium()
    from playwright.sync_api import sync_playwright
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile), executable_path=executable, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1100, "height": 900})
        yield context
        context.close()


def load(browser, path: Path) -> dict:
    page = browser.new_page()
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: errors.append(f"failed: {r.url}"))
    page.goto(path.resolve().as_uri(), wait_until="load")
    images = page.evaluate("Array.from(document.images).map(i => "
                           "[i.complete, i.naturalWidth, i.naturalHeight])")
    sections = page.evaluate("Array.from(document.querySelectorAll('section')).map(s => s.id)")
    cells = page.evaluate("Array.from(document.querySelectorAll('table.means tr')).map(r => "
                          "Array.from(r.querySelectorAll('td')).map(c => "
                          "[c.dataset.key || '', c.dataset.value || c.textContent]))")
    shot = page.screenshot(full_page=True)
    page.close()
    return {"errors": errors, "images": images, "sections": sections, "means": cells,
            "shot": shot}


def test_reports_load_in_chromium(run, browser):
    from PIL import Image
    score = evaluate.score_sequence(run["result"], run["truth"])
    for name in ("report", "plain", "index"):
        seen = load(browser, run["paths"][name])
        assert seen["errors"] == []
        for complete, width, height in seen["images"]:
            assert complete and width > 0 and height > 0
        shot = np.asarray(Image.open(io.BytesIO(seen["shot"])).convert("L"), float)
        assert shot.shape[0] > 900 if name != "index" else shot.shape[0] > 100
        assert shot.std() > 10.0  # text, tables and figures, not a blank page
        if name == "report":
            assert seen["sections"] == list(report.SECTIONS)
            assert len(seen["images"]) >= 6 + report.WORST_FRAMES
            dom = {row[0][1]: dict(row[1:]) for row in seen["means"] if row}
            for subset in ("all", "coherent"):
                assert float(dom[subset]["r_detection"]) == pytest.approx(
                    score.mean(subset)["r_detection"], abs=1e-5)
                assert float(dom[subset]["e_dist"]) == pytest.approx(
                    score.mean(subset)["e_dist"], abs=1e-5)
        elif name == "plain":
            assert seen["sections"] == [s for s in report.SECTIONS if s != "truth"]
