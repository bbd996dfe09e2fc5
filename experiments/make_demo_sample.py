"""Regenerate the sample that `apap-mi demo` deforms: a 2D APAP-Synth table (benchmark seed range)
whose top is dragged upward ('taller' edit), written to apap_mi/data/samples/table_2d/.

    python experiments/make_demo_sample.py
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEST = ROOT / "apap_mi" / "data" / "samples" / "table_2d"
SEED, EDIT = 20000, "taller"


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "apap_mi.cli", "synth", "--out", tmp, "--categories", "table",
                        "--per-category", "1", "--seed", str(SEED), "--dim", "2d"], check=True)
        src = Path(tmp) / f"table_{SEED:04d}_2d"
        DEST.mkdir(parents=True, exist_ok=True)
        for f in src.glob("mesh*"):
            shutil.copy(f, DEST / f.name)
        shutil.copy(src / "keypoints" / EDIT / "edit.json", DEST / "edit.json")
        shutil.copy(src / "keypoints" / EDIT / "target.obj", DEST / "target.obj")
        meta = json.loads((src / "metadata.json").read_text())
        meta["demo_edit"] = EDIT
        (DEST / "metadata.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {DEST}: {sorted(p.name for p in DEST.iterdir())}")


if __name__ == "__main__":
    main()
