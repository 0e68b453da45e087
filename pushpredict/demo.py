"""End-to-end demo of the ROS 2 node suite on the simulated rig (``make demo``).

``python -m pushpredict.demo --out out/demo [--pushes 24] [--retrain-every 5]``

Starts the suite (arm driver with the fake backend, recorder, trainer, predictor) as separate
processes through :mod:`pushpredict_ros.launcher`; then, for each of a series of random pushes
of the paper's protocol on the box: places the box anew, asks the predictor for the 150-step
trajectory, executes the push through the ExecutePush action, takes the recorded episode and
scores the prediction (E_av^norm, eq. 30). The trainer retrains every ``--retrain-every``
episodes and the predictor loads each new model, so the error curve shows the model learning.
Writes ``report.md``, ``results.json``, ``errors.png``, ``filmstrip.png``, the dataset, the
models and ``launch.log`` to the output folder.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.push import RECORD_HZ, StraightPush

ROOT = Path(__file__).resolve().parent.parent


def suite_config(
    out: Path, *, retrain_every: int, predictor: str, seed: int, speed: float
) -> dict[str, Any]:
    """Launch config of the demo's suite (paths inside ``out``)."""
    ds, models = str(out / "dataset"), str(out / "models")
    return {
        "max_restarts": 3,
        "nodes": [
            {
                "name": "arm_driver",
                "module": "pushpredict_ros.arm_driver",
                "parameters": {
                    "backend": "fake",
                    "object_id": "box",
                    "mode": "arm",
                    "speed": speed,
                    "seed": seed,
                },
            },
            {
                "name": "recorder",
                "module": "pushpredict_ros.recorder",
                "parameters": {"dataset_dir": ds, "kind": "forward", "source": "demo"},
            },
            {
                "name": "trainer",
                "module": "pushpredict_ros.trainer",
                "parameters": {
                    "dataset_dir": ds,
                    "model_dir": models,
                    "retrain_every": retrain_every,
                    "min_episodes": retrain_every,
                    "predictors": [predictor],
                    "load_existing": False,
                },
            },
            {
                "name": "predictor",
                "module": "pushpredict_ros.predictor",
                "parameters": {"model_dir": models, "object_id": "box", "model": ""},
            },
            {
                "name": "planner",
                "module": "pushpredict_ros.planner",
                # forward pushes as in training: 40 deg around the direction from the arm base (table +x)
                "parameters": {"model_dir": models, "prefer": predictor, "candidates": 32, "iterations": 2,
                               "cone_deg": 40.0, "axis_deg": 0.0, "axis_frame": "table"},
            },
        ],
    }


def _episode_for(client: Any, index: int, timeout: float = 10.0) -> Any:
    from pushpredict_ros.conversions import episode_from_msg

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for msg in list(client.episodes):
            if json.loads(msg.params_json or "{}").get("episode_index") == index:
                return episode_from_msg(msg)
        time.sleep(0.02)
    raise PushPredictError(f"episode {index} was not published within {timeout:g} s")


def _wait_model(client: Any, n_updates: int, timeout: float = 300.0) -> str:
    """Wait until the trainer published ``n_updates`` models and the predictor runs the last
    (a training run selects bandwidths within a 120 s budget: on a busy machine one takes a minute or more)."""
    deadline = time.monotonic() + timeout
    while len(client.model_updates) < n_updates:
        if time.monotonic() > deadline:
            raise PushPredictError(
                f"trainer did not publish model {n_updates} within {timeout:g} s"
            )
        time.sleep(0.05)
    want = Path(client.model_updates[-1]["path"]).name
    while time.monotonic() < deadline:
        if client.list_models().active == want:
            return want
        time.sleep(0.1)
    raise PushPredictError(f"predictor did not activate {want} within {timeout:g} s")


def run_pushes(
    client: Any, *, n: int, retrain_every: int, seed: int, log: Any = print
) -> list[dict[str, Any]]:
    """The push loop: reset, predict, push, score. Returns one record per push."""
    from pushpredict_ros.clients import prediction_json
    from rig_sim.protocol import sample_push
    from rig_sim.world import load_world

    world = load_world()
    prot = world.protocol
    rng = np.random.default_rng(seed)
    _, shape = client.object_shape(timeout=30.0)
    points = shape.sample_points(200, rng=np.random.default_rng(seed))
    duration = prot.duration - 2.0 * prot.still
    records: list[dict[str, Any]] = []
    updates = 0
    for i in range(n):
        pos, quat = client.reset_object()
        push = sample_push(
            shape,
            pos,
            quat,
            "forward",
            prot,
            world.finger.radius,
            np.asarray(world.arm.base_xy, dtype=float),
            rng,
        )
        planned = StraightPush(push.start, push.end, duration, prot.still)
        t = time.perf_counter()
        resp = client.predict(push=planned, initial_pose=(pos, quat), horizon=150)
        rtt = time.perf_counter() - t
        if not resp.success:
            raise PushPredictError(f"push {i}: prediction refused: {resp.message}")
        pred = prediction_json(resp)
        res = client.push(planned.start, planned.end, planned.duration)
        if not res.success or res.episode_index < 0:
            raise PushPredictError(f"push {i}: not executed or not recorded: {res.message}")
        ep = _episode_for(client, res.episode_index)
        pp = np.array([p["position"] for p in pred["poses"]])
        pq = np.array([p["orientation"] for p in pred["poses"]])
        m = min(pp.shape[0], ep.stamps.shape[0])
        e, r = step_errors(ep.object_pos[:m], ep.object_quat[:m], pp[:m], pq[:m], points)
        errs = push_errors(e, r)
        rec = {
            "push": i,
            "model": resp.message.split(":")[0],
            "episode_index": int(res.episode_index),
            "E_av_norm": errs.e_av_norm,
            "E_av": errs.e_av,
            "E_f": errs.e_f,
            "compute_ms": 1e3 * resp.compute_time,
            "round_trip_ms": 1e3 * rtt,
            "moved_m": float(r[m - 1]),
            "pred_pos": pp[:m].tolist(),
            "pred_quat": pq[:m].tolist(),
            "true_pos": ep.object_pos[:m].tolist(),
            "true_quat": ep.object_quat[:m].tolist(),
            "finger_pos": ep.finger_pos[:m].tolist(),
            "_episode": ep,
            "_push": planned,
        }
        records.append(rec)
        log(
            f"push {i + 1:2d}/{n}: E_av_norm {errs.e_av_norm:6.3f}  E_av {1e3 * errs.e_av:6.1f} mm  "
            f"moved {1e3 * rec['moved_m']:5.1f} mm  predict {rec['compute_ms']:6.0f} ms  [{rec['model']}]"
        )
        if (i + 1) % retrain_every == 0 and i + 1 < n:
            updates += 1
            name = _wait_model(client, updates)
            log(f"          trainer retrained on {i + 1} episodes -> predictor now uses {name}")
    return records


# ---------------------------------------------------------------- report
def push_to_goal_episode(client: Any, *, log: Any = print, budget: int = 3) -> dict[str, Any]:
    """One PushToGoal goal on the fake rig: the box 8 cm further from the arm base than it is now."""
    pos, _quat = client.object_pose()
    gx, gy = float(pos[0]) + 0.08, float(pos[1])
    log(f"demo: push to goal ({gx:.3f}, {gy:.3f}) within 2 cm, at most {budget} pushes (planner node)")
    t0 = time.monotonic()
    res, feedback = client.push_to_goal(gx, gy, tol_pos=0.02, budget=budget, timeout=900.0)
    out = {"goal": [gx, gy], "success": bool(res.success), "message": res.message, "pushes": int(res.pushes),
           "final_error_pos": float(res.final_error_pos), "wall_s": time.monotonic() - t0,
           "feedback": [{"push": int(f.push_index), "error_pos": float(f.error_pos),
                         "planning_seconds": float(f.planning_seconds)} for f in feedback]}
    log(f"demo: push to goal {res.message} after {res.pushes} pushes, final error {100 * res.final_error_pos:.1f} cm")
    return out


def _filmstrip_push(records: list[dict[str, Any]]) -> int:
    """The last push that moved the object by more than 5 cm (else the last push)."""
    moved = [k for k, r in enumerate(records) if r["moved_m"] > 0.05]
    return moved[-1] if moved else len(records) - 1


def _plots(
    out: Path,
    records: list[dict[str, Any]],
    shape: Any,
    baseline: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pushpredict_core.metrics import transform_points

    x = np.arange(1, len(records) + 1)
    y = np.array([r["E_av_norm"] for r in records], dtype=float)
    models = [r["model"] for r in records]
    y_mm = np.array([1e3 * r["E_av"] for r in records], dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, vals, label in ((axes[0], y, "E_av^norm (log scale)"), (axes[1], y_mm, "E_av (mm)")):
        for name in dict.fromkeys(models):
            sel = np.array([m == name for m in models])
            ax.plot(x[sel], vals[sel], "o", label=name)
        ax.plot(x, vals, "-", color="0.7", zorder=0)
        ax.set_xlabel("push")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle(
        "Error of the prediction made before each push, as the trainer learns", fontsize=10
    )
    fig.tight_layout()
    errors_png = out / "errors.png"
    fig.savefig(errors_png, dpi=110)
    plt.close(fig)

    rec = records[_filmstrip_push(records)]
    film_png = out / "filmstrip.png"
    try:
        from pushpredict import plots
    except ImportError:
        plots = None  # type: ignore[assignment]
    if plots is not None:
        ep = rec["_episode"]
        m = len(rec["pred_pos"])
        preds = {
            f"predicted ({rec['model']})": (np.array(rec["pred_pos"]), np.array(rec["pred_quat"]))
        }
        if baseline is not None:
            preds["attached baseline"] = (baseline[0][:m], baseline[1][:m])
        plots.filmstrip(
            ep,
            preds,
            film_png,
            title=f"push {rec['push'] + 1}: predicted before the push vs recorded",
        )
        return errors_png.name, film_png.name
    # fallback when pushpredict.plots is not available: a top view drawn here
    tp, tq = np.array(rec["true_pos"]), np.array(rec["true_quat"])
    pp, pq = np.array(rec["pred_pos"]), np.array(rec["pred_quat"])
    fpos = np.array(rec["finger_pos"])
    frames = np.linspace(0, tp.shape[0] - 1, 6).round().astype(int)
    edges = shape.edges().reshape(-1, 3)
    fig, axes = plt.subplots(
        1, len(frames), figsize=(2.4 * len(frames), 2.6), sharex=True, sharey=True
    )
    lo = np.minimum(tp.min(0), fpos.min(0))[:2] - 0.08
    hi = np.maximum(tp.max(0), fpos.max(0))[:2] + 0.08
    for ax, k in zip(axes, frames, strict=True):
        for pos, quat, color, label in ((tp, tq, "k", "actual"), (pp, pq, "tab:blue", "predicted")):
            seg = transform_points(pos[k], quat[k], edges).reshape(-1, 2, 3)
            for s in seg:
                ax.plot(s[:, 0], s[:, 1], color=color, lw=0.8, label=label)
        ax.plot(fpos[: k + 1, 0], fpos[: k + 1, 1], color="tab:red", lw=1)
        ax.plot(fpos[k, 0], fpos[k, 1], "o", color="tab:red", ms=4)
        ax.set_title(f"t = {k / RECORD_HZ:.1f} s", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.tick_params(labelsize=6)
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=False))
    fig.legend(uniq.values(), uniq.keys(), loc="lower center", ncol=2, fontsize=7)
    fig.suptitle(
        f"push {rec['push'] + 1}: predicted (blue) vs actual (black), top view; finger red",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(film_png, dpi=110)
    plt.close(fig)
    return errors_png.name, film_png.name


def write_report(
    out: Path,
    records: list[dict[str, Any]],
    shape: Any,
    wall_s: float,
    args: argparse.Namespace,
    baseline: tuple[np.ndarray, np.ndarray] | None = None,
    goal: dict[str, Any] | None = None,
) -> Path:
    errors_png, film_png = _plots(out, records, shape, baseline)
    by_model: dict[str, list[float]] = {}
    k_film = _filmstrip_push(records)
    for r in records:
        by_model.setdefault(r["model"], []).append(r["E_av_norm"])
    lines = [
        "# pushpredict demo: the ROS 2 node suite on the simulated rig",
        "",
        f"{len(records)} forward pushes of the paper's protocol on the box, executed through the "
        f"ExecutePush action on the fake (PyBullet) arm; the trainer ({args.predictor}) retrained every "
        f"{args.retrain_every} episodes. Before each push the predictor was asked for the 150-step "
        "trajectory; E_av^norm compares it with the recorded episode (eq. 30; 1 = as bad as predicting "
        "no motion for a push that moves the object).",
        "",
        f"Wall time: {wall_s:.0f} s. Command: `python -m pushpredict.demo --out {args.out}`.",
        "",
        "## Error per model",
        "",
        "| model | pushes | mean E_av^norm | median E_av^norm | mean E_av (mm) |",
        "|---|---|---|---|---|",
    ]
    for name, vals in by_model.items():
        mm = np.mean([1e3 * r["E_av"] for r in records if r["model"] == name])
        lines.append(
            f"| {name} | {len(vals)} | {np.nanmean(vals):.3f} | {np.nanmedian(vals):.3f} | {mm:.1f} |"
        )
    lines += [
        "",
        f"![prediction error per push]({errors_png})",
        "",
        f"![filmstrip of one push]({film_png})",
        "",
        f"Filmstrip: push {k_film + 1} (the last push that moved the box more than 5 cm), the "
        "prediction made before it, and the `attached` baseline.",
        "",
        "## Pushes",
        "",
        "| push | model | E_av^norm | E_av (mm) | object moved (mm) | predict compute (ms) | round trip (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        lines.append(
            f"| {r['push'] + 1} | {r['model']} | {r['E_av_norm']:.3f} | {1e3 * r['E_av']:.1f} | "
            f"{1e3 * r['moved_m']:.1f} | {r['compute_ms']:.0f} | {r['round_trip_ms']:.0f} |"
        )
    if goal is not None:
        lines += [
            "",
            "## Push to goal (planner node, PushToGoal action)",
            "",
            f"Goal ({goal['goal'][0]:.3f}, {goal['goal'][1]:.3f}) m, within 2 cm: **{goal['message']}** after "
            f"{goal['pushes']} pushes, final error {100 * goal['final_error_pos']:.1f} cm, {goal['wall_s']:.0f} s.",
            "",
            "| push | error to goal after it (cm) | planning (s) |",
            "|---|---|---|",
        ]
        lines += [f"| {f['push'] + 1} | {100 * f['error_pos']:.1f} | {f['planning_seconds']:.1f} |"
                  for f in goal["feedback"]]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    slim = [
        {k: v for k, v in r.items() if not k.endswith(("_pos", "_quat")) and not k.startswith("_")}
        for r in records
    ]
    (out / "results.json").write_text(
        json.dumps({"wall_s": wall_s, "pushes": slim, "push_to_goal": goal}, indent=1), encoding="utf-8"
    )
    return path


# ---------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pushpredict.demo", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--pushes", type=int, default=24, help="number of pushes (default 24)")
    parser.add_argument(
        "--retrain-every", type=int, default=5, help="episodes between retrainings (5)"
    )
    parser.add_argument(
        "--predictor", default="KDEF-GA", help="predictor the trainer fits (KDEF-GA)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--speed", type=float, default=0.0, help="simulation speed (0: as fast as possible)"
    )
    parser.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: per run)"
    )
    args = parser.parse_args(argv)
    if args.pushes < 1 or args.retrain_every < 1:
        parser.error("--pushes and --retrain-every must be >= 1")
    import shutil

    import rclpy
    from rclpy.context import Context

    from pushpredict_ros.clients import SuiteClient, prediction_json
    from pushpredict_ros.ros_env import ensure_local_discovery

    out = Path(args.out)
    for sub in ("dataset", "models"):
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    domain = ensure_local_discovery(args.domain_id)
    cfg_path = out / "suite.yaml"
    cfg_path.write_text(
        yaml.safe_dump(
            suite_config(
                out.resolve(),
                retrain_every=args.retrain_every,
                predictor=args.predictor,
                seed=args.seed,
                speed=args.speed,
            )
        )
    )
    print(
        f"demo: starting the node suite (ROS_DOMAIN_ID={domain}, log {out / 'launch.log'})",
        flush=True,
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    log = open(out / "launch.log", "w", encoding="utf-8")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pushpredict_ros.launcher",
            str(cfg_path),
            "--domain-id",
            str(domain),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    context = Context()
    rclpy.init(context=context)
    client = None
    try:
        client = SuiteClient(context=context, name="pushpredict_demo")
        client.wait_for(services=("predict", "push", "reset", "list"), timeout=60.0)
        print(
            f"demo: suite up after {time.monotonic() - t0:.1f} s; {args.pushes} pushes", flush=True
        )
        records = run_pushes(
            client,
            n=args.pushes,
            retrain_every=args.retrain_every,
            seed=args.seed,
            log=lambda s: print(s, flush=True),
        )
        _, shape = client.object_shape()
        film = records[_filmstrip_push(records)]
        ep0 = film["_episode"]
        base = client.predict(
            push=film["_push"],
            initial_pose=(ep0.object_pos[0], ep0.object_quat[0]),
            model_name="attached",
            horizon=150,
        )
        bp = prediction_json(base)["poses"]
        baseline = (np.array([p["position"] for p in bp]), np.array([p["orientation"] for p in bp]))
        goal = push_to_goal_episode(client, log=lambda s: print(s, flush=True))
        wall = time.monotonic() - t0
        report = write_report(out, records, shape, wall, args, baseline, goal)
        print(f"demo: done in {wall:.0f} s; report {report}", flush=True)
    except (PushPredictError, ValidationError) as exc:
        print(f"demo: error: {exc} (see {out / 'launch.log'})", file=sys.stderr)
        return 2
    finally:
        if client is not None:
            client.close()
        context.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
