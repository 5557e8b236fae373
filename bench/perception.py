"""Perception pipeline speed: per-stage medians and end-to-end rate at 640x360.

Scenes are rendered synthetically (textured table, a box, a cloth and a rope; see
services/perception/synthetic.py), so no simulator is needed. Cases:

- `640x360 rectified`: the simulator's case, frames already rectified at the working size.
- `1280x720 raw -> 640x360`: a ZED-2i-like raw pair with distortion, rectified and downscaled by
  one remap per image (maps built once).
- `full-frame SGBM`: the same with the disparity computed on the whole image instead of a crop
  around the masks (what the crop saves).
- `+ encode`: also builds and encodes the ParticleSnapshot the service publishes.

A real pair follows when scikit-image is installed: Middlebury 2014 "Motorcycle" (quarter size,
741x500, shipped inside scikit-image as `skimage.data.stereo_motorcycle` with ground-truth
disparity and calibration): the SGBM provider's disparity against the truth, median error,
valid fraction and depth error.

With `--data DIR --objects FILE` the first episode of a rendered dataset (`pf datagen --render`) is
timed too, frame by frame, with that task's perception config.

Usage: python bench/perception.py [--frames 40] [--threads N] [--data DIR --objects FILE]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from services.common.messages import ObjectInfo, ParticleSnapshot
from services.perception.calibration import StereoCalibration
from services.perception.config import PerceptionConfig
from services.perception.depth import SgbmDepthProvider
from services.perception.pipeline import STAGES, Pipeline
from services.perception.synthetic import Box, SyntheticCamera, render_stereo

OBJECTS = [
    dict(id=0, name="box", material=1, budget=150, hsv=[[100, 100, 30, 130, 255, 255]]),
    dict(id=1, name="cloth", material=4, budget=200, hsv=[[172, 100, 30, 8, 255, 255]]),
    dict(id=2, name="rope", material=3, budget=150, hsv=[[45, 100, 30, 75, 255, 255]]),
]
BOXES = (Box(0, (0.0, 0.0, 0.03), (0.08, 0.06, 0.06), (40, 60, 200)),
         Box(1, (0.12, 0.05, 0.004), (0.15, 0.12, 0.008), (200, 40, 40)),
         Box(2, (-0.12, 0.06, 0.008), (0.02, 0.18, 0.016), (40, 170, 60)))


class FullFrameSgbm(SgbmDepthProvider):
    """SGBM ignoring the region of interest (the whole frame)."""

    def __call__(self, left, right, roi=None):
        return super().__call__(left, right, None)


def run_case(pipeline: Pipeline, left, right, calib, frames: int, encode: bool) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {s: [] for s in (*STAGES, "encode", "total", "cpu")}
    for i in range(frames + 3):
        c0 = time.process_time()
        t0 = time.perf_counter()
        result = pipeline(left, right, calib)
        enc = 0.0
        if encode:
            t1 = time.perf_counter()
            points, material, ids = result.concatenated()
            snap = ParticleSnapshot(seq=i, scene="bench", points=points, material=material, object_id=ids,
                                    objects=[ObjectInfo(id=o.id, name=o.name, material=o.material,
                                                        present=o.present) for o in result.objects],
                                    ee_points=np.zeros((0, 3), np.float32), source="perception")
            snap.encode()
            enc = time.perf_counter() - t1
        total = time.perf_counter() - t0
        cpu = time.process_time() - c0
        if i < 3:
            continue  # warm-up
        for s in STAGES:
            times[s].append(result.timings[s])
        times["encode"].append(enc)
        times["total"].append(total)
        times["cpu"].append(cpu)
    return times


def middlebury() -> None:
    """SGBM on Middlebury 2014 Motorcycle (scikit-image's copy) against its ground truth."""
    try:
        from skimage.data import stereo_motorcycle
    except ImportError:
        print("\n(real stereo pair skipped: scikit-image is not installed)")
        return
    from services.perception.config import SgbmConfig

    left, right, truth = stereo_motorcycle()
    f, doffs, baseline = 994.978, 31.086, 0.193001  # from stereo_motorcycle's docstring (quarter size)
    print(f"\nreal pair: Middlebury 2014 Motorcycle {left.shape[1]}x{left.shape[0]}, depth = f B / (d + doffs)")
    print(f"{'SGBM':<18}{'ms':>8}{'valid':>8}{'med |dd| px':>13}{'>1px':>7}{'>2px':>7}"
          f"{'med |dz| mm':>13}{'med |dz|/z':>12}")
    for block in (3, 5):
        provider = SgbmDepthProvider(SgbmConfig(num_disparities=64, block_size=block))
        provider(left, right)
        t0 = time.perf_counter()
        disparity = provider(left, right)
        ms = (time.perf_counter() - t0) * 1e3
        has_truth = np.isfinite(truth)
        has_truth[:, :64] = False  # SGBM leaves the first num_disparities columns unmatched
        ok = has_truth & (disparity > 0)
        err = np.abs(disparity[ok] - truth[ok])
        z_true = f * baseline / (truth[ok] + doffs)
        z_est = f * baseline / (disparity[ok] + doffs)
        dz = np.abs(z_est - z_true)
        print(f"{f'block {block}, 64 disp':<18}{ms:>8.0f}{ok.sum() / has_truth.sum():>8.3f}{np.median(err):>13.3f}"
              f"{np.mean(err > 1):>7.3f}{np.mean(err > 2):>7.3f}{np.median(dz) * 1e3:>13.1f}"
              f"{np.median(dz / z_true) * 100:>11.2f}%")
    print(f"(true depth {z_true.min():.2f}..{z_true.max():.2f} m)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="timed frames per case")
    parser.add_argument("--threads", type=int, default=0, help="cv2.setNumThreads (0: OpenCV default)")
    parser.add_argument("--data", default=None, help="rendered dataset folder: also time its first episode")
    parser.add_argument("--objects", default=None, help="perception config YAML for --data")
    args = parser.parse_args()
    if args.threads:
        cv2.setNumThreads(args.threads)

    cam = SyntheticCamera.look_at([0.0, -0.65, 0.65], [0.0, 0.0, 0.0], size=(640, 360))
    small = render_stereo(cam, BOXES, seed=3)
    cam_hd = SyntheticCamera.look_at([0.0, -0.65, 0.65], [0.0, 0.0, 0.0], size=(1280, 720))
    hd = render_stereo(cam_hd, BOXES, seed=3, supersample=1)
    calib_small = StereoCalibration.rectified(cam.K, cam.baseline, cam.size, cam.T_base_cam)
    # A raw ZED-like calibration: small distortion and a slight relative rotation force a real remap.
    calib_hd = StereoCalibration(size=(1280, 720), K_left=cam_hd.K, D_left=np.array([-0.02, 0.004, 0, 0, 0]),
                                 K_right=cam_hd.K, D_right=np.array([-0.02, 0.004, 0, 0, 0]),
                                 R=cv2.Rodrigues(np.array([0.0005, 0.0, 0.0]))[0], T=np.array([-0.12, 0, 0]),
                                 T_base_cam=cam_hd.T_base_cam)
    config = PerceptionConfig(objects=OBJECTS)
    cases = [
        ("640x360 rectified", Pipeline(config), small.left, small.right, calib_small, False),
        ("1280x720 raw -> 640x360", Pipeline(config), hd.left, hd.right, calib_hd, False),
        ("640x360 full-frame SGBM", Pipeline(config, depth=FullFrameSgbm(config.sgbm)),
         small.left, small.right, calib_small, False),
        ("640x360 rectified + encode", Pipeline(config), small.left, small.right, calib_small, True),
    ]
    if args.data:
        from services.perception.config import load_config
        from services.sim.dataset import episode_paths, read_episode

        ep = read_episode(episode_paths(args.data)[0])
        r = ep.render
        h, w = r.left.shape[1:3]
        calib_ep = StereoCalibration.rectified(r.K.astype(np.float64), r.baseline, (w, h),
                                               r.T_base_cam.astype(np.float64))
        config_ep = load_config(args.objects) if args.objects else PerceptionConfig(objects=OBJECTS)
        cases.append((f"sim {ep.task} (frame 0)", Pipeline(config_ep), r.left[0], r.right[0], calib_ep, True))
        cases.append((f"sim {ep.task} no LR check", Pipeline(PerceptionConfig.from_dict(
            {**config_ep.to_dict(), "sgbm": {**config_ep.to_dict()["sgbm"], "lr_check": False}})),
            r.left[0], r.right[0], calib_ep, True))
    cols = (*STAGES, "encode", "total", "cpu")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"perception pipeline, {args.frames} frames per case, median ms per stage "
          f"(cv2 threads {cv2.getNumThreads()}, {os.cpu_count()} CPUs, load average {load:.1f}); "
          "cpu = process CPU time per frame, Hz = 1 / total (wall)")
    print(f"{'case':<28}" + "".join(f"{c[:10]:>11}" for c in cols) + f"{'Hz':>8}")
    for name, pipeline, left, right, calib, encode in cases:
        times = run_case(pipeline, left, right, calib, args.frames, encode)
        med = {c: float(np.median(times[c])) * 1e3 for c in cols}
        print(f"{name:<28}" + "".join(f"{med[c]:>11.2f}" for c in cols) + f"{1e3 / med['total']:>8.1f}")
    middlebury()


if __name__ == "__main__":
    main()
