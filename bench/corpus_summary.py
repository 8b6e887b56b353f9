"""Merge and print the ``summary.json`` files of several ``bench_kinematics.py`` runs.

Runs split over output directories (e.g. meshes and multi-view at once, or the two halves)
each write their own ``summary.json``; this prints their cases together as
``bench_kinematics.py`` does: one row per case and input, the worst case and the mean per
half and input against the targets, and the per-case E_dist difference multi-view minus
meshes. Later files win for a case and input present in several.

    .venv/bin/python bench/corpus_summary.py build/corpus/summary.json build/corpus_mv/summary.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_kinematics as bk  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summaries", nargs="+")
    args = parser.parse_args(argv)
    cases = {}
    for path in args.summaries:
        try:
            cases.update(json.loads(Path(path).read_text())["cases"])
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: {path}: not a bench_kinematics summary ({exc})", file=sys.stderr)
            return 2
    order = {c.name: i for i, c in enumerate(bk.corpus.CASES)}
    rows = sorted(cases.values(), key=lambda r: (r["half"] != "tuning", r["half"],
                                                 order.get(r["case"], 999), r["input"]))
    print(bk.HEADER)
    for r in rows:
        print(bk.row_text(r["half"], r["case"], r["input"], r))
    print()
    for group in ("tuning", "heldout", "legacy"):
        for kind in ("meshes", "multiview"):
            sel = [r for r in rows if r["half"] == group and r["input"] == kind]
            if sel:
                bk.print_aggregate(group, kind, bk.aggregate(sel))
    names = sorted({r["case"] for r in rows})
    both = [(cases[f"{n}/meshes"], cases[f"{n}/multiview"]) for n in names
            if f"{n}/meshes" in cases and f"{n}/multiview" in cases]
    both = [(a, b) for a, b in both if "error" not in a and "error" not in b]
    if both:
        print(f"\nE_dist multi-view minus meshes (target |diff| <= "
              f"{bk.TARGETS['multiview_minus_meshes']} H):")
        for a, b in both:
            print(f"  {a['case']:<28}{a['half']:<8}{b['e_dist'] - a['e_dist']:+.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
