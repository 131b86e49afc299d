"""Benchmark: synthetic-scene generation and MCAP keyframe reads (ours vs plain mcap loops).

Generates one synthetic scene at nuScenes-like density (6 cameras 1600x900 JPEG, 10 Hz sweeps),
then reads every keyframe (sweep + 6 images + poses + ground truth) three ways (and, for the
stages that need less, its poses alone and its ground truth alone):
  ours        SceneLog.keyframe(i) in random order (index lookups, one chunk window each);
  sequential  one plain `mcap` iter_decoded_messages() pass over the whole file, collecting
              the keyframes' messages (the best a non-indexed reader can do, all keyframes at once);
  naive       random access without the index: a full plain-mcap pass per keyframe.
Prints the figures and writes bench/results/sensor_logs.json.

    python bench/bench_sensor_logs.py [--keyframes 10] [--width 1600 --height 900]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, write_results  # noqa: E402

from cm3d_pipeline.sensors import SceneLog  # noqa: E402
from cm3d_pipeline.synth import SynthConfig, generate_scene  # noqa: E402


def plain_pass(path: Path, times: set[int], log: SceneLog) -> int:
    """One plain mcap pass over the file, decoding the messages at the given times.

    Point clouds and annotations go through the same decoders SceneLog uses, so only the
    access path differs between the approaches.
    """
    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            if message.log_time in times:
                if channel.topic == "/LIDAR_TOP":
                    log._decode_points(decoded, message.log_time)
                elif channel.topic == "/annotations":
                    log._parse_annotations(decoded, 0, message.log_time)
                elif channel.topic.endswith("/image"):
                    bytes(decoded.data)
                n += 1
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keyframes", type=int, default=10)
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    args = parser.parse_args()

    config = SynthConfig().with_overrides(num_keyframes=args.keyframes, image_width=args.width, image_height=args.height)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench-0000.mcap"
        start = time.perf_counter()
        generate_scene(path, config, seed=0, name="bench-0000")
        gen_s = time.perf_counter() - start
        size_mb = path.stat().st_size / 1e6

        with SceneLog(path) as log:
            n = log.num_keyframes
            num_points = log.keyframe(0).sweep.points.shape[0]
            order = np.random.default_rng(0).permutation(n)
            times = set()
            for kf in log.info.keyframes:
                times.add(kf.lidar_timestamp_ns)
                times.update(t for t in kf.camera_timestamps_ns.values() if t is not None)

            def ours() -> None:
                for i in order:
                    log.keyframe(int(i))

            open_s = best_of(lambda: SceneLog(path).close())
            ours_s = best_of(ours)
            sweeps3_s = best_of(lambda: [log.sweeps(int(i), 3) for i in order])
            poses_s = best_of(lambda: [log.keyframe_poses(int(i)) for i in order])
            annotations_s = best_of(lambda: [log.annotations(int(i)) for i in order])
            decode_s = best_of(lambda: [log.decode_image(img) for img in log.keyframe(0).images.values()], repeats=2)
            seq_s = best_of(lambda: plain_pass(path, times, log))
            naive_one_s = best_of(lambda: plain_pass(path, {next(iter(times))}, log), repeats=2)
            naive_s = naive_one_s * n

    figures = {
        "scene": {"keyframes": n, "sweeps": config.timing.num_sweeps, "points_per_sweep": int(num_points),
                  "image_size": [args.width, args.height], "file_mb": round(size_mb, 1)},
        "generation_s": round(gen_s, 2),
        "generation_s_per_keyframe": round(gen_s / n, 3),
        "open_ms": round(open_s * 1e3, 1),
        "ours_keyframes_per_s": round(n / ours_s, 1),
        "ours_ms_per_keyframe": round(ours_s / n * 1e3, 1),
        "ours_3_sweeps_ms_per_keyframe": round(sweeps3_s / n * 1e3, 1),
        "ours_poses_alone_ms_per_keyframe": round(poses_s / n * 1e3, 2),
        "ours_annotations_alone_ms_per_keyframe": round(annotations_s / n * 1e3, 2),
        "ratio_keyframe_vs_annotations_alone": round(ours_s / annotations_s, 1),
        "jpeg_decode_ms_per_image": round(decode_s / 6 * 1e3, 1),
        "plain_sequential_keyframes_per_s": round(n / seq_s, 1),
        "plain_naive_random_keyframes_per_s": round(n / naive_s, 2),
        "ratio_ours_vs_plain_sequential": round(seq_s / ours_s, 2),
        "ratio_ours_vs_plain_naive_random": round(naive_s / ours_s, 1),
    }
    for key, value in figures.items():
        print(f"{key:40s} {value}")
    print(f"written to {write_results('sensor_logs', figures)}")


if __name__ == "__main__":
    main()
