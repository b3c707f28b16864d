"""Throughput and peak memory of ``lidarup upsample`` on a long ROS 2 (mcap storage) bag.

    python -m benchmarks.recordings --messages 200 1000            # micro model, 2 steps
    python -m benchmarks.recordings --messages 1000 --checkpoint CKPT --steps 8

Each size runs in a fresh process (peak RSS = that process's ``ru_maxrss``): it writes a bag of N
PointCloud2 messages made from the real nuScenes HDL-32E sweep of the test fixtures (all 34,688
points, x/y/z/intensity/ring, turned by a random angle and shifted by up to 0.5 m per message,
plus a String message per cloud), then upsamples it with `lidarup_jax.io.recordings.upsample_recording`
and reads nothing back. Memory is bounded when the peak does not grow with N. Without
``--checkpoint`` a random 64x64 micro model (base 8) is used: it measures the recording pipeline
(read, decode, project, write) plus a small sampler, not the paper's network.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import numpy as np

from lidarup_jax.cloud import plan_geometry, prepare_model
from lidarup_jax.data.formats import read_fields
from lidarup_jax.geometry.sensors import get_sensor
from lidarup_jax.io.recordings import upsample_recording
from lidarup_jax.model.checkpoint import restore_params
from lidarup_jax.model.config import ImageSpec, ModelConfig, load_config
from lidarup_jax.model.denoiser import init_params

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "lidar" / "nuscenes_hdl32e"


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def write_bag(path: Path, n: int, seed: int = 0) -> int:
    """A ROS 2 mcap-storage bag of n clouds (and n strings); returns its size in bytes."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore
    from ruamel.yaml import YAML

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    f = read_fields(next(FIXTURE.glob("*.pcd.bin")), fmt="nuscenes")
    base = np.stack([f["x"], f["y"], f["z"], f["intensity"]], axis=1).astype(np.float32)
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4"] * 4 + ["<u2"],
                      "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
    table = np.zeros(base.shape[0], dtype)
    table["intensity"], table["ring"] = base[:, 3], f["ring"]
    fields = [T["sensor_msgs/msg/PointField"](name=k, offset=dtype.fields[k][1], datatype=7 if k != "ring" else 4, count=1)
              for k in dtype.names]
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    t0 = 1_532_402_927_000_000_000
    with open(path / "bench_0.mcap", "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="benchmarks.recordings")
        chans = {}
        for topic, typ in (("/velodyne_points", "sensor_msgs/msg/PointCloud2"), ("/chatter", "std_msgs/msg/String")):
            sid = w.register_schema(typ, "ros2msg", ts.generate_msgdef(typ, ros_version=2)[0].encode())
            chans[topic] = w.register_channel(topic, "cdr", sid, {"offered_qos_profiles": ""})
        for i in range(n):
            a = rng.uniform(0, 2 * np.pi)
            c, s = np.cos(a), np.sin(a)
            dx, dy = rng.uniform(-0.5, 0.5, 2)
            table["x"] = c * base[:, 0] - s * base[:, 1] + dx
            table["y"] = s * base[:, 0] + c * base[:, 1] + dy
            table["z"] = base[:, 2]
            t = t0 + i * 100_000_000
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                           frame_id="velodyne")
            msg = T["sensor_msgs/msg/PointCloud2"](header=hdr, height=1, width=table.shape[0], fields=fields,
                                                   is_bigendian=False, point_step=20, row_step=20 * table.shape[0],
                                                   data=np.frombuffer(table.tobytes(), np.uint8), is_dense=True)
            w.add_message(chans["/velodyne_points"], log_time=t, data=bytes(ts.serialize_cdr(msg, msg.__msgtype__)),
                          publish_time=t)
            w.add_message(chans["/chatter"], log_time=t + 1, publish_time=t + 1,
                          data=bytes(ts.serialize_cdr(T["std_msgs/msg/String"](data=f"msg {i}"), "std_msgs/msg/String")))
        w.finish()
    info = {"version": 8, "storage_identifier": "mcap", "relative_file_paths": ["bench_0.mcap"],
            "duration": {"nanoseconds": (n - 1) * 100_000_000}, "starting_time": {"nanoseconds_since_epoch": t0},
            "message_count": 2 * n, "files": [], "custom_data": {}, "ros_distro": "bench",
            "compression_format": "", "compression_mode": "",
            "topics_with_message_count": [{"topic_metadata": {"name": k, "type": t, "serialization_format": "cdr",
                                                              "offered_qos_profiles": ""}, "message_count": n}
                                          for k, t in (("/velodyne_points", "sensor_msgs/msg/PointCloud2"),
                                                       ("/chatter", "std_msgs/msg/String"))]}
    with open(path / "metadata.yaml", "w") as fh:
        YAML(typ="safe").dump({"rosbag2_bagfile_information": info}, fh)
    return (path / "bench_0.mcap").stat().st_size


def _micro_params():


    config = dataclasses.replace(
        load_config("c"), name="micro-bench", image=ImageSpec(height=64, width=64),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, True),
                          num_groups=4, num_heads=2))
    return init_params(config, jax.random.key(0))


def one(n: int, args) -> dict:
    """Write and upsample an n-message bag in this process; returns the measurements."""

    jax.config.update("jax_compilation_cache_dir", None)
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        src, dst = Path(tmp) / "run", Path(tmp) / "dense"
        t0 = time.perf_counter()
        size = write_bag(src, n)
        t_write = time.perf_counter() - t0
        if args.checkpoint:
            params = restore_params(args.checkpoint)
        else:
            params = _micro_params()
        geom = plan_geometry(params.config, get_sensor("hdl32e"))
        params, _ = prepare_model(params, geom)
        rss_before = _rss_mib()
        peak = [rss_before]
        done = threading.Event()

        def sample():
            while not done.wait(0.05):
                peak[0] = max(peak[0], _rss_mib())

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        first = []
        t0 = time.perf_counter()
        summary = upsample_recording(params, src, dst, geom, steps=args.steps, batch_size=args.batch,
                                     progress=lambda k: first.append(time.perf_counter()) if not first else None)
        secs = time.perf_counter() - t0
        done.set()
        th.join()
        out_size = sum(p.stat().st_size for p in dst.iterdir())
    steady = (n - args.batch) / (t0 + secs - first[0]) if first and n > args.batch else float("nan")
    return {"messages": n, "upsampled": summary.upsampled, "problems": summary.problems, "input_MB": size / 1e6,
            "output_MB": out_size / 1e6, "write_input_s": t_write, "upsample_s": secs, "msg_per_s": n / secs,
            "msg_per_s_after_first_batch": steady, "rss_before_upsample_MiB": rss_before,
            "peak_rss_during_upsample_MiB": peak[0],
            "process_max_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "steps": args.steps, "batch": args.batch, "model": args.checkpoint or "micro 64x64 base 8 (random)"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--messages", type=int, nargs="+", default=[200, 1000])
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--checkpoint")
    p.add_argument("--tmp", help="folder for the bags (default: the system's temporary folder)")
    p.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one, args)))
        return 0
    rows = []
    for n in args.messages:
        cmd = [sys.executable, "-m", "benchmarks.recordings", "--one", str(n), "--steps", str(args.steps),
               "--batch", str(args.batch)] + (["--checkpoint", args.checkpoint] if args.checkpoint else []) + (
               ["--tmp", args.tmp] if args.tmp else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        rows.append(json.loads(out))
        print(json.dumps(rows[-1]), flush=True)
    print("\n| messages | input MB | upsample s | msg/s | msg/s after 1st batch | RSS before MiB | peak RSS MiB |")
    print("|--:|--:|--:|--:|--:|--:|--:|")
    for r in rows:
        print(f"| {r['messages']} | {r['input_MB']:.0f} | {r['upsample_s']:.1f} | {r['msg_per_s']:.2f} | "
              f"{r['msg_per_s_after_first_batch']:.2f} | {r['rss_before_upsample_MiB']:.0f} | "
              f"{r['peak_rss_during_upsample_MiB']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
