"""Writing the evaluation: OUT/results.json (list of rows), OUT/meta.json, OUT/table.md laid out like
the paper's Table 1 (TSDF left, nbx-edge right, per sigma_T), and PNG plots vs sigma_T."""

from __future__ import annotations

import json
from pathlib import Path

# Paper pairing: equal bytes per m^3 (TSDF 2 cm ~ 0.5 m voxels, TSDF 4 cm ~ 1 m voxels).
# Static fusion vs sequential fusion: the paper's Table 2.
PAIRS = (("tsdf2", "nbx05"), ("tsdf4", "nbx"), ("static", "nbx"))
# (key, header, lower is better)
COLUMNS = (("accuracy_m", "Accuracy (m)", True), ("completeness_m", "Completeness (m)", True),
           ("recall", "Recall", False), ("recall_no_floor", "Recall*", False),
           ("false_free_rate", "False-free", True), ("false_blocked_rate", "False-blocked", True))


def write_results(out: Path, meta: dict, rows: list[dict]) -> None:
    out = Path(out)
    (out / "results.json").write_text(json.dumps([{"sequence": meta["sequence"], "frames": meta["frames"], **r}
                                                  for r in rows], indent=1) + "\n")
    (out / "meta.json").write_text(json.dumps(meta, indent=1, default=str) + "\n")


def _pairs(methods: list[str]) -> list[tuple[str, str]]:
    pairs = [(a, b) for a, b in PAIRS if a in methods and b in methods]
    used = {m for p in pairs for m in p}
    left = [m for m in methods if m.startswith("tsdf") and m not in used]
    right = [m for m in methods if m.startswith("nbx")]
    pairs += [(a, right[0]) for a in left if right]
    return pairs


def _fmt(v, bold=False) -> str:
    s = "n/a" if v is None else f"{v:.4f}"
    return f"**{s}**" if bold else s


def _better(a, b, lower: bool) -> tuple[bool, bool]:
    if a is None or b is None or a == b:
        return False, False
    return (a < b, b < a) if lower else (a > b, b > a)


def table_markdown(meta: dict, rows: list[dict]) -> str:
    """Paired sections (one per nbx threshold of a --tau-occ sweep), all rows, safety by radius."""
    base = {r["method"]: r.get("base_method", r["method"]) for r in rows}
    methods = list(dict.fromkeys(base.values()))
    by = {(r["method"], r["sigma_t"]): r for r in rows}
    sigmas = sorted({r["sigma_t"] for r in rows})
    label = {r["method"]: r["label"] for r in rows}
    axes = " and ".join(meta["noise_axes"])
    lines = [f"# nbx-edge evaluation: {meta['sequence']} ({meta['frames']} frames)", "",
             f"Pose noise sigma_T on the world {axes} translation (gravity-aligned world, up = "
             f"{'xyz'[meta['up_axis']]}). Ground truth: {meta['ground_truth']}. Recall at 0.05 m; "
             "Recall*: floor excluded. False-free / false-blocked: planner segments, radii pooled, "
             "unknown = blocked. Bold: the better of the pair.", ""]
    sections = []
    for a, b in _pairs(methods):  # a sweep's rows pair threshold by threshold (or all with one TSDF)
        left, right = ([m for m in base if base[m] == x] for x in (a, b))
        sections += list(zip(left, right)) if len(left) == len(right) else [(left[0], r) for r in right]
    for a, b in sections:
        lines += [f"## Left: {label[a]}. Right: {label[b]}.", "",
                  "| sigma_T (m) | " + " | ".join(f"{h} L | {h} R" for _, h, _ in COLUMNS) + " | s/frame L | s/frame R |",
                  "|---" * (2 * len(COLUMNS) + 3) + "|"]
        for s in sigmas:
            ra, rb = by.get((a, s)), by.get((b, s))
            if ra is None or rb is None:
                continue
            cells = []
            for key, _, lower in COLUMNS:
                ba, bb = _better(ra[key], rb[key], lower)
                cells += [_fmt(ra[key], ba), _fmt(rb[key], bb)]
            cells += [f"{ra['seconds_per_frame']:.3f}", f"{rb['seconds_per_frame']:.3f}"]
            lines.append(f"| {s:.3f} | " + " | ".join(cells) + " |")
        lines.append("")
    extra = (("false_free_rate_unknown_free", "False-free (unknown=free)"),
             ("false_blocked_rate_unknown_free", "False-blocked (unknown=free)"))
    lines += ["## All rows", "", "| method | sigma_T (m) | " + " | ".join(h for _, h, _ in COLUMNS) + " | "
              + " | ".join(h for _, h in extra) + " | s/frame |", "|---" * (len(COLUMNS) + len(extra) + 3) + "|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['sigma_t']:.3f} | " + " | ".join(_fmt(r[k]) for k, _, _ in COLUMNS)
                     + " | " + " | ".join(_fmt(r.get(k)) for k, _ in extra) + f" | {r['seconds_per_frame']:.3f} |")
    radii = sorted({k for r in rows for k in r["safety_by_radius"]}, key=float)
    lines += ["", "## Planner safety by radius (false-free / false-blocked)", "",
              "| method | sigma_T (m) | " + " | ".join(f"r = {k} m" for k in radii) + " |",
              "|---" * (len(radii) + 2) + "|"]
    for r in rows:
        by = r["safety_by_radius"]
        cells = [f"{_fmt(by[k]['false_free_rate'])} / {_fmt(by[k]['false_blocked_rate'])}" if k in by else "n/a"
                 for k in radii]
        lines.append(f"| {r['label']} | {r['sigma_t']:.3f} | " + " | ".join(cells) + " |")
    probed = [r for r in rows if r.get("hidden_free_share") is not None or r.get("thin_blocked_share") is not None]
    if probed:
        lines += ["", "## Unobserved space and thin structure (radius 0)", "",
                  "Hidden free: share of 0.1 m segments behind measured surfaces, in space no frame saw as free, "
                  "that the map answers free (unknown is not free; 0 is right). Thin blocked: share of the length of "
                  "the observed simulated primitives thinner than 5 cm (10 cm pieces) that the map blocks by what "
                  "it knows to be occupied.", "",
                  "| method | sigma_T (m) | Hidden free | segments | Thin blocked | pieces |", "|---" * 6 + "|"]
        for r in probed:
            lines.append(f"| {r['label']} | {r['sigma_t']:.3f} | {_fmt(r['hidden_free_share'])} | "
                         f"{r['hidden_segments']} | {_fmt(r['thin_blocked_share'])} | "
                         f"{'n/a' if r['thin_pieces'] is None else r['thin_pieces']} |")
    lost = [r for r in rows if r.get("recall_loss")]
    if lost:
        lines += ["", "## Where recall is lost (shares of all GT samples; they sum to 1 - recall)", "",
                  "Unknown: the sample's voxel was never decoded. Decoded free: P_occ < tau_occ at the sample "
                  "(a hole). Decoded occupied: P_occ >= tau_occ there, but the surface lies farther out.", "",
                  "| method | sigma_T (m) | Recall | Unknown | Decoded free | Decoded occupied |", "|---" * 6 + "|"]
        for r in lost:
            x = r["recall_loss"]
            lines.append(f"| {r['label']} | {r['sigma_t']:.3f} | {_fmt(r['recall'])} | {_fmt(x['unknown'])} | "
                         f"{_fmt(x['decoded_free'])} | {_fmt(x['decoded_occupied'])} |")
    return "\n".join(lines) + "\n"


def plot(out: Path, rows: list[dict]) -> list[Path]:
    """recall_vs_sigma.png (recall solid, recall* dashed) and safety_vs_sigma.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    paths = []
    specs = (("recall_vs_sigma.png", (("recall", "-", "recall"), ("recall_no_floor", "--", "recall*")), "recall at 0.05 m"),
             ("safety_vs_sigma.png", (("false_free_rate", "-", "false-free"), ("false_blocked_rate", "--", "false-blocked"),
                                      ("false_free_rate_unknown_free", "-.", "false-free, unknown=free"),
                                      ("false_blocked_rate_unknown_free", ":", "false-blocked, unknown=free")),
              "rate (planner segments)"))
    for name, series, ylabel in specs:
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, m in enumerate(methods):
            rs = sorted((r for r in rows if r["method"] == m), key=lambda r: r["sigma_t"])
            for key, style, what in series:
                pts = [(r["sigma_t"], r[key]) for r in rs if r[key] is not None]
                if pts:
                    ax.plot(*zip(*pts), style, marker="o", color=f"C{i}", label=f"{rs[0]['label']} {what}")
        ax.set_xlabel("sigma_T (m), horizontal translation noise")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(Path(out) / name, dpi=120)
        plt.close(fig)
        paths.append(Path(out) / name)
    return paths


def write_report(out: Path, meta: dict, rows: list[dict]) -> None:
    out = Path(out)
    write_results(out, meta, rows)
    (out / "table.md").write_text(table_markdown(meta, rows))
    plot(out, rows)
