"""Where a backbone's validation error sits: the uniform queries of validation crops bucketed by
their distance to the nearest input point, with occupancy, recall, precision and each bucket's share
of the misses and false alarms at one threshold.

    python -m tools.train.error_breakdown --checkpoint runs/backbone/best.pt --crops 128 --tau 0.3
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from tools.export import nets_torch as nets
from tools.train import common
from tools.train.data import CropSet
from tools.train.make_data import get_data_config
from tools.train.train_backbone import Backbone, _forward

EDGES_M = (0.0, 0.025, 0.05, 0.1, 0.2, np.inf)


@torch.no_grad()
def error_breakdown(model: Backbone, valset: CropSet, tau: float, n_crops: int, batch_size: int = 16) -> dict:
    """Counts per distance bucket [len(EDGES_M) - 1, 4]: queries, occupied, true and false positives."""
    model.eval()
    nu = valset.cfg.n_uniform
    counts = np.zeros((len(EDGES_M) - 1, 4))
    n_crops = min(n_crops, len(valset))
    for a in range(0, n_crops, batch_size):
        ids = range(a, min(n_crops, a + batch_size))
        b = valset.batch(ids)
        prob = torch.sigmoid(_forward(model, b).float()).numpy()[:, :nu]
        occ = b["occ"].numpy()[:, :nu] > 0.5
        pts, ci, q = b["points"].numpy(), b["crop_index"].numpy(), b["queries"].numpy()[:, :nu]
        for k in range(len(ids)):
            dist, _ = cKDTree(pts[ci == k]).query(q[k])
            bucket = np.digitize(dist, EDGES_M[1:-1])
            pred = prob[k] >= tau
            for j in range(len(EDGES_M) - 1):
                m = bucket == j
                counts[j] += [m.sum(), (occ[k] & m).sum(), (pred & occ[k] & m).sum(), (pred & ~occ[k] & m).sum()]
    n, o, tp, fp = counts.T
    misses, false_alarms = (o - tp).sum(), fp.sum()
    rows = [{"from_m": EDGES_M[j], "to_m": EDGES_M[j + 1], "queries": int(n[j]), "occupied": o[j] / max(n[j], 1),
             "recall": tp[j] / max(o[j], 1), "precision": tp[j] / max(tp[j] + fp[j], 1),
             "miss_share": (o[j] - tp[j]) / max(misses, 1), "false_alarm_share": fp[j] / max(false_alarms, 1)}
            for j in range(len(EDGES_M) - 1)]
    return {"crops": n_crops, "tau": tau, "iou": tp.sum() / max(o.sum() + fp.sum(), 1), "buckets": rows}


if __name__ == "__main__":
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def main(checkpoint: Path = typer.Option(Path("runs/backbone/best.pt"), help="backbone checkpoint"),
             config: Path = typer.Option(Path("tools/train/configs/backbone.yaml"), help="stage config (YAML)"),
             crops: int = typer.Option(128, help="validation crops (the first N)"),
             tau: float = typer.Option(0.3, help="occupancy threshold (probability)")):
        """Print the breakdown as a table."""
        torch.set_num_threads(1)
        data = get_data_config(common.load_config(config))
        res = error_breakdown(Backbone(*nets.load_backbone(checkpoint)), CropSet(data.split_dir("val"), data.crops),
                              tau, crops)
        print(f"{res['crops']} crops, tau {tau}: IoU {res['iou']:.3f}")
        print("distance to nearest input point | queries | occupied | recall | precision | miss share | false-alarm share")
        for r in res["buckets"]:
            print(f"{r['from_m']:.3f}-{r['to_m']:.3f} m | {r['queries']} | {r['occupied']:.3f} | {r['recall']:.3f} | "
                  f"{r['precision']:.3f} | {r['miss_share']:.3f} | {r['false_alarm_share']:.3f}")

    app()
