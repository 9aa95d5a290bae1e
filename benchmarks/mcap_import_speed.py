"""dwmp import-mcap speed on a real ROS 2 log: × real time, target >= 20×.

The log is written here with the real mcap ROS 2 writer (CDR, standard message definitions), as a
G1 deployment records it: sensor_msgs/JointState at 500 Hz (29 joints with velocities and
efforts), sensor_msgs/Imu at 200 Hz, nav_msgs/Odometry at 100 Hz and 16UC1 depth at 30 Hz (a
smooth floor-and-obstacle scene with sensor noise and holes) with its sensor_msgs/CameraInfo (a
D435's 87 x 58 degrees at the chosen size), zstd chunks; the importer reprojects every image into
the dataset's 64x64 camera. The import is then
timed end to end in this process — conversion onto the 50 Hz wire format and writing the LeRobot
dataset through the collector's EpisodeWriter — with lerobot already imported (its import is a
fixed ~3 s per process, reported separately). The conversion alone is timed on a second run.
Writes benchmarks/results/mcap_import_speed.json (the source of RESULTS.md's table).

    python benchmarks/mcap_import_speed.py [--seconds 120] [--depth-size 106x60]
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

import _record
import numpy as np

from dwmp_data.camera import Pinhole
from dwmp_data.mcap_io import geometry as geo
from dwmp_data.mcap_io.ros2_import import ImportOptions, convert_log, import_logs
from dwmp_data.mcap_io.ros2_msgs import Ros2LogWriter
from dwmp_data.mcap_io.topic_map import TopicMap
from dwmp_data.spec import DEFAULT_JOINT_POS, JOINT_NAMES

RATES = {"joint_states": 500, "imu": 200, "odometry": 100, "depth": 30}
#: Issue 6's target for the end-to-end import (x real time).
TARGET_RT = 20.0


def depth_frame(rng: np.random.Generator, h: int, w: int, t: float) -> np.ndarray:
    """Floor receding with the row, a box 1-2 m ahead drifting closer, Gaussian noise ~ z², holes."""
    rows = np.linspace(0.4, 2.9, h)[:, None] * np.ones((1, w))
    box = (np.abs(np.arange(w) - w / 2) < w / 6)[None, :] & (np.arange(h) < h / 2)[:, None]
    z = np.where(box, 2.0 - 0.5 * math.sin(0.3 * t), rows)
    z = z + rng.normal(0, 1, z.shape) * 0.002 * z * z
    z[rng.random(z.shape) < 0.01] = 0.0
    return np.rint(np.clip(z, 0, 3.5) * 1000).astype(np.uint16)


def write_log(path: Path, seconds: float, depth_size: tuple[int, int], t0_ns: int = 1_760_000_000_003_000_000) -> dict:
    rng = np.random.default_rng(0)
    events = []
    for role, hz in RATES.items():
        offset = {"joint_states": 0, "imu": 700_000, "odometry": 1_300_000, "depth": 4_100_000}[role]
        n = int(seconds * hz)
        events += [(t0_ns + offset + (i * 1_000_000_000) // hz, role) for i in range(n)]
    events.sort()
    w_img, h_img = depth_size
    camera = Pinhole.centred(w_img, h_img, 87.0, 58.0)
    phases = np.linspace(0, math.pi, len(JOINT_NAMES))
    with Ros2LogWriter(path) as log:
        for t_ns, role in events:
            s = (t_ns - t0_ns) / 1e9
            yaw = 0.05 * s
            q = geo.multiply(
                geo.from_axis_angle([0, 0, 1], yaw), geo.from_axis_angle([0, 1, 0], 0.05 * math.sin(2 * math.pi * s))
            )
            if role == "joint_states":
                pos = DEFAULT_JOINT_POS + 0.3 * np.sin(2 * math.pi * s + phases)
                vel = 0.6 * math.pi * np.cos(2 * math.pi * s + phases)
                log.joint_state("/joint_states", t_ns, JOINT_NAMES, pos, vel, np.zeros(len(JOINT_NAMES)))
            elif role == "imu":
                log.imu("/imu", t_ns, q, [0.0, 0.1 * math.pi * math.cos(2 * math.pi * s), 0.05])
            elif role == "odometry":
                log.odometry(
                    "/odom", t_ns, [0.4 * s * math.cos(yaw), 0.4 * s * math.sin(yaw), 0.75], q, [0.4, 0, 0], [0, 0, 0.05]
                )
            else:
                log.image("/camera/depth/image_rect_raw", t_ns, depth_frame(rng, h_img, w_img, s))
                log.camera_info("/camera/depth/camera_info", t_ns, camera)
    return {role: int(seconds * hz) for role, hz in RATES.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="length of the synthetic log")
    ap.add_argument("--depth-size", default="106x60", help="depth image WxH in the log (reprojected to 64x64 on import)")
    _record.add_results_arg(ap, "mcap_import_speed")
    args = ap.parse_args()
    clock = _record.start()
    size = tuple(int(x) for x in args.depth_size.lower().split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="dwmp-bench-mcap-"))
    try:
        log_path = tmp / "g1.mcap"
        t = time.perf_counter()
        counts = write_log(log_path, args.seconds, size)
        write_s = time.perf_counter() - t
        mb = log_path.stat().st_size / 1e6
        from dwmp_data.lerobot_io import _lerobot

        t = time.perf_counter()
        _lerobot()
        lerobot_s = time.perf_counter() - t
        t = time.perf_counter()
        res = import_logs(
            [log_path], TopicMap(), tmp / "ds" / "local" / "bench", "local/bench", ImportOptions(), log=lambda *_: None
        )
        import_s = time.perf_counter() - t
        t = time.perf_counter()
        conv = convert_log(log_path, TopicMap())
        convert_s = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"log: {args.seconds:g} s, "
        + ", ".join(f"{r} {RATES[r]} Hz ({n} msgs)" for r, n in counts.items())
        + f", depth {size[0]}x{size[1]} 16UC1; {mb:.1f} MB, written in {write_s:.1f} s"
    )
    print(f"imported: {res.written} episode(s), {res.frames} frames at 50 Hz")
    print(f"lerobot import (once per process): {lerobot_s:5.2f} s")
    print(f"convert only      : {convert_s:6.2f} s  {args.seconds / convert_s:6.1f}x real time  ({conv.frames} frames)")
    print(f"import end to end : {import_s:6.2f} s  {args.seconds / import_s:6.1f}x real time  (target >= {TARGET_RT:g}x)")
    _record.write(
        args.results,
        "mcap_import_speed",
        args,
        {
            "log_s": args.seconds,
            "rates_hz": RATES,
            "messages": counts,
            "depth_size": list(size),
            "log_mb": mb,
            "log_write_s": write_s,
            "lerobot_import_s": lerobot_s,
            "episodes": res.written,
            "frames": res.frames,
            "convert_s": convert_s,
            "convert_rt": args.seconds / convert_s,
            "convert_frames": conv.frames,
            "import_s": import_s,
            "import_rt": args.seconds / import_s,
            "target_import_rt": TARGET_RT,
        },
        clock,
    )


if __name__ == "__main__":
    main()
