"""Model files: round trips for every predictor, atomic writes, clear errors."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from sliding_block import sliding_episodes

from pushpredict_core.errors import ModelFileError
from pushpredict_core.modelfile import FORMAT_VERSION, META_KEY, episodes_digest, load_model, read_model, save_model
from pushpredict_core.predictors import make_predictor

ALL = ("KDEF-G", "KDEF-GA", "KDEF-GAE", "KDE-GA", "KDE-GAE", "LWPR-G", "static", "attached")


@pytest.fixture(scope="module")
def eps():
    return sliding_episodes(12, 31, 15)


@pytest.mark.parametrize("name", ALL)
def test_reload_predicts_identically(tmp_path, eps, name) -> None:
    kw = {"param": "vmf", "generations": 4} if name.startswith("KDE") else {}
    m = make_predictor(name, **kw).fit(eps)
    path = save_model(tmp_path / "m.npz", m, extra={"training": episodes_digest(eps), "seed": 3})
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]
    m2, meta = load_model(path)
    assert meta["predictor"] == name and meta["seed"] == 3 and meta["format_version"] == FORMAT_VERSION
    assert meta["training"]["episodes"] == 12 and meta["training"]["digest"].startswith("sha256:")
    fp = np.stack([e.finger_pos for e in eps[:3]])
    fq = np.stack([e.finger_quat for e in eps[:3]])
    op = np.stack([e.object_pos[0] for e in eps[:3]])
    oq = np.stack([e.object_quat[0] for e in eps[:3]])
    for a, b in zip(m.rollout(fp, fq, op, oq, rng=7), m2.rollout(fp, fq, op, oq, rng=7), strict=True):
        np.testing.assert_array_equal(a, b)
    assert m2.get_settings() == m.get_settings()


def _rewrite(path, tmp_path, fn) -> str:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays[META_KEY].tobytes())
    fn(meta, arrays)
    arrays[META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    out = str(tmp_path / "edited.npz")
    np.savez(out, **arrays)
    return out


def test_errors(tmp_path, eps) -> None:
    m = make_predictor("KDEF-GA", generations=2).fit(eps)
    path = save_model(tmp_path / "m.npz", m)
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.npz")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(path.read_bytes()[:500])
    with pytest.raises(ModelFileError, match="not a model file or truncated"):
        load_model(trunc)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(ModelFileError, match="not a model file or truncated"):
        load_model(text)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(ModelFileError, match="not a pushpredict model file"):
        read_model(plain)
    fut = _rewrite(path, tmp_path, lambda meta, a: meta.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(ModelFileError, match="newer than this pushpredict supports"):
        load_model(fut)
    other = _rewrite(path, tmp_path, lambda meta, a: meta.update(format="something-else"))
    with pytest.raises(ModelFileError, match="not a pushpredict model file"):
        load_model(other)
    unknown = _rewrite(path, tmp_path, lambda meta, a: meta.update(predictor="NOPE"))
    with pytest.raises(ModelFileError, match="unknown predictor 'NOPE'"):
        load_model(unknown)
    missing = _rewrite(path, tmp_path, lambda meta, a: a.pop("factor0.X"))
    with pytest.raises(ModelFileError, match="cannot restore"):
        load_model(missing)
    with pytest.raises(ModelFileError, match="does not exist"):
        save_model(tmp_path / "no" / "dir" / "m.npz", m)
