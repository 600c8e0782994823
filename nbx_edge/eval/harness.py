"""The evaluation driver: sequences x pose-noise levels x methods -> result rows.

For each sigma_T the noisy poses are drawn once (fixed seed) and every method integrates exactly
those frames and poses into a fresh map; then its mesh is scored against the ground truth and its
`is_free_batch` against the GT clearances of the planner segments (built once per sequence from
clean poses). seconds_per_frame = (all integrate calls + the final flush) / frames, wall clock, on
this machine (for the TSDF the finish step builds its query grid). Rows are appended to OUT/results.json as they finish (a partial run keeps its rows).
With several tau_occ values an nbx map is integrated once and scored at each (Edge.set_tau_occ: exact,
the decoded logits do not depend on it); its rows are named nbx@TAU.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

QUICK_FRAMES = 100
QUICK_NOISE = (0.0, 0.075)
PAPER_NOISE = (0.0, 0.025, 0.05, 0.075)


@dataclass
class EvalConfig:
    out_dir: str
    data_dir: str | None = None          # Redwood-style folder, or
    sim_seed: int | None = None          # a simulated apartment + flight
    n_frames: int | None = None          # None: all (Redwood) / 300 (sim)
    start_frame: int = 0                 # Redwood: first frame index used (a held-out segment)
    noise_m: tuple = PAPER_NOISE         # sigma_T values (m), horizontal translation
    yaw_noise_deg: float = 0.0           # extra yaw noise (paper supplementary), same for all sigma_T
    noise_all_axes: bool = False         # translation noise on x, y and z (paper supplementary)
    methods: tuple = ("nbx", "tsdf2", "tsdf4")
    noise_seed: int = 0
    n_samples: int = 500_000             # surface samples per mesh (GT and each method)
    n_segments: int = 2000               # planner segments per radius
    radii_m: tuple = (0.0, 0.2, 0.4)
    tau_occ: tuple = ()                  # nbx occupancy thresholds scored on each map (): the models' own
    reference_voxel_m: float = 0.01      # Redwood reference TSDF
    progress: bool = True
    method_options: dict = field(default_factory=dict)  # nbx_edge.eval.methods.MethodOptions fields

    def __post_init__(self):
        if (self.data_dir is None) == (self.sim_seed is None):
            raise ValueError("give exactly one of --data DIR or --sim SEED")
        if self.start_frame and self.data_dir is None:
            raise ValueError("--start applies to --data sequences only")
        if any(not 0.0 < t < 1.0 for t in self.tau_occ):
            raise ValueError(f"tau_occ values must lie in (0, 1), got {list(self.tau_occ)}")
        if any(s < 0 for s in self.noise_m) or not self.noise_m:
            raise ValueError(f"noise levels must be a non-empty list of values >= 0 m, got {self.noise_m}")
        from nbx_edge.eval.methods import METHODS

        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}")


def load_sequence(config: EvalConfig):
    from nbx_edge.eval.sequences import redwood_sequence, sim_sequence

    if config.data_dir is not None:
        return redwood_sequence(config.data_dir, config.n_frames, start=config.start_frame)
    return sim_sequence(config.sim_seed, config.n_frames or 300)


def run_map(method, seq, poses: np.ndarray, progress: bool, desc: str) -> float:
    """Integrate all frames with the given poses, then finish; returns seconds per frame."""
    from tqdm import tqdm

    t = 0.0
    for depth, T in tqdm(list(zip(seq.depth_mm, poses)), desc=desc, unit="frame", disable=not progress, leave=False):
        t0 = time.perf_counter()
        method.integrate(depth, T)
        t += time.perf_counter() - t0
    t0 = time.perf_counter()
    method.finish()
    t += time.perf_counter() - t0
    return t / len(seq)


def run_eval(config: EvalConfig) -> list[dict]:
    """Run the whole evaluation; writes OUT/results.json (+ table.md and plots via report)."""
    from nbx_edge.eval import report
    from nbx_edge.eval.ground_truth import GroundTruthConfig, build_ground_truth
    from nbx_edge.eval.methods import LABELS, MethodOptions, get_method
    from nbx_edge.eval.noise import perturb_poses
    from nbx_edge.eval.safety import SafetyConfig, hidden_segments, make_segments, thin_pieces

    options = MethodOptions(**config.method_options)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = (lambda msg: print(msg, flush=True)) if config.progress else (lambda msg: None)
    t0 = time.perf_counter()
    seq = load_sequence(config)
    log(f"{seq.name}: {len(seq)} frames loaded in {time.perf_counter() - t0:.1f} s")
    for name in config.methods:  # fail early (e.g. a bad --models folder), before the ground truth
        get_method(name, seq, options)
    t0 = time.perf_counter()
    gt = build_ground_truth(seq, GroundTruthConfig(n_samples=config.n_samples, reference_voxel_m=config.reference_voxel_m),
                            cache_dir=out / "cache", progress=config.progress)
    log(f"ground truth ({gt.kind}): {len(gt.faces)} faces, {len(gt.points)} observed samples, "
        f"floor at {gt.floor_height_m:.3f} m, {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    safety_cfg = SafetyConfig(n_segments=config.n_segments, radii_m=tuple(config.radii_m), seed=config.noise_seed)
    segments = make_segments(seq, gt, safety_cfg)
    clearance = {r: gt.clearance(s) for r, s in segments.items()}
    probes = {"hidden": hidden_segments(seq, config.n_segments, np.random.default_rng(config.noise_seed + 2)),
              "thin": thin_pieces(seq)}
    log(f"planner segments: {config.n_segments} per radius {list(segments)}, {len(probes['hidden'])} in unobserved "
        f"space, {'no' if probes['thin'] is None else len(probes['thin'][0])} thin-structure pieces, "
        f"{time.perf_counter() - t0:.1f} s")
    meta = {"sequence": seq.name, "frames": len(seq), "ground_truth": gt.kind,
            "floor_height_m": gt.floor_height_m, "up_axis": gt.up_axis,
            "noise_axes": [a for a in "xyz" if config.noise_all_axes or "xyz".index(a) != gt.up_axis],
            "config": asdict(config),
            "machine": platform.processor() or platform.machine()}
    rows: list[dict] = []
    for sigma in config.noise_m:
        poses = perturb_poses(seq.T_world_cam, sigma, seq.up_axis, config.noise_seed, config.yaw_noise_deg,
                              all_axes=config.noise_all_axes)
        for name in config.methods:
            method = get_method(name, seq, options)
            spf = run_map(method, seq, poses, config.progress, f"{name} sigma_T={sigma:g}")
            edge = getattr(method, "edge", None)  # nbx methods: one map, scored at every tau_occ asked
            taus = (config.tau_occ or (None,)) if edge is not None else (None,)
            sweep = len(taus) > 1
            for tau in taus:
                if tau is not None:
                    edge.set_tau_occ(tau)
                row = {"method": f"{name}@{tau:g}" if sweep else name, "base_method": name,
                       "label": f"{LABELS[name]}, tau {tau:g}" if sweep else LABELS[name],
                       "sigma_t": float(sigma), "yaw_deg": config.yaw_noise_deg,
                       "tau_occ": None if edge is None else edge.tau_occ,
                       **_score(method, gt, segments, clearance, config), **_probe_scores(method, probes),
                       "seconds_per_frame": spf,
                       "stats": method.stats()}
                rows.append(row)
                report.write_results(out, meta, rows)
                log(_summary(row))
            del method, edge
    report.write_report(out, meta, rows)
    return rows


_NO_SAFETY = {"false_free_rate": None, "false_blocked_rate": None, "by_radius": {}}


def _score(method, gt, segments: dict, clearance: dict, config: EvalConfig) -> dict:
    """Surface metrics of the method's mesh and planner safety of its is_free_batch (as it is now)."""
    from nbx_edge.eval.metrics import sample_surface, surface_metrics
    from nbx_edge.eval.safety import safety_rates

    V, F = method.mesh()
    pred_points, _ = sample_surface(V, F, config.n_samples, seed=config.noise_seed + 1)
    edge = getattr(method, "edge", None)  # nbx maps: where recall's misses lie in the map
    prob = None if edge is None else edge.occupancy(gt.points)[0]
    row = surface_metrics((V, F), pred_points, gt.mesh, gt.points, gt.is_floor,
                          map_prob=prob, tau_occ=None if edge is None else edge.tau_occ)
    safety, optimistic = (safety_rates({r: method.is_free_batch(s, r, unknown_is_free=u)
                                        for r, s in segments.items()}, clearance)
                          if method.is_free_batch(segments[next(iter(segments))][:1], 0.0) is not None
                          else _NO_SAFETY for u in (False, True))
    row.update(false_free_rate=safety["false_free_rate"], false_blocked_rate=safety["false_blocked_rate"],
               false_free_rate_unknown_free=optimistic["false_free_rate"],
               false_blocked_rate_unknown_free=optimistic["false_blocked_rate"],
               safety_by_radius=safety["by_radius"], mesh_faces=int(len(F)))
    return row


def _probe_scores(method, probes: dict) -> dict:
    """hidden_free_share: the share of segments in unobserved space answered free (radius 0, unknown not
    free); thin_blocked_share: the share of the observed thin pieces' length blocked at radius 0 by what
    the map knows to be occupied (unknown_is_free=True). None where the method answers no planner queries
    or the sequence has no thin-structure ground truth."""
    from nbx_edge.eval.safety import thin_blocked_share

    hidden, thin = probes["hidden"], probes["thin"]
    if method.is_free_batch(np.zeros((1, 2, 3)), 0.0) is None:
        return {"hidden_free_share": None, "hidden_segments": len(hidden), "thin_blocked_share": None,
                "thin_pieces": None if thin is None else len(thin[0])}
    free = method.is_free_batch(hidden, 0.0) if len(hidden) else np.zeros(0, bool)
    out = {"hidden_free_share": float(np.mean(free)) if len(hidden) else None, "hidden_segments": len(hidden),
           "thin_blocked_share": None, "thin_pieces": None}
    if thin is not None and len(thin[0]):
        blocked = ~method.is_free_batch(thin[0], 0.0, unknown_is_free=True)
        out.update(thin_blocked_share=thin_blocked_share(blocked, thin[1]), thin_pieces=len(thin[0]))
    return out


def _summary(row: dict) -> str:
    f = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
    return (f"{row['method']:10s} sigma_T={row['sigma_t']:.3f}  acc {f(row['accuracy_m'])}  comp "
            f"{f(row['completeness_m'])}  recall {f(row['recall'])}  recall* {f(row['recall_no_floor'])}  "
            f"false-free {f(row['false_free_rate'])}  false-blocked {f(row['false_blocked_rate'])}  "
            f"hidden free {f(row['hidden_free_share'])}  thin blocked {f(row['thin_blocked_share'])}  "
            f"{row['seconds_per_frame']:.3f} s/frame")
