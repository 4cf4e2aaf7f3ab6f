#!/usr/bin/env python3
"""Generates fixtures/: a tiny synthetic nuScenes-format dataset (1 scene, 5 samples, 6 cameras,
214x120 JPEGs), a rig file over the same frames, and a small model config.

The poses are chosen so the expected network inputs can be reasoned out by hand in the tests:
the ego drives 2 m forward per sample while turning 0.05 rad left, with no roll or pitch, and every
camera record shares the lidar's ego pose. Needs numpy and Pillow.
"""
import json
import math
import os
import shutil

import numpy as np
from PIL import Image

ROOT = os.path.join(os.path.dirname(__file__), "..", "fixtures")
CAMS = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
YAWS = [55, 0, -55, 110, 180, -110]  # camera headings in degrees
W, H = 214, 120


def tok(*parts):
    import hashlib
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def quat_z(a):
    return [math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]


def cam_quat(yaw_deg):
    """Camera-to-ego rotation: camera z forward along the heading, x right, y down."""
    a = math.radians(yaw_deg)
    z = np.array([math.cos(a), math.sin(a), 0.0])
    x = np.array([math.sin(a), -math.cos(a), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    r = np.stack([x, y, z], axis=1)
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    if w > 1e-6:
        return [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    # 180 degree case
    xq = math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    return [(r[2, 1] - r[1, 2]) / (4 * xq), xq, (r[0, 1] + r[1, 0]) / (4 * xq), (r[0, 2] + r[2, 0]) / (4 * xq)]


def main():
    nroot = os.path.join(ROOT, "nuscenes")
    shutil.rmtree(nroot, ignore_errors=True)
    meta = os.path.join(nroot, "v1.0-mini")
    os.makedirs(meta)
    rng = np.random.default_rng(3)
    scene, log = tok("scene"), tok("log")
    sensors, calib, samples, sdata, poses = [], [], [], [], []
    intr = [[150.0, 0.0, 107.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]]
    for c, yaw in zip(CAMS, YAWS):
        sensors.append({"token": tok("sensor", c), "channel": c, "modality": "camera"})
        a = math.radians(yaw)
        calib.append({"token": tok("calib", c), "sensor_token": tok("sensor", c),
                      "translation": [1.0 * math.cos(a), 0.5 * math.sin(a), 1.6],
                      "rotation": cam_quat(yaw), "camera_intrinsic": intr})
    sensors.append({"token": tok("sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"})
    calib.append({"token": tok("calib", "LIDAR_TOP"), "sensor_token": tok("sensor", "LIDAR_TOP"),
                  "translation": [0.9, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []})
    n = 5
    x, y, heading = 400.0, 1200.0, 0.3
    for i in range(n):
        ts = 1_600_000_000_000_000 + i * 500_000
        st = tok("sample", i)
        samples.append({"token": st, "timestamp": ts, "scene_token": scene,
                        "prev": tok("sample", i - 1) if i else "", "next": tok("sample", i + 1) if i < n - 1 else ""})
        pose = tok("pose", i)
        poses.append({"token": pose, "timestamp": ts, "rotation": quat_z(heading), "translation": [x, y, 0.0]})
        # a sweep record first, as in the real dataset
        sdata.append({"token": tok("sweep", i), "sample_token": st, "ego_pose_token": pose,
                      "calibrated_sensor_token": tok("calib", "CAM_FRONT"), "timestamp": ts - 100,
                      "fileformat": "jpg", "is_key_frame": False, "height": H, "width": W,
                      "filename": f"sweeps/CAM_FRONT/sweep_{i}.jpg", "prev": "", "next": ""})
        for c in CAMS + ["LIDAR_TOP"]:
            fn = f"samples/{c}/{c}_{i}.jpg" if c != "LIDAR_TOP" else f"samples/LIDAR_TOP/{i}.pcd.bin"
            sdata.append({"token": tok("sd", c, i), "sample_token": st, "ego_pose_token": pose,
                          "calibrated_sensor_token": tok("calib", c), "timestamp": ts,
                          "fileformat": "jpg" if c != "LIDAR_TOP" else "pcd", "is_key_frame": True,
                          "height": H, "width": W, "filename": fn, "prev": "", "next": ""})
            if c != "LIDAR_TOP":
                os.makedirs(os.path.join(nroot, "samples", c), exist_ok=True)
                # smooth random texture: survives JPEG, differs per camera and frame
                base = rng.random((H // 8 + 1, W // 8 + 1, 3))
                img = np.kron(base, np.ones((8, 8, 1)))[:H, :W] * 255
                Image.fromarray(img.astype(np.uint8)).save(os.path.join(nroot, fn), quality=90)
        x += 2.0 * math.cos(heading)
        y += 2.0 * math.sin(heading)
        heading += 0.05
    tables = {"sample": samples, "sample_data": sdata, "calibrated_sensor": calib, "sensor": sensors,
              "ego_pose": poses, "log": [{"token": log, "location": "synthetic"}],
              "scene": [{"token": scene, "log_token": log, "nbr_samples": n, "name": "scene-0001",
                         "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                         "description": "fixture"}]}
    for k, v in tables.items():
        with open(os.path.join(meta, k + ".json"), "w") as f:
            json.dump(v, f, indent=1)
    # The rig file: the last three samples' frames, camera-to-ego poses, ego poses.
    rig = {"cameras": [{"name": s["channel"], "intrinsics": c["camera_intrinsic"],
                        "translation": c["translation"], "rotation": c["rotation"]}
                       for c, s in zip(calib[:6], sensors[:6])],
           "frames": [{"images": {c: f"nuscenes/samples/{c}/{c}_{i}.jpg" for c in CAMS},
                       "ego_pose": {"translation": poses[i]["translation"], "rotation": poses[i]["rotation"]}}
                      for i in range(2, 5)]}
    with open(os.path.join(ROOT, "rig.json"), "w") as f:
        json.dump(rig, f, indent=1)
    cfg = {"TIME_RECEPTIVE_FIELD": 3, "N_FUTURE_FRAMES": 4,
           "IMAGE": {"FINAL_DIM": [64, 128], "RESIZE_SCALE": 0.6, "TOP_CROP": 8,
                     "ORIGINAL_HEIGHT": H, "ORIGINAL_WIDTH": W, "NAMES": CAMS},
           "LIFT": {"X_BOUND": [-50.0, 50.0, 2.5], "Y_BOUND": [-50.0, 50.0, 2.5],
                    "Z_BOUND": [-10.0, 10.0, 20.0], "D_BOUND": [2.0, 50.0, 4.0]},
           "MODEL": {"ENCODER": {"NAME": "efficientnet-b0", "DOWNSAMPLE": 8, "OUT_CHANNELS": 16,
                                 "USE_DEPTH_DISTRIBUTION": True},
                     "STCONV": {"LATENT_DIM": 8, "NUM_FEATURES": [8, 8, 12, 12, 16], "NUM_BLOCKS": 3,
                                "INPUT_EGOPOSE": True}},
           "SEMANTIC_SEG": {"WEIGHTS": [1.0, 2.0]}}
    with open(os.path.join(ROOT, "tiny_config.json"), "w") as f:
        json.dump(cfg, f, indent=1)


if __name__ == "__main__":
    main()
