"""Integral geodesic function (Eq. 1) against the all-sources reference."""

import numpy as np
import pytest
import trimesh

from core.shape import geodesic
from core.synthetic import captures as synthetic
from core.synthetic.body import Body


@pytest.fixture(scope="module")
def body_mesh():
    motion = synthetic.walk(frames=8)
    body = Body(motion.height, voxel=motion.height / 60)
    mesh = body.mesh(motion.positions[4])
    assert 1000 < len(mesh.vertices) <= 3000
    return mesh


def test_matches_reference_on_body(body_mesh):
    mu = geodesic.integral_geodesic(body_mesh)
    ref = geodesic.integral_geodesic_reference(body_mesh)
    assert mu.min() == 0.0 and mu.max() == 1.0
    assert np.abs(mu - ref).max() < 0.02


def tube(pitch):
    """A capsule of length 1.2 m and radius 0.1 m by marching cubes of its distance."""
    from core.capture.surface import mesh_from_field
    ax = [np.arange(-0.15, 0.15, pitch), np.arange(-0.15, 0.15, pitch), np.arange(-0.65, 0.65, pitch)]
    p = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    q = p.copy()
    q[:, :2] = 0
    q[:, 2] = np.clip(p[:, 2], -0.5, 0.5)
    d = np.linalg.norm(p - q, axis=1) - 0.1
    return mesh_from_field(d.reshape([len(a) for a in ax]), [a[0] for a in ax], pitch)


def test_matches_reference_on_capsule():
    mesh = tube(0.02)
    mu = geodesic.integral_geodesic(mesh)
    ref = geodesic.integral_geodesic_reference(mesh)
    assert np.abs(mu - ref).max() < 0.02
    # Maxima at the two tips, minimum around the middle ring.
    z = mesh.vertices[:, 2]
    assert abs(z[np.argmax(mu)]) > 0.55 and abs(z[np.argmin(mu)]) < 0.1


def test_area_weighting_is_tessellation_independent():
    coarse = tube(0.03)
    # The same shape with one half subdivided more finely: vertex counting would shift mu.
    fine = tube(0.03)
    half = np.flatnonzero(fine.triangles_center[:, 2] > 0)
    fine = fine.subdivide(half)
    mu_c = geodesic.integral_geodesic_reference(coarse)
    mu_f = geodesic.integral_geodesic_reference(fine)
    idx = fine.kdtree.query(coarse.vertices)[1]
    assert np.abs(mu_c - mu_f[idx]).max() < 0.06
    assert geodesic.vertex_areas(fine).sum() == pytest.approx(fine.area)


def test_bases_deterministic_and_spread(body_mesh):
    mu1, b1 = geodesic.integral_geodesic(body_mesh, return_bases=True)
    mu2, b2 = geodesic.integral_geodesic(body_mesh.copy(), return_bases=True)
    assert np.array_equal(b1, b2) and np.array_equal(mu1, mu2)
    assert len(set(b1.tolist())) == len(b1)
    g = geodesic.edge_graph(body_mesh)
    _, dist = geodesic.farthest_point_bases(g, int(b1[0]), len(b1))
    d = dist[:, b1]
    np.fill_diagonal(d, np.inf)
    # Farthest-point sampling: no two bases much closer than the covering radius.
    cover = dist.min(axis=0).max()
    assert d.min() > 0.5 * cover


def test_more_bases_is_more_accurate(body_mesh):
    ref = geodesic.integral_geodesic_reference(body_mesh)
    err = [np.abs(geodesic.integral_geodesic(body_mesh, n_base=n) - ref).max() for n in (8, 128)]
    assert err[1] < err[0]


def test_sampled_reference_agrees_with_full(body_mesh):
    full = geodesic.integral_geodesic_reference(body_mesh, normalised=False)
    idx = np.arange(0, len(body_mesh.vertices), 37)
    part = geodesic.integral_geodesic_reference(body_mesh, vertices=idx, normalised=False)
    assert np.allclose(part, full[idx])
