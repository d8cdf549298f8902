"""What the views as text already tell the imagination brain: room per direction of the imagination labels
when each candidate's answer is copied from the caption of the view toward it, against the most frequent
room of the train labels, on every record of the splits.

A ``brain.view_captions`` brain reads exactly these captions in its prompt, so the copy is the bar it must
pass to add anything by imagining; ``brain eval`` reports the same answer (``view_caption``) on its sample.
Scored as ``brain eval`` scores a generated text (:func:`textdreamer.brains.quality.score`), with a paired
bootstrap 95% interval of copy - most frequent. Needs the labels (``labels collect --brain imagination``)
and the root's captions files; no features, no model.

Run: ``.venv/bin/python -m benchmarks.bench_caption_copy [--root ../shared/data/r2r] [--dataset R2R]
[--splits val_seen val_unseen] [--out FILE]`` -> benchmarks/results/caption_copy_r2r.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

OUT = Path(__file__).parent / "results" / "caption_copy_r2r.json"


def measure(root, dataset: str, splits: list[str]) -> dict:
    from tqdm import tqdm

    from textdreamer.brains.labels import labels_path, read_labels
    from textdreamer.brains.quality import MostFrequent, flat, paired_bootstrap, score, view_caption_text
    from textdreamer.data.views import GlobalCaptions

    captions = GlobalCaptions(root)
    most_frequent = MostFrequent("imagination", read_labels(labels_path(root, "imagination", "train"), dataset))
    out = {"most_frequent_room": most_frequent.room, "splits": {}}
    for split in splits:
        records = read_labels(labels_path(root, "imagination", split), dataset)
        copy, frequent = [], []
        for r in tqdm(records, desc=f"caption copy {split}", unit="rec", leave=False):
            copy.append(score("imagination", r, view_caption_text(captions, r), []))
            frequent.append(score("imagination", r, most_frequent.text(r, []), []))
        a, b = flat(copy, "room"), flat(frequent, "room")
        out["splits"][split] = {
            "records": len(records),
            "directions": len(a),
            "view_caption": round(sum(a) / len(a), 4) if a else None,
            "most_frequent": round(sum(b) / len(b), 4) if b else None,
            "copy_minus_most_frequent": paired_bootstrap(a, b),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    from textdreamer.data.root import DatasetRoot, real_data_root

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default=None, help="dataset root (default: the real R2R data)")
    ap.add_argument("--dataset", default="R2R")
    ap.add_argument("--splits", nargs="+", default=["val_seen", "val_unseen"])
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    path = args.root or real_data_root()
    if path is None:
        print("bench_caption_copy: no dataset root (pass --root or set TEXTDREAMER_DATA)")
        return 2
    t = time.perf_counter()
    report = {
        "command": "python -m benchmarks.bench_caption_copy " + " ".join(argv or []),
        "root": str(path),
        "dataset": args.dataset,
        **measure(DatasetRoot(path), args.dataset, args.splits),
        "seconds": round(time.perf_counter() - t, 1),
    }
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
