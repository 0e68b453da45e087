"""The bad-input catalogue of issue 18: each case gives one clear line on stderr and exit code 2,
and nothing is lost (no input or user file replaced, no temporary output left behind)."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pushpredict_core"))
from sliding_block import sliding_episodes

from pushpredict.cli import main
from pushpredict_core.episode import Episode
from pushpredict_core.modelfile import MAX_MODEL_BYTES, META_KEY, save_model
from pushpredict_core.predictors import make_predictor
from pushpredict_data.bags import BagWriter, write_episodes

BILLION_LAUGHS = "\n".join(
    ["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    + [f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi", strict=True)]
)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Small inputs: a good bag, bags with poses of 1e308 and a box of size 1e308, models."""
    d = tmp_path_factory.mktemp("catalogue")
    eps = sliding_episodes(6, 5, 10)
    write_episodes(d / "box.mcap", eps)
    e = eps[0]
    far = e.object_pos.copy()
    far[3, 0] = 1e308
    with BagWriter(d / "far.mcap") as w:
        w.write_episode(Episode(e.stamps, e.finger_pos, e.finger_quat, far, e.object_quat, "box", e.shape))
    huge_box: Any = SimpleNamespace(to_dict=lambda: {"kind": "box", "size": [1e308, 0.1, 0.1]})
    with BagWriter(d / "hugebox.mcap") as w:
        w.write_episode(Episode(e.stamps, e.finger_pos, e.finger_quat, e.object_pos, e.object_quat, "box", huge_box))
    model = save_model(d / "kdef.npz", make_predictor("KDEF-GA", generations=2).fit(eps))

    def rewrite(name: str, fn: Callable[[dict[str, Any], dict[str, Any]], None]) -> Path:
        with np.load(model, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays[META_KEY].tobytes())
        fn(meta, arrays)
        arrays[META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        np.savez(d / name, **arrays)
        return d / name

    rewrite("version-5.npz", lambda m, a: m.update(format_version=-5))
    rewrite("bandwidth.npz", lambda m, a: a.update({"factor0.hx": np.full_like(a["factor0.hx"], 1e308)}))
    rewrite("H.npz", lambda m, a: m["settings"].update(H=1e308))
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(d / "header.npz", "w") as z:
        z.writestr("X.npy", header.getvalue() + bytes(64))
    with zipfile.ZipFile(d / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as z, z.open("X.npy", "w", force_zip64=True) as fh:
        chunk = bytes(2**20)
        for _ in range(MAX_MODEL_BYTES // len(chunk) + 1):
            fh.write(chunk)
    (d / "user").mkdir()
    (d / "user" / "notes.txt").write_text("the user's own file")
    (d / "afile").write_text("not a folder")
    (d / "typo1.yaml").write_text("physics: {solver_iterationz: 50}\n")
    (d / "typo2.yaml").write_text("physics:\n  gravityy: 9.81\n")
    (d / "laughs.yaml").write_text(BILLION_LAUGHS + "\n")
    (d / "binary.yaml").write_bytes(bytes(range(256)) * 4)
    (d / "bigbox.yaml").write_text("objects:\n  box:\n    shape: {kind: box, size: [1.0e+308, 0.1, 0.1]}\n")
    (d / "slow.yaml").write_text("physics: {solver_iterations: 100000000}\n")
    return d


# (id, argv with {d} for the fixture folder, expected text of the one error line)
CATALOGUE = [
    ("simulate over a user folder", "simulate --object box --pushes 1 --out {d}/user",
     "is an existing folder that is not a bag; not replacing it"),
    ("train over its input", "train --predictor KDEF-GA --data {d}/box.mcap --out {d}/box.mcap",
     "is an input"),
    ("train over a user file", "train --predictor static --data {d}/box.mcap --out {d}/afile",
     "exists and is not a model file; not replacing it"),
    ("train --out /proc", "train --predictor static --data {d}/box.mcap --out /proc/x.npz",
     "--out: cannot write in folder /proc"),
    ("simulate --out /proc", "simulate --object box --pushes 1 --out /proc/x.mcap",
     "--out: cannot write in folder /proc"),
    ("experiment --out /proc", "experiment L1 --profile smoke --out /proc/exp",
     "--out: cannot write in folder /proc"),
    ("train --out a folder", "train --predictor static --data {d}/box.mcap --out {d}/user",
     "is an existing folder; give a model file name"),
    ("experiment --out a file", "experiment L1 --profile smoke --out {d}/afile",
     "exists and is not a folder"),
    ("experiment into a user folder", "experiment L1 --profile smoke --out {d}/user",
     "is a folder that holds no experiment run; not writing into it"),
    ("train --H 1e308", "train --predictor KDEF-GA --H 1e308 --data {d}/box.mcap --out {d}/m.npz",
     "setting H = 1e+308 is not a finite number"),
    ("train --H 500", "train --predictor KDEF-GA --H 500 --data {d}/box.mcap --out {d}/m.npz",
     "H must be in (0, 100]"),
    ("train --set nan", "train --predictor KDEF-GA --set m_max=NaN --data {d}/box.mcap --out {d}/m.npz",
     "setting m_max = nan is not a finite number"),
    ("LWPR setting not a number", "train --predictor LWPR-G --set init_D=abc --data {d}/box.mcap --out {d}/m.npz",
     "LWPR-G: init_D must be numeric, got 'abc'"),
    ("LWPR flag not a bool", "train --predictor LWPR-G --set diag_only=1 --data {d}/box.mcap --out {d}/m.npz",
     "LWPR-G: diag_only must be true or false, got 1"),
    ("LWPR setting it does not take",
     "train --predictor LWPR-G --set kernel=bisquare --data {d}/box.mcap --out {d}/m.npz",
     "LWPR-G: unknown setting(s) ['kernel']"),
    ("physics friction not a list",
     "train --predictor physics --set lateral_friction=0.5 --data {d}/box.mcap --out {d}/m.npz",
     "physics: lateral_friction must be a list of numbers, got 0.5"),
    ("physics negative seed", "train --predictor physics --set seed=-1 --data {d}/box.mcap --out {d}/m.npz",
     "physics: seed must be an integer >= 0, got -1"),
    ("physics unknown scene", "train --predictor physics --set scene=moon --data {d}/box.mcap --out {d}/m.npz",
     "physics: unknown scene 'moon'"),
    ("physics friction of the other scene",
     "train --predictor physics --set scene=rig --set surface_friction=[0.2] --data {d}/box.mcap --out {d}/m.npz",
     "physics: surface_friction is a setting of the mcube scene, not of scene 'rig'"),
    ("poses of 1e308", "train --predictor static --data {d}/far.mcap --out {d}/m.npz",
     "coordinate 1e+308 m beyond +-1000 m"),
    ("box of size 1e308", "train --predictor static --data {d}/hugebox.mcap --out {d}/m.npz",
     "box.size: must be in (0, 5.0] m"),
    ("simulate 10^12 pushes", "simulate --object box --pushes 1000000000000 --out {d}/x.mcap",
     "--pushes must be positive, at most 100000, got 1000000000000"),
    ("simulate negative seed", "simulate --object box --pushes 1 --seed -1 --out {d}/x.mcap",
     "--seed must be in 0..2**63-1"),
    ("unreachable scheduler", "experiment L1 --profile smoke --out {d}/exp --scheduler tcp://127.0.0.1:1",
     "--scheduler: cannot connect to 127.0.0.1:1"),
    ("world key typo", "simulate --object box --pushes 1 --world {d}/typo1.yaml --out {d}/x.mcap",
     "unknown key(s) ['solver_iterationz'] in physics"),
    ("world gravityy", "simulate --object box --pushes 1 --world {d}/typo2.yaml --out {d}/x.mcap",
     "unknown key(s) ['gravityy'] in physics"),
    ("billion laughs", "simulate --object box --pushes 1 --world {d}/laughs.yaml --out {d}/x.mcap",
     "aliases expand to 490329064 values, more than 100000"),
    ("binary world", "simulate --object box --pushes 1 --world {d}/binary.yaml --out {d}/x.mcap",
     "a binary file, not YAML text"),
    ("world box of 1e308", "simulate --object box --pushes 1 --world {d}/bigbox.yaml --out {d}/x.mcap",
     "objects.box.shape.size values must be within +-10"),
    ("world solver iterations", "simulate --object box --pushes 1 --world {d}/slow.yaml --out {d}/x.mcap",
     "physics.solver_iterations must be <= 10000"),
    ("binary launch config", "launch {d}/binary.yaml --dry-run", "a binary file, not YAML text"),
    ("model format_version -5", "predict --model {d}/version-5.npz --data {d}/box.mcap",
     "format_version -5 is invalid"),
    ("model bandwidth 1e308", "predict --model {d}/bandwidth.npz --data {d}/box.mcap",
     "array 'factor0.hx' holds values beyond +-1e+12"),
    ("model setting H 1e308", "predict --model {d}/H.npz --data {d}/box.mcap",
     "metadata settings.H = 1e+308 is beyond +-1e+12"),
    ("model header of 10^12 elements", "predict --model {d}/header.npz --data {d}/box.mcap",
     "claims shape (1000000000000,)"),
    ("import-mit over a user folder", "import-mit {d}/user --out {d}/user",
     "is an input"),
    ("import-mit rate nan", "import-mit {d}/user --out {d}/x.mcap --rate nan", "--rate must be in (0, 1000] Hz"),
    ("evaluate --points 10^12", "evaluate --model {d}/kdef.npz --data {d}/box.mcap --points 1000000000000",
     "--points must be in 1..100000"),
    ("predict --seed -1", "predict --model {d}/kdef.npz --data {d}/box.mcap --seed -1",
     "--seed must be in 0..2**63-1"),
    ("model zip bomb", "evaluate --model {d}/bomb.npz --data {d}/box.mcap",
     f"bytes uncompressed, above the limit of {MAX_MODEL_BYTES} bytes"),
]


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(("argv", "expected"), [c[1:] for c in CATALOGUE], ids=[c[0] for c in CATALOGUE])
def test_bad_input_gives_one_line_and_exit_2(
    files: Path, capsys: pytest.CaptureFixture[str], argv: str, expected: str
) -> None:
    before = _snapshot(files)
    t0 = time.monotonic()
    code = main(argv.format(d=files).split())
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and "error: " in lines[0] and expected in lines[0], err
    assert time.monotonic() - t0 < 10.0
    assert _snapshot(files) == before  # nothing replaced, nothing left behind


def test_sigterm_during_simulate_leaves_no_temporary_folder(tmp_path: Path) -> None:
    out = tmp_path / "big.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pushpredict.cli", "simulate", "--object", "box", "--pushes", "200",
         "--no-progress", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not any(p.name.startswith(".big.mcap.") for p in tmp_path.iterdir()):
            assert proc.poll() is None and time.monotonic() < deadline, "simulate did not start writing"
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
