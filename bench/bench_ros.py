"""Benchmark of the ROS 2 node suite across processes (loopback, own domain).

Starts the arm driver (fake backend, real time) and the predictor in separate processes through
the launcher, then measures from this process:

- PredictPush round trip (150-step prediction, 151-pose Path back), median and p95, beside the
  predictor's own compute time (``compute_time`` of the response), for the ``attached`` baseline
  and for a KDEF-GA model trained on 8 simulated pushes;
- the named baseline: a std_srvs/Trigger round trip to the arm driver (``/pushpredict/stop``)
  in the same run, and the ratio of the PredictPush transport overhead to it;
- PredictPushes (64 candidates fanned about the default push, 150 steps) with the default (fast)
  KDEF-GA model, without and with 8 sampled rollouts per candidate, against 64 PredictPush calls
  one after the other (estimated from the single-call median of the same run); PredictPush with
  the numpy reference engine against the fast one (same fitted model);
- the JointState publish rate, idle and during a push, against the configured 30 Hz.

    .venv/bin/python bench/bench_ros.py [--single 20] [--many 3]
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def main() -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--single", type=int, default=20, help="PredictPush calls per KDEF-GA engine")
    ap.add_argument("--many", type=int, default=3, help="PredictPushes calls without samples")
    args = ap.parse_args()
    n_single, n_many = args.single, args.many
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from pushpredict_core.predictors import make_predictor
    from pushpredict_ros import common as C
    from pushpredict_ros.clients import SuiteClient, default_push
    from pushpredict_ros.model_store import save_generation
    from pushpredict_ros.ros_env import ensure_local_discovery, per_run_domain_id
    from rig_sim.dataset import simulate_pushes

    domain = ensure_local_discovery(per_run_domain_id())
    tmp = Path(tempfile.mkdtemp(prefix="bench_ros_"))
    eps = simulate_pushes("box", "forward", 8, seed=1, arm=True, ground_truth=True)
    kdef = make_predictor("KDEF-GA").fit(eps)
    save_generation(tmp / "models", 0, {"KDEF-GA": kdef})
    kdef.engine = "numpy"  # type: ignore[attr-defined]  # the reference engine, same fitted model
    save_generation(tmp / "models", 1, {"KDEF-GA": kdef})
    cfg = {
        "nodes": [
            {
                "name": "arm_driver",
                "module": "pushpredict_ros.arm_driver",
                "parameters": {"backend": "fake", "speed": 1.0, "episode_wait": 0.0},
            },
            {
                "name": "predictor",
                "module": "pushpredict_ros.predictor",
                "parameters": {"model_dir": str(tmp / "models"), "model": "/nonexistent"},
            },
        ]
    }
    (tmp / "suite.yaml").write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    log = open(tmp / "launch.log", "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pushpredict_ros.launcher",
            str(tmp / "suite.yaml"),
            "--domain-id",
            str(domain),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    context = Context()
    rclpy.init(context=context)
    client = SuiteClient(context=context, name="bench_ros")
    try:
        client.wait_for(services=("predict", "push", "stop"), timeout=60)
        _, shape = client.object_shape()
        pos, quat = client.object_pose()
        push = default_push(pos, shape)
        for _ in range(5):  # warm up discovery and caches
            client.predict(push=push, initial_pose=(pos, quat))
            client._call(client.stop_client, Trigger.Request(), 10, "stop")
        trig = []
        for _ in range(100):
            t = time.perf_counter()
            client._call(client.stop_client, Trigger.Request(), 10, "stop")
            trig.append(time.perf_counter() - t)
        rows = []
        for label, model, n in (
            ("attached baseline", "attached", 100),
            ("KDEF-GA (8 pushes), numpy reference engine", "model_0001", n_single),
            ("KDEF-GA (8 pushes), fast engine (the default)", "model_0000", n_single),
        ):
            if model.startswith("model_"):
                assert client.load_model(model).success
            rtt, comp = [], []
            for _ in range(n):
                t = time.perf_counter()
                r = client.predict(
                    push=push,
                    initial_pose=(pos, quat),
                    model_name="" if model.startswith("model_") else model,
                )
                rtt.append(time.perf_counter() - t)
                comp.append(r.compute_time)
                assert r.success and len(r.predicted_path.poses) == 151, r.message
            rows.append((label, n, rtt, comp))
        # PredictPushes with the default (fast) KDEF-GA model (loaded last above)
        from pushpredict.commands.ros import fan_of_pushes

        fan = fan_of_pushes(push, pos, 64)
        many = []
        for k, n in ((0, n_many), (8, 1)):
            rtt, comp = [], []
            for _ in range(n):
                t = time.perf_counter()
                r = client.predict_many(pushes=fan, initial_pose=(pos, quat), samples=k, timeout=600)
                rtt.append(time.perf_counter() - t)
                comp.append(r.compute_time)
                assert r.success and len(r.predicted_paths) == 64, r.message
            many.append((k, n, rtt, comp))
        stamps: list[float] = []
        client.node.create_subscription(
            JointState, C.JOINT_STATES, lambda m: stamps.append(time.monotonic()), C.STATE_QOS
        )
        time.sleep(0.5)
        stamps.clear()
        time.sleep(3.0)
        idle_hz = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        import threading

        th = threading.Thread(target=lambda: client.push(push.start, push.end, push.duration))
        th.start()
        time.sleep(2.0)
        stamps.clear()
        time.sleep(3.0)
        moving_hz = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        client.stop()
        th.join(timeout=20)
    finally:
        client.close()
        context.try_shutdown()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        log.close()
    t_med = statistics.median(trig)
    print(
        f"baseline  std_srvs/Trigger round trip (arm_driver /pushpredict/stop): median {1e3 * t_med:.2f} ms, "
        f"p95 {1e3 * pct(trig, 95):.2f} ms (n=100)"
    )
    for label, n, rtt, comp in rows:
        overhead = [a - b for a, b in zip(rtt, comp, strict=True)]
        print(
            f"PredictPush 150 steps, {label}: round trip median {1e3 * statistics.median(rtt):.1f} ms, "
            f"p95 {1e3 * pct(rtt, 95):.1f} ms; predictor compute median {1e3 * statistics.median(comp):.1f} ms; "
            f"transport+conversion median {1e3 * statistics.median(overhead):.1f} ms "
            f"= {statistics.median(overhead) / t_med:.1f}x the Trigger round trip (n={n})"
        )
    single = statistics.median(rows[2][2])
    for k, n, rtt, comp in many:
        print(
            f"PredictPushes 64 candidates x 150 steps, {k} sampled rollouts each, KDEF-GA fast: round trip "
            f"median {statistics.median(rtt):.2f} s, compute median {statistics.median(comp):.2f} s (n={n}); "
            f"64 PredictPush calls one after the other would take {64 * single:.1f} s "
            f"(ratio {64 * single / statistics.median(rtt):.1f}x)"
        )
    print(
        f"ratio numpy/fast engine, PredictPush KDEF-GA round trip: "
        f"{statistics.median(rows[1][2]) / single:.2f}x"
    )
    print("targets (issue 16): PredictPush KDEF-GA <= 150 ms; PredictPushes 64 candidates <= 3 s, with 8 samples "
          "each <= 10 s")
    print(
        f"JointState rate: idle {idle_hz:.1f} Hz, during a push {moving_hz:.1f} Hz "
        f"(configured 30 Hz: ratio {idle_hz / 30:.2f} / {moving_hz / 30:.2f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
