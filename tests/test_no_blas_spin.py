"""The per-frame path leaves numpy's BLAS threads asleep.

OpenBLAS's worker threads, once a call wakes them (np.linalg.inv of a 3x3 does), spin for a while
before they sleep again; called once per frame, that kept one of the 2-core VM's cores busy for
the whole run (docs/RESULTS.md, "A core lost to OpenBLAS"). A fresh interpreter records the
threads numpy started, integrates frames of an analytic room for a while (depth integrator, voxel
projection, frustum covering, and depth-icp's odometry, which runs beside them in the reading thread)
and reads those threads' CPU time from /proc; a control loop that
calls np.linalg.inv per frame shows the same measurement catching the spin.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import glob, json, os, sys, time
import numpy as np

def ticks(ids):
    total = 0
    for tid in ids:
        try:
            fields = open(f"/proc/{os.getpid()}/task/{tid}/stat").read().rsplit(") ", 1)[1].split()
        except FileNotFoundError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")

blas_threads = [path.split("/")[-1] for path in glob.glob(f"/proc/{os.getpid()}/task/*")
                if path.split("/")[-1] != str(os.getpid())]
from scfusion_ti import runtime
from scfusion_ti.config import load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
runtime.init_taichi("cpu", 1)
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.submap.covering import frustum_corners

config = load_config()
room, poses = box_room(), orbit_trajectory(24)
intrinsics = intrinsics_matrix(80.0, 80.0, 79.5, 59.5)
depths = [room.render_depth(pose, intrinsics, 160, 120).astype(np.float32) for pose in poses]
occupancy_map = OccupancyMap.around_camera(config.map, poses[0], world_to_map_for_up("z"))
integrator = DepthIntegrator(config.input, config.sensor_model)

from scfusion_ti.config import OdometryConfig
from scfusion_ti.sensor.depth_icp import DepthIcpOdometry
odometry = DepthIcpOdometry(OdometryConfig(method="depth-icp"))

def frame(number, control):
    pose = poses[number % len(poses)]
    odometry.register(depths[number % len(poses)], intrinsics)  # --odometry depth-icp, in the reading thread
    integrator.integrate(occupancy_map, depths[number % len(poses)], intrinsics, pose)
    frustum_corners(occupancy_map, pose, intrinsics, 160, 120, 0.3, 3.0)
    if control:
        np.linalg.inv(intrinsics)

result = {"blas_threads": len(blas_threads)}
for name, control in (("ours", False), ("control", True)):
    frame(0, control)
    time.sleep(0.3)  # let anything woken before settle
    before, start, number = ticks(blas_threads), time.perf_counter(), 0
    while time.perf_counter() - start < 1.5:
        frame(number, control)
        number += 1
        time.sleep(0.002)  # a sensor's pause between frames, when a spinning thread takes the core
    result[name] = ticks(blas_threads) - before
print(json.dumps(result))
"""


def test_integrating_frames_does_not_wake_numpy_blas_threads():
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(Path.home()), "TI_LOG_LEVEL": "error",
                               "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if result["blas_threads"] == 0:
        pytest.skip("numpy's BLAS started no worker threads here (one core, or its thread count set to 1)")
    if result["control"] < 0.2:
        pytest.skip(f"this BLAS does not spin after a call (control loop: {result['control']:.2f} s of CPU)")
    assert result["ours"] <= 0.05, f"numpy's BLAS threads took {result['ours']:.2f} s of CPU in 1.5 s of frames"
