"""Paired-comparison user study of the paper (Sec. 4.3, supplementary C and E): build, answer, tally.

Each question shows the source with its edit (red handle, gray arrow, green anchor) and two results,
ARAP and ours, left and right in a seeded random order. Vigilance questions pair one faithful result
with an obviously wrong one (an unrelated object, as the paper's 2D study, or a heavily distorted or
upside-down duplicate); participants who miss them are dropped before counting.

Build static questionnaires (one self-contained HTML page per form, images embedded) and the answer key:

    python experiments/user_study.py RESULTS --out study/ [--forms 4 --per-form 20 --vigilance 5 --seed 0]

RESULTS holds one folder per edit with ``source.png``, ``arap.png`` and ``apap.png`` (names set by
``--source/--baseline/--ours``), and optionally ``markers.json`` with the edit in source-pixel
coordinates (x right, y down): ``{"handle": [x, y], "target": [x, y], "anchor": [x, y]}`` (each may also
be a list of points). ``--pairs pairs.json`` lists items instead: ``[{"id", "source", "ours", "baseline",
"markers"?}]`` with paths relative to that file.

A participant opens ``study/form_00.html`` in a browser, answers, and presses Save: the answers download
as a JSON file (and stay in the browser's localStorage). Tally any number of answer files:

    python experiments/user_study.py --tally answers/*.json --key study/key.json [--out study/results]

prints (and writes as Markdown + JSON) the preference for ours with a binomial confidence interval
(Wilson score, or Clopper-Pearson with ``--interval exact``) over the responses of participants who passed.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import html
import io
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

QUESTION_2D = (
    "A visual designer wants to modify the object by clicking on a red point and dragging it in the direction "
    "of the arrow. Please choose a result that best satisfies the designer's edit, while retaining the "
    "characteristics and plausibility of the object."
)
"""The question of the paper's 2D study (supplementary C)."""
QUESTION_3D = "Which edited image is more realistic and plausible? Choose one of the following images."
"""The question of the paper's 3D study (supplementary E)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")
VIGILANCE_KINDS = ("unrelated", "distorted", "flipped")


class StudyError(ValueError):
    """Inputs or answers that do not fit the study; the message says what to change."""


@dataclass(frozen=True)
class StudyConfig:
    """How questionnaires are drawn."""

    forms: int = 1
    """Number of questionnaires; each draws its own items, order and sides (one per batch of participants)."""
    per_form: int = 20
    """Result pairs per questionnaire (paper: 20); all items when there are fewer."""
    vigilance: int = 5
    """Vigilance questions per questionnaire (paper: 5)."""
    vigilance_kind: str = "auto"
    """Wrong option of a vigilance question: 'unrelated' (another item's result, the paper's 2D study),
    'distorted' (a swirled, noisy copy), 'flipped' (upside down), or 'auto' (unrelated when there are at
    least two items, else distorted)."""
    seed: int = 0
    """Seed of item selection, question order and left/right sides."""
    question: str = QUESTION_2D
    """The text shown above every question."""
    title: str = "Which edit result is better?"
    """Page title."""
    max_side: int = 512
    """Embedded images are downscaled to at most this many pixels on their longer side."""

    def __post_init__(self) -> None:
        if self.forms < 1 or self.per_form < 1 or self.vigilance < 0:
            raise StudyError("forms and per_form must be at least 1 and vigilance at least 0")
        if self.vigilance_kind not in ("auto", *VIGILANCE_KINDS):
            raise StudyError(f"vigilance_kind must be auto or one of {', '.join(VIGILANCE_KINDS)}, got {self.vigilance_kind!r}")


@dataclass(frozen=True)
class Item:
    """One edit: the source image and the two results, plus the edit's markers in source pixels."""

    id: str
    source: Path
    ours: Path
    baseline: Path
    markers: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# Inputs


def _find_image(folder: Path, stem: str) -> Path | None:
    return next((folder / f"{stem}{s}" for s in IMAGE_SUFFIXES if (folder / f"{stem}{s}").is_file()), None)


def _check_markers(markers: dict, where: str) -> dict:
    out = {}
    for key in ("handle", "target", "anchor"):
        if key not in markers:
            continue
        pts = np.asarray(markers[key], dtype=np.float64)
        pts = pts.reshape(1, 2) if pts.shape == (2,) else pts
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise StudyError(f"{where}: '{key}' must be [x, y] or a list of [x, y] pixel positions, got {markers[key]!r}")
        out[key] = pts.tolist()
    if ("handle" in out) != ("target" in out) or ("handle" in out and len(out["handle"]) != len(out["target"])):
        raise StudyError(f"{where}: give one target per handle")
    return out


def collect_items(results: Path, source: str = "source", ours: str = "apap", baseline: str = "arap") -> list[Item]:
    """Every folder under ``results`` that holds the source image and both results, ordered by path."""
    results = Path(results)
    if not results.is_dir():
        raise StudyError(f"results folder not found: {results}")
    folders = sorted({p.parent for s in IMAGE_SUFFIXES for p in results.rglob(f"{source}{s}")})
    items, incomplete = [], []
    for d in folders:
        src, o, b = _find_image(d, source), _find_image(d, ours), _find_image(d, baseline)
        if o is None or b is None:
            incomplete.append(d)
            continue
        markers = {}
        if (d / "markers.json").is_file():
            markers = _check_markers(json.loads((d / "markers.json").read_text()), str(d / "markers.json"))
        items.append(Item(str(d.relative_to(results)) if d != results else d.name, src, o, b, markers))
    if incomplete and not items:
        raise StudyError(f"folders with {source}.png lack {ours}.png or {baseline}.png: {', '.join(map(str, incomplete[:3]))}")
    if not items:
        raise StudyError(f"no folder under {results} holds {source}.png, {ours}.png and {baseline}.png")
    return items


def read_pairs(path: Path) -> list[Item]:
    """Items from a JSON list ``[{"id", "source", "ours", "baseline", "markers"?}]`` (paths relative to it)."""
    path = Path(path)
    data = json.loads(path.read_text())
    if not isinstance(data, list) or not data:
        raise StudyError(f"{path}: expected a non-empty JSON list of {{id, source, ours, baseline}} objects")
    items = []
    for k, e in enumerate(data):
        missing = [key for key in ("id", "source", "ours", "baseline") if key not in e]
        if missing:
            raise StudyError(f"{path}: entry {k} lacks {', '.join(missing)}")
        files = [path.parent / e[key] for key in ("source", "ours", "baseline")]
        for f in files:
            if not f.is_file():
                raise StudyError(f"{path}: entry {k}: image not found: {f}")
        items.append(Item(str(e["id"]), *files, _check_markers(e.get("markers", {}), f"{path}: entry {k}")))
    if len({it.id for it in items}) != len(items):
        raise StudyError(f"{path}: item ids must be unique")
    return items


# ----------------------------------------------------------------------------------------------
# Images


def load_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1], transparent parts composited on white."""
    from PIL import Image

    with Image.open(path) as im:
        rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
    return rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])


def distorted(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An obviously broken copy: a strong swirl plus coarse colour noise."""
    from skimage.transform import swirl

    H, W = img.shape[:2]
    out = swirl(img, strength=12.0, radius=0.7 * max(H, W), mode="edge")
    blocks = rng.uniform(0, 1, (max(2, H // 16), max(2, W // 16), 3))
    noise = np.kron(blocks, np.ones((16, 16, 1)))[:H, :W]
    noise = np.pad(noise, ((0, H - noise.shape[0]), (0, W - noise.shape[1]), (0, 0)), mode="edge")
    return np.clip(0.6 * out + 0.4 * noise, 0, 1).astype(np.float32)


def data_uri(img: np.ndarray, max_side: int) -> tuple[str, tuple[int, int]]:
    """PNG data URI of ``img`` (H, W, 3) in [0, 1], downscaled to ``max_side``; and the original (W, H)."""
    from PIL import Image

    H, W = img.shape[:2]
    im = Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8))
    if max(H, W) > max_side:
        s = max_side / max(H, W)
        im = im.resize((max(1, round(W * s)), max(1, round(H * s))), Image.LANCZOS)
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii"), (W, H)


# ----------------------------------------------------------------------------------------------
# Drawing the forms


def draw_forms(items: list[Item], config: StudyConfig) -> list[list[dict]]:
    """Questions of every form: pairs and vigilance questions, shuffled, sides drawn with the seed.

    Each question is a dict: ``kind`` ("pair" or "vigilance"), ``item`` (id), and for pairs ``ours``
    ("left"/"right"); for vigilance ``correct`` (the side of the real result), ``shown`` ("ours" or
    "baseline", which real result), ``wrong`` (kind of wrong option) and ``other`` (the unrelated item).
    """
    rng = np.random.default_rng(config.seed)
    kind = config.vigilance_kind
    if kind == "auto":
        kind = "unrelated" if len(items) >= 2 else "distorted"
    if kind == "unrelated" and len(items) < 2:
        raise StudyError("'unrelated' vigilance questions need at least two items")
    forms = []
    for _ in range(config.forms):
        n = min(config.per_form, len(items))
        chosen = rng.choice(len(items), size=n, replace=False)
        qs = [{"kind": "pair", "item": items[i].id, "ours": ("left", "right")[rng.integers(2)]} for i in chosen]
        for i in rng.choice(len(items), size=config.vigilance, replace=config.vigilance > len(items)):
            q = {"kind": "vigilance", "item": items[i].id, "correct": ("left", "right")[rng.integers(2)],
                 "shown": ("ours", "baseline")[rng.integers(2)], "wrong": kind}
            if kind == "unrelated":
                q["other"] = items[int(rng.choice([j for j in range(len(items)) if j != i]))].id
            qs.append(q)
        order = rng.permutation(len(qs))
        forms.append([dict(qs[k], qid=f"q{n_:02d}") for n_, k in enumerate(order, start=1)])
    return forms


def _marker_svg(markers: dict, size: tuple[int, int]) -> str:
    if not markers:
        return ""
    W, H = size
    r = 0.02 * max(W, H)
    parts = [f'<svg class="markers" viewBox="0 0 {W} {H}" preserveAspectRatio="none" aria-hidden="true">',
             '<defs><marker id="head" viewBox="0 0 10 10" refX="7" refY="5" markerWidth="4" markerHeight="4" '
             'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="#777"/></marker></defs>']
    for (x0, y0), (x1, y1) in zip(markers.get("handle", []), markers.get("target", [])):
        parts.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" stroke="#777" '
                     f'stroke-width="{0.6 * r:.1f}" marker-end="url(#head)"/>')
    parts += [f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r:.1f}" fill="#e02020" stroke="white"/>' for x, y in markers.get("handle", [])]
    parts += [f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r:.1f}" fill="#20a040" stroke="white"/>' for x, y in markers.get("anchor", [])]
    return "".join(parts) + "</svg>"


_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:0 auto;padding:1em;color:#222}
.q{border-top:1px solid #ccc;padding:1em 0}.row{display:flex;gap:1.5em;align-items:flex-start;flex-wrap:wrap}
figure{margin:0;text-align:center}.wrap{position:relative;display:inline-block}
.wrap img,.opt img{width:300px;max-width:28vw;height:auto;display:block;border:1px solid #ddd;background:#fff}
.markers{position:absolute;left:0;top:0;width:100%;height:100%;pointer-events:none}
.opt{cursor:pointer;text-align:center;padding:6px;border:3px solid transparent;border-radius:8px}
.opt:has(input:checked){border-color:#1a6fd6;background:#eef4ff}.opt input{margin:.4em}
#bar{position:sticky;bottom:0;background:#fff;border-top:2px solid #999;padding:.8em 0}
button{font-size:1.1em;padding:.4em 1.2em}textarea{width:100%;height:6em;display:none}
"""

_JS = r"""
(function(){
const meta = JSON.parse(document.getElementById('study-meta').textContent);
const storeKey = 'apap-user-study/' + meta.study_id + '/form' + meta.form;
const qids = meta.qids;
const t0 = Date.now();
let state = {participant: '', started: new Date().toISOString(), answers: {}};
try { const s = JSON.parse(localStorage.getItem(storeKey)); if (s && s.answers) state = s; } catch (e) {}
const pid = document.getElementById('participant');
const save = document.getElementById('save');
const status = document.getElementById('status');
function persist(){ try { localStorage.setItem(storeKey, JSON.stringify(state)); } catch (e) {} }
function refresh(){
  const n = qids.filter(q => state.answers[q]).length;
  status.textContent = n + ' of ' + qids.length + ' answered';
  save.disabled = !(n === qids.length && pid.value.trim());
}
pid.value = state.participant || '';
for (const q of qids) {
  const a = state.answers[q];
  if (a) { const el = document.querySelector('input[name="' + q + '"][value="' + a.choice + '"]'); if (el) el.checked = true; }
}
pid.addEventListener('input', () => { state.participant = pid.value.trim(); persist(); refresh(); });
document.querySelectorAll('.q input[type=radio]').forEach(el => el.addEventListener('change', () => {
  state.answers[el.name] = {choice: el.value, ms: Date.now() - t0};
  persist(); refresh();
}));
save.addEventListener('click', () => {
  const out = {study_id: meta.study_id, form: meta.form, participant: state.participant, started: state.started,
               saved: new Date().toISOString(), user_agent: navigator.userAgent, answers: state.answers};
  const text = JSON.stringify(out, null, 1);
  state.saved = out.saved; persist();
  const box = document.getElementById('result'); box.value = text; box.style.display = 'block';
  const a = document.createElement('a');
  a.href = URL.createObjectURL(new Blob([text], {type: 'application/json'}));
  a.download = 'answers_' + meta.study_id + '_form' + meta.form + '_' + state.participant.replace(/[^A-Za-z0-9_-]/g, '_') + '.json';
  document.body.appendChild(a); a.click(); a.remove();
  document.getElementById('done').style.display = 'block';
});
refresh();
})();
"""


def render_form(form: list[dict], index: int, items: dict[str, Item], study_id: str, config: StudyConfig) -> str:
    """One questionnaire as a self-contained HTML page."""
    rng = np.random.default_rng([config.seed, index, 7])  # distorted copies differ per form but are reproducible
    cache: dict[Path, np.ndarray] = {}

    def image(path: Path) -> np.ndarray:
        if path not in cache:
            cache[path] = load_rgb(path)
        return cache[path]

    sections = []
    for n, q in enumerate(form, start=1):
        it = items[q["item"]]
        src_uri, size = data_uri(image(it.source), config.max_side)
        if q["kind"] == "pair":
            ours, base = image(it.ours), image(it.baseline)
            left, right = (ours, base) if q["ours"] == "left" else (base, ours)
        else:
            real = image(it.ours if q["shown"] == "ours" else it.baseline)
            if q["wrong"] == "unrelated":
                wrong = image(items[q["other"]].ours)
            elif q["wrong"] == "distorted":
                wrong = distorted(real, rng)
            else:
                wrong = real[::-1].copy()
            left, right = (real, wrong) if q["correct"] == "left" else (wrong, real)
        opts = []
        for side, img, label in (("left", left, "A"), ("right", right, "B")):
            uri, _ = data_uri(img, config.max_side)
            opts.append(f'<label class="opt" data-side="{side}"><img src="{uri}" alt="result {label}">'
                        f'<input type="radio" name="{q["qid"]}" value="{side}">{label}</label>')
        sections.append(
            f'<section class="q" id="{q["qid"]}"><h2>Question {n} of {len(form)}</h2><div class="row">'
            f'<figure><div class="wrap"><img src="{src_uri}" alt="source">{_marker_svg(it.markers, size)}</div>'
            f'<figcaption>Source and edit</figcaption></figure>{"".join(opts)}</div></section>'
        )
    meta = {"study_id": study_id, "form": index, "qids": [q["qid"] for q in form]}
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(config.title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_CSS}</style></head><body>'
        f'<h1>{html.escape(config.title)}</h1><p id="question">{html.escape(config.question)}</p>'
        f'<p>Each question shows the source with the edit (red: the point dragged, arrow: the direction, green: '
        f'a point that stays) and two results, A and B. Click the result you choose.</p>'
        f'<p><label>Your participant ID: <input id="participant" type="text" autocomplete="off"></label></p>'
        + "".join(sections)
        + '<div id="bar"><button id="save" type="button" disabled>Save answers</button> <span id="status"></span>'
        '<p id="done" style="display:none">Thank you. Your answers were downloaded as a JSON file; please send '
        'that file back. If no download started, copy the text below.</p><textarea id="result" readonly></textarea></div>'
        f'<script type="application/json" id="study-meta">{json.dumps(meta)}</script><script>{_JS}</script>'
        "</body></html>"
    )


def study_id_of(items: list[Item], config: StudyConfig) -> str:
    h = hashlib.sha256(json.dumps([asdict(config), [it.id for it in items]], sort_keys=True).encode())
    return h.hexdigest()[:12]


def build_study(items: list[Item], out: Path, config: StudyConfig = StudyConfig()) -> dict:
    """Write ``form_XX.html`` per form and ``key.json`` (kept from participants) into ``out``; return the key."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study_id = study_id_of(items, config)
    forms = draw_forms(items, config)
    by_id = {it.id: it for it in items}
    for k, form in enumerate(forms):
        (out / f"form_{k:02d}.html").write_text(render_form(form, k, by_id, study_id, config), encoding="utf-8")
    key = {"study_id": study_id, "config": asdict(config), "forms": forms,
           "items": {it.id: {"source": str(it.source), "ours": str(it.ours), "baseline": str(it.baseline)} for it in items}}
    (out / "key.json").write_text(json.dumps(key, indent=1) + "\n")
    return key


# ----------------------------------------------------------------------------------------------
# Tally


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n."""
    from scipy.stats import norm

    if n == 0:
        return (0.0, 1.0)
    z = float(norm.ppf(0.5 + confidence / 2))
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval from the beta quantiles."""
    from scipy.stats import beta

    if n == 0:
        return (0.0, 1.0)
    a = 1 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return (lo, hi)


def tally(answer_files: list[Path], key: dict, interval: str = "wilson", confidence: float = 0.95) -> dict:
    """Preference for ours over the baseline among participants who answered every vigilance question right.

    Returns a dict with ``ours`` (k), ``responses`` (n), ``percent_ours``, ``ci`` (percent), per-item
    counts, and the participants kept and dropped (with the reason).
    """
    if interval not in ("wilson", "exact"):
        raise StudyError(f"interval must be 'wilson' or 'exact', got {interval!r}")
    seen, kept, dropped = set(), [], []
    k = n = 0
    per_item: dict[str, list[int]] = {}
    for path in answer_files:
        path = Path(path)
        try:
            ans = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise StudyError(f"{path}: not a JSON answer file ({exc})") from exc
        if ans.get("study_id") != key["study_id"]:
            raise StudyError(f"{path} answers study {ans.get('study_id')!r}, but the key is for {key['study_id']!r}")
        form = ans.get("form")
        if not isinstance(form, int) or not 0 <= form < len(key["forms"]):
            raise StudyError(f"{path}: form {form!r} is not in the key")
        who = (str(ans.get("participant", "")).strip() or path.stem, form)
        if who in seen:
            dropped.append({"file": str(path), "participant": who[0], "reason": "duplicate submission"})
            continue
        seen.add(who)
        answers = ans.get("answers", {})
        questions = key["forms"][form]
        missed = [q["qid"] for q in questions if q["kind"] == "vigilance"
                  and answers.get(q["qid"], {}).get("choice") != q["correct"]]
        if missed:
            dropped.append({"file": str(path), "participant": who[0], "reason": f"failed vigilance {', '.join(missed)}"})
            continue
        kept.append({"file": str(path), "participant": who[0], "form": form})
        for q in questions:
            choice = answers.get(q["qid"], {}).get("choice")
            if q["kind"] != "pair" or choice not in ("left", "right"):
                continue
            won = int(choice == q["ours"])
            k, n = k + won, n + 1
            c = per_item.setdefault(q["item"], [0, 0])
            c[0] += won
            c[1] += 1
    lo, hi = (wilson_interval if interval == "wilson" else clopper_pearson_interval)(k, n, confidence)
    return {
        "study_id": key["study_id"], "ours": k, "responses": n,
        "percent_ours": 100.0 * k / n if n else float("nan"),
        "percent_baseline": 100.0 * (n - k) / n if n else float("nan"),
        "ci": [100.0 * lo, 100.0 * hi], "interval": interval, "confidence": confidence,
        "participants": len(kept) + len(dropped), "kept": kept, "dropped": dropped,
        "per_item": {i: {"ours": c[0], "responses": c[1]} for i, c in sorted(per_item.items())},
    }


def tally_markdown(result: dict, ours: str = "Ours", baseline: str = "ARAP") -> str:
    lo, hi = result["ci"]
    name = "Wilson" if result["interval"] == "wilson" else "Clopper-Pearson"
    conf = f"{100 * result['confidence']:g}%"
    lines = [
        f"| Method | Preference (%) | {conf} CI ({name}) |", "|---|---|---|",
        f"| {baseline} | {result['percent_baseline']:.2f} | [{100 - hi:.2f}, {100 - lo:.2f}] |",
        f"| {ours} | {result['percent_ours']:.2f} | [{lo:.2f}, {hi:.2f}] |",
        "",
        f"{result['responses']} responses from {len(result['kept'])} of {result['participants']} participants "
        f"(dropped: {len(result['dropped'])}"
        + "".join(f"; {d['participant']}: {d['reason']}" for d in result["dropped"]) + ").",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Command line


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="?", type=Path, help="folder of result folders (build mode)")
    p.add_argument("--out", type=Path, help="output folder (build: the study; tally: tables)")
    p.add_argument("--pairs", type=Path, help="JSON list of items instead of a results folder")
    p.add_argument("--source", default="source", help="file stem of the source image (default source)")
    p.add_argument("--ours", default="apap", help="file stem of our result (default apap)")
    p.add_argument("--baseline", default="arap", help="file stem of the baseline result (default arap)")
    d = StudyConfig()
    p.add_argument("--forms", type=int, default=d.forms, help=f"questionnaires to build (default {d.forms})")
    p.add_argument("--per-form", type=int, default=d.per_form, help=f"pairs per questionnaire (default {d.per_form})")
    p.add_argument("--vigilance", type=int, default=d.vigilance, help=f"vigilance questions per questionnaire (default {d.vigilance})")
    p.add_argument("--vigilance-kind", default=d.vigilance_kind, choices=("auto", *VIGILANCE_KINDS))
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--question", default="2d", help="'2d' or '3d' (the paper's questions) or the text itself")
    p.add_argument("--max-side", type=int, default=d.max_side, help="longest side of embedded images (pixels)")
    p.add_argument("--tally", nargs="+", type=Path, metavar="ANSWERS", help="answer files to count (tally mode)")
    p.add_argument("--key", type=Path, help="the study's key.json (tally mode)")
    p.add_argument("--interval", default="wilson", choices=("wilson", "exact"), help="binomial interval (default wilson)")
    p.add_argument("--confidence", type=float, default=0.95)
    args = p.parse_args(argv)

    if args.tally:
        if args.key is None:
            p.error("--tally needs --key KEY.json (written next to the forms)")
        result = tally(args.tally, json.loads(args.key.read_text()), args.interval, args.confidence)
        md = tally_markdown(result)
        sys.stdout.write(md)
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "user_study.md").write_text(md)
            (args.out / "user_study.json").write_text(json.dumps(result, indent=1) + "\n")
        return 0

    if (args.results is None) == (args.pairs is None):
        p.error("give a results folder or --pairs FILE (or --tally ANSWERS... --key KEY)")
    if args.out is None:
        p.error("--out is required to build a study")
    question = {"2d": QUESTION_2D, "3d": QUESTION_3D}.get(args.question.lower(), args.question)
    config = StudyConfig(forms=args.forms, per_form=args.per_form, vigilance=args.vigilance,
                         vigilance_kind=args.vigilance_kind, seed=args.seed, question=question, max_side=args.max_side)
    items = read_pairs(args.pairs) if args.pairs else collect_items(args.results, args.source, args.ours, args.baseline)
    key = build_study(items, args.out, config)
    print(f"{len(key['forms'])} forms of {len(key['forms'][0])} questions from {len(items)} items in {args.out} "
          f"(study {key['study_id']}); keep key.json away from participants")
    return 0


if __name__ == "__main__":
    sys.exit(main())
