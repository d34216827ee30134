"""Options shared by several subcommands (typer's side only: what they turn into is built by
scfusion_ti.cli_support)."""

from __future__ import annotations

import typer

ConfigFile = typer.Option(None, "--config", help="YAML config file (see `scfusion config dump`).")
SetOverrides = typer.Option(
    None, "--set", help="Override one value, e.g. --set submap.tau_t=60 (repeatable)."
)

# --- where independent tasks run (gen-data's rooms, benchmark's runs; scfusion_ti.executors) -----
ExecutorKind = typer.Option(
    "local", "--executor", help="local (processes on this machine) or ray (one Ray task per room or run; "
    "needs the ray extra). The outputs are the same either way."
)
RayAddress = typer.Option(
    None, "--ray-address", help="With --executor ray: join this running cluster (HEAD:6379, as `ray start --head` "
    "prints, or auto for one started on this machine); default: start a Ray instance here with --workers CPUs."
)

# --- reading a recorded sequence (inspect, run) -----------------------------------------------
UpAxis = typer.Option(
    None,
    "--up",
    help="World up axis: x, y, z, -x, -y, -z or auto (minus the first camera's y axis, snapped). "
    "Default: z for ScanNet and sim:, auto for TUM and Redwood.",
)
Every = typer.Option(1, "--every", help="Use every K-th frame.")
Frames = typer.Option(None, "--frames", help="Use at most N frames (after --every).")
Intrinsics = typer.Option(
    None, "--intrinsics", help="Depth intrinsics 'fx,fy,cx,cy', overriding the format's (e.g. 525,525,319.5,239.5)."
)
Trajectory = typer.Option(
    None, "--trajectory", help="Redwood: the .log to use (default trajectory.log, else the only .log)."
)
DepthScale = typer.Option(
    None, "--depth-scale", help="Raw depth units per metre, overriding the format's (ScanNet and Redwood 1000, "
    "TUM 5000; 1 for depth stored in metres)."
)
FormatName = typer.Option(
    None, "--format", help="Read SOURCE as this format instead of detecting it: scannet, tum, redwood, 7scenes, "
    "replica, sens (a ScanNet .sens file, or a folder holding one) or rosbag (.bag, .db3, .mcap, a ROS 2 bag folder)."
)

# --- poses from the depth, rosbag topics (run, inspect) ------------------------------------------
Odometry = typer.Option(
    None, "--odometry", help="Estimate the camera poses from the depth frames: kiss-icp (the odometry extra), "
    "for recordings without poses; the recorded poses, if any, then only place the first frame "
    "(odometry.method; none: the recording's poses)."
)
DepthTopic = typer.Option(None, "--depth-topic", help="rosbag: the depth image topic (16UC1 or 32FC1; default: "
                          "detected).")
CameraInfoTopic = typer.Option(None, "--camera-info-topic", help="rosbag: the CameraInfo topic of the depth "
                               "camera (default: the depth topic's camera_info).")
PoseTopic = typer.Option(None, "--pose-topic", help="rosbag: a PoseStamped or Odometry topic with the camera's "
                         "poses, or tf (/tf and /tf_static); default: detected, none without such topics.")
