"""The Python module against the shared upstream cases and its own contract (run by .ci/run)."""
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from safetensors.numpy import load_file

import powerbev

ROOT = pathlib.Path(__file__).resolve().parents[2]
PARITY = pathlib.Path(os.environ.get("POWERBEV_PARITY_DIR", ROOT.parent / "shared" / "parity"))
CASE = PARITY / "small_b0.case.safetensors"
WEIGHTS = PARITY / "small_b0.weights.safetensors"
TOL = 1e-4  # the Rust parity tests' tolerance for every network tensor


def rel_l2(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def case():
    assert CASE.exists(), f"parity cases not found at {PARITY} (set POWERBEV_PARITY_DIR)"
    return load_file(str(CASE))


@pytest.fixture(scope="module")
def engine():
    return powerbev.Engine(WEIGHTS, threads=2)


def inputs(case):
    return [case[k] for k in ("image", "intrinsics", "extrinsics", "future_egomotion")]


def check_against_reference(out, case):
    assert out["segmentation"].dtype == np.float32 and out["instance"].dtype == np.int64
    assert out["segmentation"].shape == case["segmentation"].shape
    assert rel_l2(out["segmentation"], case["segmentation"]) <= TOL
    assert rel_l2(out["instance_flow"], case["instance_flow"]) <= TOL
    assert np.array_equal(out["instance"], case["instance"])


def test_engine_describes_itself(engine):
    assert engine.cameras[0] == "CAM_FRONT_LEFT" and len(engine.cameras) == 6
    assert engine.config["MODEL"]["ENCODER"]["NAME"] == "efficientnet-b0"
    frames, x, y = engine.grid
    assert frames == engine.config["N_FUTURE_FRAMES"] + 2 and (x, y) == (40, 32)


def test_predict_from_numpy_equals_upstream(engine, case):
    out = engine.predict(*inputs(case))
    check_against_reference(out, case)
    ids = {t["id"] for t in out["trajectories"]}
    assert ids == set(np.unique(case["instance"][0, 1])) - {0}


def test_predict_from_torch_equals_upstream(engine, case):
    import torch

    out = engine.predict(*[torch.from_numpy(a.copy()) for a in inputs(case)])
    check_against_reference(out, case)
    # A non-contiguous (permuted) tensor is converted, not refused.
    img = torch.from_numpy(case["image"].copy()).permute(0, 1, 2, 3, 5, 4).contiguous().permute(0, 1, 2, 3, 5, 4)
    assert not img.is_contiguous()
    out2 = engine.predict(img, *inputs(case)[1:])
    assert np.array_equal(out2["instance"], out["instance"])


def test_warmed_up_engine_equals_upstream(case):
    # A fresh engine warmed up on synthetic inputs (other images, another rig) still gives
    # upstream's result, bit for bit the cold engine's.
    warm = powerbev.Engine(WEIGHTS, threads=2)
    assert warm.warm_up() is None
    out = warm.predict(*inputs(case))
    check_against_reference(out, case)
    cold = powerbev.Engine(WEIGHTS, threads=2).predict(*inputs(case))
    assert np.array_equal(out["segmentation"], cold["segmentation"])
    assert np.array_equal(out["instance_flow"], cold["instance_flow"])


def test_parity_report(case):
    r = powerbev.parity(CASE)
    assert r["pass"] is True and r["instance"]["mismatched_cells"] == 0
    assert r["tensors"]["segmentation"]["rel_l2"] <= TOL


def test_streaming_raw_frames_equals_batch():
    # The fixture rig fits fixtures/tiny_config.json; weights for it: `powerbev init-weights
    # --config fixtures/tiny_config.json --out W` (.ci/run makes them).
    w = os.environ.get("POWERBEV_TINY_WEIGHTS")
    assert w and pathlib.Path(w).exists(), "set POWERBEV_TINY_WEIGHTS to weights of tiny_config"
    e = powerbev.Engine(w, config=str(ROOT / "fixtures" / "tiny_config.json"))
    batch_inputs, frames = powerbev.load_rig(ROOT / "fixtures" / "rig.json", e)
    batch = e.predict(**batch_inputs)
    s = e.stream()
    outs = [s.push(**f) for f in frames]
    assert outs[0] is None and outs[1] is None and outs[2] is not None
    assert len(s) == 3
    for k in ("segmentation", "instance_flow", "instance"):
        assert np.array_equal(outs[2][k], batch[k]), k
    # The images may also come as one (N, H, W, 3) array.
    s2 = e.stream()
    for f in frames:
        last = s2.push(np.stack(f["images"]), f["intrinsics"], f["cam_to_ego"], f["ego_to_world"])
    assert np.array_equal(last["instance"], batch["instance"])


def test_bad_inputs_raise_value_error_naming_the_tensor(engine, case):
    image, k, e, ego = inputs(case)
    with pytest.raises(ValueError, match="image"):
        engine.predict(image[:, :, :5], k, e, ego)
    bad = k.copy()
    bad[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="intrinsics"):
        engine.predict(image, bad, e, ego)
    with pytest.raises(ValueError, match="future_egomotion"):
        engine.predict(image, k, e, ego[..., :5])
    with pytest.raises(ValueError, match="extrinsics"):
        engine.predict(image, k, "not an array", ego)
    s = engine.stream()
    rgb = np.zeros((20, 30, 3), np.uint8)
    kk = np.tile(np.array([[20, 0, 15], [0, 20, 10], [0, 0, 1]], np.float32), (6, 1, 1))
    ee = np.tile(np.eye(4, dtype=np.float32), (6, 1, 1))
    with pytest.raises(ValueError, match="images"):
        s.push([rgb] * 5, kk, ee, np.eye(4))
    with pytest.raises(ValueError, match=r"images\[2\] \(CAM_FRONT_RIGHT\)"):
        s.push([rgb, rgb, rgb[..., :2], rgb, rgb, rgb], kk, ee, np.eye(4))
    with pytest.raises(ValueError, match="ego_to_world"):
        s.push([rgb] * 6, kk, ee, np.eye(3))
    with pytest.raises(ValueError, match="No such file"):
        powerbev.Engine("/nonexistent/weights.safetensors")
    assert len(s) == 0


def test_two_threads_share_one_engine_and_the_gil_is_released(engine, case):
    ref = engine.predict(*inputs(case))["instance"]
    results, spans = [None, None], [None, None]

    def work(i):
        t0 = time.perf_counter()
        for _ in range(3):
            results[i] = engine.predict(*inputs(case))["instance"]
        spans[i] = (t0, time.perf_counter())

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    ticks = 0
    for t in threads:
        t.start()
    # Pure-Python work on the main thread: it only advances while the workers' compute has
    # the GIL released.
    while any(t.is_alive() for t in threads):
        ticks += 1
        time.sleep(0.001)
    for t in threads:
        t.join()
    assert all(np.array_equal(r, ref) for r in results)
    (a0, a1), (b0, b1) = spans
    assert a0 < b1 and b0 < a1, "the two threads did not overlap"
    busy_ms = (max(a1, b1) - min(a0, b0)) * 1e3
    # Held during compute, the GIL would let the main thread step only between predictions
    # (a handful of steps); released, it steps about once per millisecond throughout.
    print(f"main thread made {ticks} steps in {busy_ms:.0f} ms of compute")
    assert ticks >= busy_ms / 4, f"main thread made {ticks} steps in {busy_ms:.0f} ms of compute"


def test_bf16_precision_option(engine, case):
    """precision="bf16": outputs within the stated bf16 bound of upstream's f32 (and not the
    f32 bits where the CPU has AMX); a bad precision names the argument."""
    out32 = engine.predict(*inputs(case))
    bf = powerbev.Engine(WEIGHTS, threads=2, precision="bf16")
    out = bf.predict(*inputs(case))
    for k in ("segmentation", "instance_flow"):
        assert rel_l2(out[k], case[k]) <= 0.05  # parity::BF16_OUTPUT_TOL
    amx = "amx_bf16" in pathlib.Path("/proc/cpuinfo").read_text()
    if amx and not os.environ.get("POWERBEV_DISABLE_AMX"):
        assert bf.precision == "bf16"
        assert not np.array_equal(out["segmentation"], out32["segmentation"])
    elif "avx512_bf16" not in pathlib.Path("/proc/cpuinfo").read_text():
        assert bf.precision == "f32"  # no bf16 products on this CPU
    assert (bf.bf16_kernel is not None) == (bf.precision == "bf16")
    assert engine.bf16_kernel is None
    with pytest.raises(ValueError, match="precision"):
        powerbev.Engine(WEIGHTS, precision="f8")


def test_the_portable_bf16_kernel_runs_anywhere():
    """POWERBEV_BF16_PORTABLE=1 with AMX off (the kernel is chosen once per process, so in a
    child): bf16 in effect on any CPU, and the kernel named."""
    code = (
        "import sys, powerbev\n"
        "e = powerbev.Engine(sys.argv[1], threads=2, precision='bf16')\n"
        "print(e.precision, e.bf16_kernel)\n"
    )
    env = dict(os.environ, POWERBEV_DISABLE_AMX="1", POWERBEV_BF16_PORTABLE="1")
    out = subprocess.run([sys.executable, "-c", code, str(WEIGHTS)], env=env,
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["bf16", "portable"], out


def test_f16_precision_on_a_cpu_is_f32(engine, case):
    """precision="f16" (the GPU's half products): on a CPU the f32 path, its numbers exactly."""
    out32 = engine.predict(*inputs(case))
    f16 = powerbev.Engine(WEIGHTS, threads=2, precision="f16")
    assert f16.precision == "f32" and engine.precision == "f32"
    out = f16.predict(*inputs(case))
    for k in ("segmentation", "instance_flow"):
        assert np.array_equal(out[k], out32[k]), k
