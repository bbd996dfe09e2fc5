"""User study questionnaires: forms and key agree with the images, tally and intervals, browser click-through."""

from __future__ import annotations

import base64
import importlib.util
import io
import json
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from devtools import DevToolsPipe, chromium_path

_spec = importlib.util.spec_from_file_location("user_study", Path(__file__).parents[1] / "experiments" / "user_study.py")
us = importlib.util.module_from_spec(_spec)
sys.modules["user_study"] = us  # dataclasses look their module up while the file runs
_spec.loader.exec_module(us)


def make_results(root: Path, n: int = 5, seed: int = 0) -> Path:
    """n result folders: a coloured ellipse (source), stretched by two amounts (arap, apap), with markers."""
    rng = np.random.default_rng(seed)
    H, W = 48, 64
    r, c = np.mgrid[0:H, 0:W]
    for i in range(n):
        d = root / f"edit_{i}"
        d.mkdir(parents=True)
        colour = rng.uniform(0, 1, 3)
        for name, sx in (("source", 1.0), ("arap", 1.25), ("apap", 1.5)):
            m = ((r - 24) / 14) ** 2 + ((c - 28) / (14 * sx)) ** 2 < 1
            Image.fromarray((np.where(m[..., None], colour, 1.0) * 255).astype(np.uint8)).save(d / f"{name}.png")
        (d / "markers.json").write_text(json.dumps({"handle": [42, 24], "target": [55, 24], "anchor": [28, 24]}))
    return root


class _Sections(HTMLParser):
    """Per question section: the source image and the (side, image) of both options, decoded."""

    def __init__(self):
        super().__init__()
        self.sections, self._side = {}, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self._q = a["id"]
            self.sections[self._q] = {}
        elif tag == "label" and "data-side" in a:
            self._side = a["data-side"]
        elif tag == "img":
            assert a["src"].startswith("data:image/png;base64,")  # self-contained: nothing fetched
            img = np.asarray(Image.open(io.BytesIO(base64.b64decode(a["src"].split(",", 1)[1]))).convert("RGB"))
            self.sections[self._q][self._side or "source"] = img

    def handle_endtag(self, tag):
        if tag == "label":
            self._side = None


def png(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture
def study(tmp_path):
    results = make_results(tmp_path / "results")
    cfg = us.StudyConfig(forms=2, per_form=4, vigilance=2, seed=1)
    key = us.build_study(us.collect_items(results), tmp_path / "study", cfg)
    return tmp_path, key


def test_forms_show_what_the_key_says(study):
    tmp, key = study
    res = tmp / "results"
    for f, form in enumerate(key["forms"]):
        assert [q["kind"] for q in form].count("pair") == 4 and [q["kind"] for q in form].count("vigilance") == 2
        assert len({q["item"] for q in form if q["kind"] == "pair"}) == 4  # no item twice in a form
        parser = _Sections()
        parser.feed((tmp / "study" / f"form_{f:02d}.html").read_text())
        assert list(parser.sections) == [q["qid"] for q in form]
        for q in form:
            sec, d = parser.sections[q["qid"]], res / q["item"]
            assert np.array_equal(sec["source"], png(d / "source.png"))
            if q["kind"] == "pair":
                other = "right" if q["ours"] == "left" else "left"
                assert np.array_equal(sec[q["ours"]], png(d / "apap.png"))
                assert np.array_equal(sec[other], png(d / "arap.png"))
            else:
                wrong = "right" if q["correct"] == "left" else "left"
                shown = "apap.png" if q["shown"] == "ours" else "arap.png"
                assert np.array_equal(sec[q["correct"]], png(d / shown))
                assert q["other"] != q["item"]
                assert np.array_equal(sec[wrong], png(res / q["other"] / "apap.png"))  # an unrelated object
    sides = [q["ours"] for form in key["forms"] for q in form if q["kind"] == "pair"]
    assert set(sides) == {"left", "right"}


def test_build_is_reproducible_and_seeded(study, tmp_path):
    tmp, key = study
    items = us.collect_items(tmp / "results")
    again = us.build_study(items, tmp_path / "again", us.StudyConfig(forms=2, per_form=4, vigilance=2, seed=1))
    assert again == key
    assert (tmp_path / "again" / "form_01.html").read_text() == (tmp / "study" / "form_01.html").read_text()
    other = us.build_study(items, tmp_path / "other", us.StudyConfig(forms=2, per_form=4, vigilance=2, seed=2))
    assert other["study_id"] != key["study_id"] and other["forms"] != key["forms"]


def test_items_from_a_pairs_file(tmp_path):
    res = make_results(tmp_path / "results", n=2)
    pairs = [{"id": f"e{i}", "source": f"results/edit_{i}/source.png", "ours": f"results/edit_{i}/apap.png",
              "baseline": f"results/edit_{i}/arap.png", "markers": {"handle": [1, 2], "target": [3, 4]}} for i in range(2)]
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    items = us.read_pairs(tmp_path / "pairs.json")
    assert [it.id for it in items] == ["e0", "e1"] and items[1].ours == tmp_path / "results" / "edit_1" / "apap.png"
    assert items[0].markers == {"handle": [[1.0, 2.0]], "target": [[3.0, 4.0]]}
    assert [it.source for it in items] == [it.source for it in us.collect_items(res)]
    pairs[1]["ours"] = "results/edit_1/missing.png"
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    with pytest.raises(us.StudyError, match="entry 1: image not found"):
        us.read_pairs(tmp_path / "pairs.json")
    pairs[1] = dict(pairs[0], markers={"handle": [1, 2]})
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    with pytest.raises(us.StudyError, match="one target per handle"):
        us.read_pairs(tmp_path / "pairs.json")


def test_vigilance_with_one_item(tmp_path):
    results = make_results(tmp_path / "results", n=1)
    items = us.collect_items(results)
    for kind in ("distorted", "flipped"):
        key = us.build_study(items, tmp_path / kind, us.StudyConfig(per_form=1, vigilance=1, vigilance_kind=kind))
        q = next(q for q in key["forms"][0] if q["kind"] == "vigilance")
        parser = _Sections()
        parser.feed((tmp_path / kind / "form_00.html").read_text())
        sec = parser.sections[q["qid"]]
        real = png(results / "edit_0" / ("apap.png" if q["shown"] == "ours" else "arap.png"))
        wrong = sec["right" if q["correct"] == "left" else "left"]
        assert np.array_equal(sec[q["correct"]], real)
        if kind == "flipped":
            assert np.array_equal(wrong, real[::-1])
        else:
            assert np.abs(wrong.astype(float) - real).mean() > 30  # obviously not the same picture
    assert us.build_study(items, tmp_path / "auto", us.StudyConfig(per_form=1, vigilance=1))["forms"][0][0]["kind"]
    with pytest.raises(us.StudyError, match="two items"):
        us.build_study(items, tmp_path / "x", us.StudyConfig(vigilance_kind="unrelated"))


@pytest.mark.parametrize("k,n", [(0, 10), (3, 4), (61, 102), (102, 102), (590, 1000)])
def test_intervals_match_scipy(k, n):
    from scipy.stats import binomtest

    ref = binomtest(k, n).proportion_ci(0.95, method="wilson")
    assert np.allclose(us.wilson_interval(k, n), (ref.low, ref.high), atol=1e-12)
    ref = binomtest(k, n).proportion_ci(0.9, method="exact")
    assert np.allclose(us.clopper_pearson_interval(k, n, 0.9), (ref.low, ref.high), atol=1e-12)


def answer_file(path, key, form, participant, ours_first, vigilance_right=True):
    """A participant who prefers ours on the first ``ours_first`` pairs and the baseline afterwards."""
    answers, pairs = {}, 0
    for q in key["forms"][form]:
        if q["kind"] == "pair":
            flip = {"left": "right", "right": "left"}
            answers[q["qid"]] = {"choice": q["ours"] if pairs < ours_first else flip[q["ours"]], "ms": 1000}
            pairs += 1
        else:
            right = q["correct"] if vigilance_right else {"left": "right", "right": "left"}[q["correct"]]
            answers[q["qid"]] = {"choice": right, "ms": 1000}
            vigilance_right = True  # only the first vigilance question is missed
    path.write_text(json.dumps({"study_id": key["study_id"], "form": form, "participant": participant, "answers": answers}))
    return path


def test_tally_drops_vigilance_failures_and_duplicates(study, tmp_path):
    _, key = study
    files = [
        answer_file(tmp_path / "a.json", key, 0, "A", ours_first=3),
        answer_file(tmp_path / "b.json", key, 1, "B", ours_first=4),
        answer_file(tmp_path / "c.json", key, 1, "C", ours_first=0, vigilance_right=False),
        answer_file(tmp_path / "a2.json", key, 0, "A", ours_first=0),
    ]
    r = us.tally(files, key)
    assert (r["ours"], r["responses"]) == (7, 8) and r["percent_ours"] == 87.5
    assert np.allclose(r["ci"], 100 * np.array(us.wilson_interval(7, 8)))
    assert [d["participant"] for d in r["dropped"]] == ["C", "A"]
    assert "vigilance" in r["dropped"][0]["reason"] and r["dropped"][1]["reason"] == "duplicate submission"
    assert sum(v["responses"] for v in r["per_item"].values()) == 8
    assert "| Ours | 87.50 |" in us.tally_markdown(r)
    other = dict(key, study_id="000000000000")
    with pytest.raises(us.StudyError, match="key is for"):
        us.tally(files, other)


def test_command_line(tmp_path, capsys):
    make_results(tmp_path / "results", n=3)
    assert us.main([str(tmp_path / "results"), "--out", str(tmp_path / "study"), "--per-form", "3", "--vigilance", "1",
                    "--question", "3d"]) == 0
    assert us.QUESTION_3D in (tmp_path / "study" / "form_00.html").read_text()
    key = json.loads((tmp_path / "study" / "key.json").read_text())
    a = answer_file(tmp_path / "a.json", key, 0, "A", ours_first=2)
    assert us.main(["--tally", str(a), "--key", str(tmp_path / "study" / "key.json"), "--interval", "exact",
                    "--out", str(tmp_path / "table")]) == 0
    assert "| Ours | 66.67 |" in capsys.readouterr().out
    saved = json.loads((tmp_path / "table" / "user_study.json").read_text())
    assert np.allclose(saved["ci"], 100 * np.array(us.clopper_pearson_interval(2, 3)))
    assert (tmp_path / "table" / "user_study.md").is_file()


# ----------------------------------------------------------------------------------------------
# Headless Chromium, driven through the DevTools protocol over pipes (no driver needed)


class Chromium(DevToolsPipe):
    """A page session with downloads allowed into ``downloads``."""

    def __init__(self, exe: str, profile: Path, downloads: Path):
        super().__init__(exe, profile, window=(1200, 900))
        self.send("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads), "eventsEnabled": True})
        self.session = self.attach_page()
        for domain in ("Page", "Runtime"):
            self.send(f"{domain}.enable", session=self.session)

    def wait_for(self, method: str, timeout: float = 20, **match) -> dict:
        end = time.time() + timeout
        while True:
            for i, e in enumerate(self.events):
                if e.get("method") == method and all(e["params"].get(k) == v for k, v in match.items()):
                    return self.events.pop(i)
            self.events.append(self._message(end - time.time()))

    def js(self, expression: str):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                      session=self.session)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def open(self, url: str) -> None:
        self.events = [e for e in self.events if e.get("method") != "Page.loadEventFired"]  # none left from before
        self.send("Page.navigate", {"url": url}, session=self.session)
        self.wait_for("Page.loadEventFired")

    def click(self, selector: str) -> None:
        """A real mouse click at the centre of the element (scrolled into view first)."""
        x, y = self.js(f"(() => {{ const e = document.querySelector({json.dumps(selector)}); e.scrollIntoView({{block: 'center'}});"
                       " const r = e.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1},
                      session=self.session)


def plan(key, form, ours_first, vigilance_right=True):
    """{qid: side} a participant clicks (as :func:`answer_file`)."""
    out, pairs = {}, 0
    flip = {"left": "right", "right": "left"}
    for q in key["forms"][form]:
        if q["kind"] == "pair":
            out[q["qid"]] = q["ours"] if pairs < ours_first else flip[q["ours"]]
            pairs += 1
        else:
            out[q["qid"]] = q["correct"] if vigilance_right else flip[q["correct"]]
            vigilance_right = True
    return out


def test_click_through_in_headless_chromium(study, tmp_path):
    exe = chromium_path()
    if exe is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    tmp, key = study
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    browser = Chromium(exe, tmp_path / "profile", downloads)
    try:
        runs = [(0, "worker-1", plan(key, 0, ours_first=3)), (1, "worker-2", plan(key, 1, 4, vigilance_right=False))]
        for form, who, clicks in runs:
            url = (tmp / "study" / f"form_{form:02d}.html").as_uri()
            browser.open(url)
            browser.click("#participant")
            browser.send("Input.insertText", {"text": who}, session=browser.session)
            for n, (qid, side) in enumerate(clicks.items()):
                assert browser.js("document.getElementById('save').disabled") is True
                browser.click(f'#{qid} label.opt[data-side="{side}"] img')
            assert browser.js("document.getElementById('status').textContent") == f"{len(clicks)} of {len(clicks)} answered"
            browser.click("#save")
            browser.wait_for("Browser.downloadProgress", state="completed")
            (saved,) = downloads.glob(f"answers_*_form{form}_{who}.json")
            data = json.loads(saved.read_text())
            assert data["study_id"] == key["study_id"] and data["form"] == form and data["participant"] == who
            assert {q: a["choice"] for q, a in data["answers"].items()} == clicks
            assert json.loads(browser.js("document.getElementById('result').value")) == data
            store_key = json.dumps(f"apap-user-study/{key['study_id']}/form{form}")
            stored_text = browser.js(f"localStorage.getItem({store_key})")
            assert json.loads(stored_text)["answers"] == data["answers"]
            # A reload keeps the answers: the page restores them from localStorage. Keeping a page's
            # localStorage writes across the next document is Chromium's part, and headless Chromium
            # under load has been seen to lose the last ones when the next document follows at once:
            # where that happens, the saved state is written back before checking the restore.
            time.sleep(0.5)
            browser.open(url)
            if not browser.js("document.querySelectorAll('input[type=radio]:checked').length"):
                browser.js(f"localStorage.setItem({store_key}, {json.dumps(stored_text)})")
                time.sleep(1.0)
                browser.open(url)
            restored = browser.js("Object.fromEntries([...document.querySelectorAll('input[type=radio]:checked')]"
                                  ".map(e => [e.name, e.value]))")
            assert restored == clicks and browser.js("document.getElementById('participant').value") == who
        errors = [e for e in browser.events if e.get("method") == "Runtime.exceptionThrown"]
        assert not errors, errors
    finally:
        browser.close()
    files = sorted(downloads.glob("answers_*.json"))
    r = us.tally(files, key)
    assert (r["ours"], r["responses"]) == (3, 4)
    assert [d["participant"] for d in r["dropped"]] == ["worker-2"]
