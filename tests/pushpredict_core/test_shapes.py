"""Shapes: closest points against brute force, sampling, descriptions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import (
    Box,
    BoxPart,
    Cylinder,
    CylinderPart,
    DoubleCylinder,
    Mesh,
    Polyflap,
    Shape,
    closest_point_on_triangles,
    default_shape,
    load_obj,
    shape_from_dict,
    shape_from_json,
)

MIT_OBJ = Path(__file__).resolve().parents[1] / "data" / "mit-push" / "obj"


def part_surface(part: BoxPart | CylinderPart, spacing: float) -> np.ndarray:
    """Dense points on a part's surface (independent of the code under test)."""
    if isinstance(part, BoxPart):
        h = np.asarray(part.half)
        pts = []
        for ax in range(3):
            others = [a for a in range(3) if a != ax]
            g = [np.arange(-h[a], h[a] + 1e-12, spacing) for a in others]
            u, v = np.meshgrid(*g, indexing="ij")
            for sgn in (-1, 1):
                p = np.zeros((u.size, 3))
                p[:, ax] = sgn * h[ax]
                p[:, others[0]], p[:, others[1]] = u.ravel(), v.ravel()
                pts.append(p)
        local = np.vstack(pts)
    else:
        r, hl = part.radius, part.half_length
        n_th = int(2 * math.pi * r / spacing) + 1
        th = np.linspace(0, 2 * math.pi, n_th, endpoint=False)
        xs = np.arange(-hl, hl + 1e-12, spacing)
        x, t = np.meshgrid(xs, th, indexing="ij")
        side = np.column_stack([x.ravel(), r * np.cos(t.ravel()), r * np.sin(t.ravel())])
        g = np.arange(-r, r + 1e-12, spacing)
        y, z = np.meshgrid(g, g, indexing="ij")
        disc = np.column_stack([y.ravel(), z.ravel()])
        disc = disc[np.hypot(disc[:, 0], disc[:, 1]) <= r]
        caps = [np.column_stack([np.full(len(disc), s * hl), disc]) for s in (-1, 1)]
        local = np.vstack([side, *caps])
    return np.atleast_2d(part.rot.apply(local)) + np.asarray(part.centre)


def brute_surface(shape: Shape, spacing: float = 0.001) -> np.ndarray:
    parts = shape.parts()
    clouds = []
    for i, part in enumerate(parts):
        pts = part_surface(part, spacing)
        for j, other in enumerate(parts):
            if i != j:
                pts = pts[other.closest(pts)[2] > 1e-9]  # drop points buried in another part
        clouds.append(pts)
    return np.vstack(clouds)


PRIMITIVES = [Box(), Box(size=(0.05, 0.2, 0.03)), Cylinder(), Polyflap(), Polyflap(fold_angle=2.0), DoubleCylinder()]


@pytest.mark.parametrize("shape", PRIMITIVES, ids=lambda s: s.kind)
def test_closest_points_match_brute_force(shape: Shape) -> None:
    rng = np.random.default_rng(0)
    lo, hi = shape.bounds()
    q = rng.uniform(lo - 0.05, hi + 0.05, size=(300, 3))
    surf, normal, dist = shape.closest_points(q)
    q, surf, normal, dist = q[dist > 0.002], surf[dist > 0.002], normal[dist > 0.002], dist[dist > 0.002]
    cloud = brute_surface(shape)
    d_ref, _ = cKDTree(cloud).query(q)
    # the reference cloud has 1 mm spacing: its distances overestimate by < 0.71 mm
    assert np.all(dist <= d_ref + 1e-9)
    assert np.all(d_ref - dist < 7.1e-4)
    np.testing.assert_allclose(np.linalg.norm(q - surf, axis=1), dist, atol=1e-12)
    np.testing.assert_allclose(normal, (q - surf) / dist[:, None], atol=1e-9)


def test_box_analytic_cases() -> None:
    box = Box(size=(0.1, 0.2, 0.3))
    s, n, d = box.closest_points([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.06, 0.11, 0.16], [0.04, 0.0, 0.0]])
    np.testing.assert_allclose(s[0], [0.05, 0, 0])
    np.testing.assert_allclose(n[0], [1, 0, 0])
    assert d[0] == pytest.approx(0.25)
    assert d[1] == pytest.approx(-0.05)  # inside: nearest face is x
    np.testing.assert_allclose(s[2], [0.05, 0.1, 0.15])
    assert d[2] == pytest.approx(math.sqrt(3) * 0.01)
    np.testing.assert_allclose(s[3], [0.05, 0, 0])
    assert d[3] == pytest.approx(-0.01)


def test_cylinder_analytic_cases() -> None:
    cyl = Cylinder(radius=0.04, length=0.2)
    s, n, d = cyl.closest_points([[0.0, 0.0, 0.1], [0.15, 0.0, 0.0], [0.0, 0.03, 0.0]])
    np.testing.assert_allclose(s[0], [0, 0, 0.04])
    assert d[0] == pytest.approx(0.06)
    np.testing.assert_allclose(s[1], [0.1, 0, 0])
    np.testing.assert_allclose(n[1], [1, 0, 0])
    assert d[2] == pytest.approx(-0.01)
    np.testing.assert_allclose(s[2], [0, 0.04, 0])


def test_polyflap_geometry() -> None:
    pf = Polyflap(side=0.1, thickness=0.005, fold_angle=math.pi / 2)
    assert pf.volume == pytest.approx(2 * 0.1 * 0.1 * 0.005)
    lo, hi = pf.bounds()
    np.testing.assert_allclose(lo, [-0.005, -0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(hi, [0.1, 0.05, 0.1], atol=1e-12)
    # the upright plate is reached from the inside (x > 0) at its face x = 0
    s, _n, d = pf.closest_points([[0.02, 0.0, 0.08]])
    np.testing.assert_allclose(s[0], [0.0, 0.0, 0.08], atol=1e-12)
    assert d[0] == pytest.approx(0.02)


@pytest.mark.parametrize("shape", PRIMITIVES, ids=lambda s: s.kind)
def test_sample_points_inside_and_uniform(shape: Shape) -> None:
    pts = shape.sample_points(4000, rng=1)
    assert pts.shape == (4000, 3)
    assert np.all(shape.closest_points(pts)[2] <= 1e-12)
    np.testing.assert_array_equal(pts, shape.sample_points(4000, rng=1))  # seeded


def test_box_samples_are_uniform() -> None:
    pts = Box(size=(0.1, 0.2, 0.3)).sample_points(20000, rng=2)
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=3e-3)
    np.testing.assert_allclose(pts.var(axis=0), np.array([0.1, 0.2, 0.3]) ** 2 / 12, rtol=0.05)


def test_triangle_closest_point_brute_force() -> None:
    rng = np.random.default_rng(4)
    tri = rng.normal(size=(20, 3, 3))
    pts = rng.normal(size=(50, 3)) * 2
    cp = closest_point_on_triangles(pts, tri)
    u, v = np.meshgrid(np.linspace(0, 1, 300), np.linspace(0, 1, 300))
    keep = (u + v) <= 1
    bary = np.column_stack([1 - u[keep] - v[keep], u[keep], v[keep]])
    for f in range(tri.shape[0]):
        dense = bary @ tri[f]
        d_ref, _ = cKDTree(dense).query(pts)
        d = np.linalg.norm(cp[:, f] - pts, axis=1)
        assert np.all(d <= d_ref + 1e-12)
        edge = np.max(np.linalg.norm(tri[f] - np.roll(tri[f], 1, axis=0), axis=1))
        assert np.all(d_ref - d <= edge / 299 + 1e-9)


def test_mesh_from_obj() -> None:
    mesh = load_obj(MIT_OBJ / "rect1.obj")
    # rect1 is a 9 x 9 cm square prism, 12.7 mm thick
    assert mesh.volume == pytest.approx(0.09 * 0.09 * 0.0127, rel=0.02)
    s, n, d = mesh.closest_points([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(s[0], [0.045, 0, 0], atol=1e-6)
    np.testing.assert_allclose(n[0], [1, 0, 0], atol=1e-6)
    assert d[1] < 0
    pts = mesh.sample_points(500, rng=0)
    assert np.all(np.abs(pts[:, :2]) <= 0.045 + 1e-9)


@pytest.mark.parametrize("name", ["ellip1", "ellip3", "hex", "rect1"])
def test_mesh_closest_points_equal_testing_every_triangle(name: str) -> None:
    """Skipping triangles that cannot be nearest changes nothing: surface points, normals and
    signed distances equal those of the nearest of all triangles (first on ties), bit for bit."""
    mesh = load_obj(MIT_OBJ / f"{name}.obj")
    rng = np.random.default_rng(9)
    v = np.asarray(mesh.vertices)
    # inside, on and near the surface, at a vertex, and far away; more points than one block holds
    pts = np.vstack([rng.uniform(1.3 * v.min(0), 1.3 * v.max(0), (600, 3)), mesh.sample_points(100, rng=1),
                     v[:20], rng.normal(size=(20, 3))])
    surf, normal, dist = mesh.closest_points(pts)
    tri = np.asarray(v)[np.asarray(mesh.faces)]
    cp = closest_point_on_triangles(pts, tri)
    d2 = np.sum((cp - pts[:, None, :]) ** 2, axis=2)
    j = np.argmin(d2, axis=1)
    ref = cp[np.arange(len(pts)), j]
    np.testing.assert_array_equal(surf, ref)
    np.testing.assert_array_equal(np.abs(dist), np.sqrt(d2[np.arange(len(pts)), j]))
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inside = np.einsum("pi,pi->p", pts - ref, fn[j]) < 0
    np.testing.assert_array_equal(dist < 0, inside & (np.abs(dist) > 0))
    assert np.all(dist[600:700] < 0)  # points sampled inside the solid
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0)


def test_descriptions_round_trip() -> None:
    for s in [
        *PRIMITIVES,
        Mesh(
            name="tet",
            vertices=((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)),
            faces=((0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)),
        ),
    ]:
        again = shape_from_json(s.to_json())
        assert again.to_dict() == s.to_dict()


@pytest.mark.parametrize(
    ("d", "match"),
    [
        ({"kind": "sphere"}, "unknown object shape kind 'sphere'"),
        ({"size": [1, 1, 1]}, "'kind'"),
        ({"kind": "box", "size": [0.1, -1, 0.1]}, "box.size"),
        ({"kind": "polyflap", "fold_angle": 3.1}, "fold_angle"),
        ({"kind": "cylinder", "colour": 3}, "bad parameters"),
    ],
)
def test_bad_shapes(d: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        shape_from_dict(d)


def test_unknown_object_and_bad_obj(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="unknown object 'teapot'"):
        default_shape("teapot")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 x 0\n")
    with pytest.raises(ValidationError, match="malformed line 2"):
        load_obj(bad)
    with pytest.raises(ValidationError, match="cannot read"):
        load_obj(tmp_path / "missing.obj")


def test_mesh_samples_fill_the_solid_uniformly() -> None:
    """The tetrahedral sampler on a box-shaped mesh matches the box's uniform distribution."""
    h = np.array([0.05, 0.03, 0.01])
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float) * h
    faces = []
    for ax in range(3):
        for sgn in (-1, 1):
            idx = [i for i in range(8) if np.sign(corners[i, ax]) == sgn]
            quad = sorted(idx, key=lambda i: np.arctan2(*np.delete(corners[i], ax)[::-1]))
            f1, f2 = (quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])
            for f in (f1, f2):
                n = np.cross(corners[f[1]] - corners[f[0]], corners[f[2]] - corners[f[0]])
                faces.append(f if n[ax] * sgn > 0 else f[::-1])
    mesh = Mesh(name="cube", vertices=tuple(map(tuple, corners)), faces=tuple(faces))
    assert mesh.volume == pytest.approx(8 * np.prod(h))
    pts = mesh.sample_points(20000, rng=3)
    assert np.all(np.abs(pts) <= h + 1e-12)
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(pts.var(axis=0), (2 * h) ** 2 / 12, rtol=0.05)
