"""A simulated depth device: renders a sim flight's camera poses and writes them to a FIFO in the
raw frame format (:mod:`nbx_edge.depth.rawstream`), like a camera driver would.

Frame i has capture time ``t0 + camera_stamps_s[i]`` (``--t0`` or the number in ``--t0-file``) (CLOCK_MONOTONIC) and is written once that
time has passed (plus ``--latency-s``); writes block while the reader is busy (back-pressure),
so every frame arrives, late if need be, with its true capture stamp.

    python -m nbx_edge.depth.sim_device --fifo /tmp/depth.fifo --scene-seed 0 --poses cam.npz --t0 T
(cam.npz: camera_stamps_s [N], T_world_cam [N,4,4] optical -> world ENU)
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import time

import numpy as np

from nbx_edge.depth.rawstream import pack_frame


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fifo", required=True)
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--scene-kind", default="room")
    p.add_argument("--camera-seed", type=int, default=0)
    p.add_argument("--poses", required=True)
    p.add_argument("--t0", type=float, default=None, help="CLOCK_MONOTONIC seconds of flight time 0")
    p.add_argument("--t0-file", default=None, help="wait for this file and read t0 from it")
    p.add_argument("--latency-s", type=float, default=0.05)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))

    from nbx_edge.sim import DepthCamera, make_scene

    scene = make_scene(args.scene_seed, kind=args.scene_kind)
    camera = DepthCamera(seed=args.camera_seed)
    with np.load(args.poses) as z:
        stamps, poses = z["camera_stamps_s"], z["T_world_cam"]
    fd = os.open(args.fifo, os.O_WRONLY)  # blocks until the reader opens its end
    t0 = args.t0
    while t0 is None:
        try:
            t0 = float(open(args.t0_file).read())
        except (OSError, ValueError):
            time.sleep(0.02)
    try:
        for i, (t, T) in enumerate(zip(stamps, poses)):
            depth = camera.render(scene, T)
            capture = t0 + float(t)
            wait = capture + args.latency_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            buf = memoryview(pack_frame(depth, int(capture * 1e9), 0.001, camera.intrinsics, i))
            while buf:
                n = os.write(fd, buf)
                buf = buf[n:]
    except OSError as e:
        if e.errno != errno.EPIPE:  # the reader went away: nothing left to do
            raise
    finally:
        try:
            os.close(fd)
        except OSError:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
