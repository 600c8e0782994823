"""`nbx-edge` command line. Each command imports its module lazily, so `--help` is instant.

Commands own their options here and delegate all work to one module each:
dump-config -> nbx_edge.config, bench -> nbx_edge.bench, run -> nbx_edge.run,
poses -> nbx_edge.mavlink.poses, demo -> nbx_edge.demo, eval -> nbx_edge.eval,
simulate -> nbx_edge.sim.record.
"""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])


@app.command("dump-config")
def dump_config(
    config: str = typer.Option(None, "--config", "-c", help="YAML file to validate and print (default: the defaults)"),
):
    """Print the runtime configuration (EdgeConfig) as YAML."""
    from nbx_edge.config import ConfigError, dump_config as _dump

    try:
        typer.echo(_dump(config), nl=False)
    except (ConfigError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)


@app.command()
def bench(
    data: str = typer.Option(None, "--data", help="Redwood-style folder or 'sim' (default: ../shared data, else simulated)"),
    frames: int = typer.Option(100, "--frames", help="frames to integrate"),
    models: str = typer.Option(None, "--models", help="exported model folder (default: bundled)"),
    precision: str = typer.Option("int8", "--precision", help="int8 | fp32"),
    json_out: bool = typer.Option(False, "--json", help="print only the JSON report"),
    world: str = typer.Option(None, "--world", help="world frame of --data: redwood | enu | ned "
                              "(default: enu if the folder has intrinsics.json, else redwood)"),
    baseline_frames: int = typer.Option(10, "--baseline-frames", help="fp32 baseline frames (0: none)"),
):
    """Benchmark integration (encode, fuse, decode) and is_free on depth frames; prints JSON."""
    from nbx_edge.bench import run_bench

    run_bench(data=data, frames=frames, models=models, precision=precision, json_only=json_out, world=world,
              baseline_frames=baseline_frames)


def _setup_logging(level: str) -> None:
    import logging

    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


@app.command()
def run(
    depth: str = typer.Option(..., "--depth", help="depth source: /dev/videoN, fifo:PATH, folder, realsense[:SERIAL]"),
    mavlink: str = typer.Option(None, "--mavlink", help="autopilot link: udp:14550, udpin:H:P, tcp:H:P, /dev/ttyACM0,921600, x.tlog"),
    config: str = typer.Option(None, "--config", "-c", help="YAML: sections edge, camera, mavlink, obstacle, run"),
    models: str = typer.Option(None, "--models", help="exported model folder (default: bundled)"),
    save: str = typer.Option(None, "--save", help="map file written on exit (default runs/map-DATE-TIME.nbx)"),
    no_save: bool = typer.Option(False, "--no-save", help="do not save the map on exit"),
    load: str = typer.Option(None, "--load", help="resume this map file"),
    max_frames: int = typer.Option(0, "--max-frames", help="stop after N integrated frames (0: no limit)"),
    duration: float = typer.Option(0.0, "--duration", help="stop after S seconds (0: no limit)"),
    serve: str = typer.Option(None, "--serve", help="query service address: unix:PATH, tcp:127.0.0.1:PORT, or 'default'"),
    rerun: str = typer.Option(None, "--rerun", help="live view (extra viz): save:PATH.rrd or connect[:ADDR]"),
    no_obstacle: bool = typer.Option(False, "--no-obstacle-distance", help="do not send OBSTACLE_DISTANCE"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no status line"),
    log_level: str = typer.Option("info", "--log-level", help="debug | info | warning | error"),
):
    """Map live: depth frames + MAVLink poses -> neural map; planners and the autopilot get answers."""
    import json

    from nbx_edge.config import ConfigError
    from nbx_edge.run import RunConfig, RunOptions, default_save_path, run as _run

    _setup_logging(log_level)
    try:
        cfg = RunConfig.from_yaml(config) if config else RunConfig()
        if serve == "default":
            from nbx_edge.service import default_address

            serve = default_address()
        opts = RunOptions(depth=depth, mavlink=mavlink, models=models, load=load,
                          save=None if no_save else (save or default_save_path()), serve=serve,
                          max_frames=max_frames, duration_s=duration, rerun=rerun, status=not quiet,
                          obstacle=not no_obstacle)
        summary, _ = _run(cfg, opts)
    except (ConfigError, ValueError, OSError, ImportError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(json.dumps(summary, indent=2, default=str))


@app.command()
def poses(
    mavlink: str = typer.Option(..., "--mavlink", help="link or log: udp:14550, tcp:H:P, /dev/ttyACM0,921600, x.tlog"),
    count: int = typer.Option(0, "--count", "-n", help="stop after N poses (0: until the log ends / Ctrl-C)"),
    csv: bool = typer.Option(False, "--csv", help="comma-separated output"),
    map_frame: str = typer.Option("ned", "--map-frame", help="ned | enu"),
    timeout: float = typer.Option(10.0, "--timeout", help="live link: give up after S seconds without a pose"),
):
    """Print the pose stream decoded from a MAVLink link or log (check the link before flight)."""
    from nbx_edge.mavlink.poses import print_poses

    if map_frame not in ("ned", "enu"):
        typer.echo(f"error: --map-frame must be ned or enu, got {map_frame!r}", err=True)
        raise typer.Exit(2)
    try:
        code = print_poses(mavlink, count=count, csv=csv, map_frame=map_frame, timeout_s=timeout)
    except (ValueError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    raise typer.Exit(code)


@app.command()
def demo(
    out: str = typer.Option("out/demo", "--out", help="output folder"),
    frames: int = typer.Option(30, "--frames", help="depth frames to fly and map (5 per second of flight)"),
    models: str = typer.Option(None, "--models", help="exported model folder (default: bundled)"),
    style: str = typer.Option("px4", "--autopilot", help="simulated autopilot: px4 (ODOMETRY) | ardupilot"),
    seed: int = typer.Option(0, "--seed", help="scene and flight seed"),
    time_limit: float = typer.Option(90.0, "--time-limit", help="stop mapping after S seconds (frames not yet mapped are left out)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no status line"),
):
    """The whole live path with no drone: simulated autopilot (MAVLink 2 over UDP) + depth FIFO."""
    from nbx_edge.demo import run_demo

    _setup_logging("warning")
    try:
        run_demo(out=out, frames=frames, models=models, style=style, seed=seed, status=not quiet,
                 time_limit_s=time_limit)
    except (ValueError, OSError, RuntimeError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1)


@app.command()
def simulate(
    out: str = typer.Option(..., "--out", help="output folder (Redwood-style: depth PNGs, poses, gt_mesh.ply)"),
    kind: str = typer.Option("apartment", "--kind", help="scene kind: room | apartment"),
    seed: int = typer.Option(0, "--seed", help="scene, flight and noise seed"),
    duration: float = typer.Option(20.0, "--duration", help="flight duration (s)"),
    speed: float = typer.Option(1.0, "--speed", help="cruise speed (m/s)"),
    rate: float = typer.Option(30.0, "--rate", help="camera rate (Hz)"),
    camera: str = typer.Option("primesense", "--camera", help="intrinsics preset: primesense | d435"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Fly a simulated depth camera through a procedural indoor scene; write a Redwood-style folder."""
    import json

    from nbx_edge.sim.record import record_flight

    try:
        summary = record_flight(out, kind=kind, seed=seed, duration_s=duration, speed_mps=speed, camera_rate_hz=rate, camera=camera, progress=not quiet)
    except (ValueError, OSError, RuntimeError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(json.dumps(summary, indent=2))


@app.command("eval")
def eval_cmd(
    out: str = typer.Option(..., "--out", help="output folder: results.json, table.md, plots, cache/"),
    data: str = typer.Option(None, "--data", help="Redwood-style folder (aligned with the Redwood matrix A)"),
    sim: int = typer.Option(None, "--sim", help="seed of a simulated apartment + flight (exact ground truth)"),
    frames: int = typer.Option(None, "--frames", help="first N frames (default: all for --data, 300 for --sim)"),
    start: int = typer.Option(0, "--start", help="--data: first frame index (evaluate a later segment)"),
    noise: str = typer.Option(None, "--noise", help="sigma_T values in m, comma-separated (default 0,0.025,0.05,0.075)"),
    methods: str = typer.Option("nbx,tsdf2,tsdf4", "--methods", help="comma-separated: nbx, nbx05, tsdf2, tsdf4"),
    models: str = typer.Option(None, "--models", help="exported model folder for nbx (default: bundled)"),
    quick: bool = typer.Option(False, "--quick", help="CI-sized: 100 frames, sigma_T 0 and 0.075 (unless given)"),
    yaw_noise: float = typer.Option(0.0, "--yaw-noise-deg", help="extra yaw noise sigma (deg), all sigma_T"),
    noise_all_axes: bool = typer.Option(False, "--noise-all-axes", help="translation noise on x, y and z"),
    input_fraction: float = typer.Option(0.05, "--input-fraction", help="nbx input sampling (paper Table 3)"),
    update_threshold: float = typer.Option(None, "--update-threshold", help="nbx: a voxel is encoded when its input "
                                           "volume holds more than this fraction of the frame's input points "
                                           "(default: the configuration's, 0.05; the paper's Table 1 used 0.01 with "
                                           "--input-fraction 0.1)"),
    unobserved_weight: float = typer.Option(None, "--unobserved-weight", help="nbx: weight of a frame's latent in "
                                            "the 0.2 m cells where it had no point (default: the configuration's, "
                                            "0.3; 1.0 is the paper's plain mean)"),
    queries: int = typer.Option(None, "--queries", help="nbx occupancy nodes per voxel axis (default 25; 13 at 0.5 m)"),
    decode_every_frame: bool = typer.Option(False, "--decode-every-frame", help="nbx decodes every frame (onboard)"),
    measured_nodes: bool = typer.Option(True, "--measured-nodes/--no-measured-nodes",
                                        help="nbx queries block the nodes nearest to measured returns (the runtime's "
                                        "default); --no-measured-nodes scores the net's occupancy alone"),
    precision: str = typer.Option("int8", "--precision", help="nbx model precision: int8 | fp32"),
    edge_option: list[str] = typer.Option([], "--edge", help="nbx: any EdgeConfig field as KEY=VALUE (YAML value), "
                                          "e.g. --edge evidence_miss_margin_m=0.04; repeat for several"),
    tau_occ: str = typer.Option(None, "--tau-occ", help="nbx occupancy threshold(s), comma-separated: each is "
                                "scored on the same map (default: the models' tau_occ)"),
    samples: int = typer.Option(500_000, "--samples", help="surface samples per mesh"),
    segments: int = typer.Option(2000, "--segments", help="planner segments per radius"),
    reference_voxel: float = typer.Option(0.01, "--reference-voxel", help="Redwood reference TSDF voxel (m)"),
    seed: int = typer.Option(0, "--seed", help="noise / sampling seed"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress output"),
):
    """The paper's pose-noise experiment: nbx-edge vs TSDF, reconstruction metrics + planner safety."""
    from nbx_edge.eval.harness import PAPER_NOISE, QUICK_FRAMES, QUICK_NOISE, EvalConfig, run_eval

    try:
        noise_m = _floats("--noise", noise) if noise else (QUICK_NOISE if quick else PAPER_NOISE)
        config = EvalConfig(
            out_dir=out, data_dir=data, sim_seed=sim, start_frame=start, n_frames=frames if frames is not None else (QUICK_FRAMES if quick else None),
            noise_m=noise_m, yaw_noise_deg=yaw_noise, noise_all_axes=noise_all_axes, methods=tuple(m.strip() for m in methods.split(",") if m.strip()),
            noise_seed=seed, n_samples=samples, n_segments=segments, reference_voxel_m=reference_voxel,
            progress=not quiet, method_options={"models_dir": models, "sampling_ratio": input_fraction,
                                                "model_precision": precision, "decode_every_frame": decode_every_frame,
                                                "queries_per_axis": queries,
                                                "edge_overrides": {**_edge_options(edge_option),
                                                                   "measured_nodes_occupied": measured_nodes,
                                                                   **({} if update_threshold is None else
                                                                      {"voxel_update_threshold": update_threshold}),
                                                                   **({} if unobserved_weight is None else
                                                                      {"latent_unobserved_weight": unobserved_weight})}},
            tau_occ=_floats("--tau-occ", tau_occ) if tau_occ else ())
        run_eval(config)
    except (ValueError, OSError, ImportError, RuntimeError) as e:  # RuntimeError: nets.ModelError
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(f"wrote {out}/results.json, {out}/table.md, {out}/recall_vs_sigma.png, {out}/safety_vs_sigma.png")


def _edge_options(items: list[str]) -> dict:
    """['key=value', ...] -> {key: YAML value}, each key an EdgeConfig field (checked here, by name)."""
    import dataclasses

    import yaml

    from nbx_edge.config import EdgeConfig

    known = {f.name for f in dataclasses.fields(EdgeConfig)}
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or key.strip() not in known:
            raise ValueError(f"--edge takes KEY=VALUE with KEY an EdgeConfig field ({', '.join(sorted(known))}), "
                             f"got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    EdgeConfig(**out)  # a bad value is named now, before any work
    return out


def _floats(option: str, text: str) -> tuple[float, ...]:
    """'0,0.075' -> (0.0, 0.075); a bad item raises ValueError naming the option."""
    try:
        return tuple(float(t) for t in text.split(","))
    except ValueError:
        raise ValueError(f"{option} takes comma-separated numbers, got {text!r}") from None


if __name__ == "__main__":   # python -m nbx_edge.cli ...
    app()
