"""Regenerate docs/img/hand_grasps.png: three accepted hands on builtin/mug-0 and the YCB
scissors and knife (../shared/ycb), prior on, seed ``rng_for(0, object_id, "hand-grasps")``.

    python benchmarks/hand_grasps_figure.py [--out docs/img/hand_grasps.png]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from cograsp.config import build_config
from cograsp.datagen.hand_grasps import save_hand_grasps_figure, synthesize_hand_grasps
from cograsp.datagen.hand_model import HandModel
from cograsp.datasets.catalog import Catalog, build_builtin, import_ycb
from cograsp.records import ObjectRecord
from cograsp.seeds import rng_for

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img/hand_grasps.png"))
    args = parser.parse_args()
    cfg = build_config(preset="tiny")
    model = HandModel.default()
    with tempfile.TemporaryDirectory() as tmp:
        cat = Catalog(Path(tmp))
        import_ycb(cat, YCB, cfg, ids=["037_scissors", "032_knife"])
        recs = [build_builtin("builtin/mug-0", cfg)] + [
            ObjectRecord.from_arrays(*cat.load(f"ycb/{i}")) for i in ("037_scissors", "032_knife")
        ]
    rows = []
    for rec in recs:
        hands = synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, 3, rng_for(0, rec.object_id, "hand-grasps"),
            render_vertices=rec.vertices, render_faces=rec.faces, region_mask=rec.region_mask,
            steps=80, batch=64,
        )
        rows.append((rec.object_id, rec.vertices, rec.faces, rec.region_mask, hands))
    print(save_hand_grasps_figure(args.out, model, rows))


if __name__ == "__main__":
    main()
