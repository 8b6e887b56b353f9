"""Tests of core.human.axial: the neck's waist on the axial path places the head and neck joints."""

import numpy as np
import pytest
import trimesh

from core.human import axial
from core.synthetic import body
from core.shape import perg


def _occupancy(mesh, pitch):
    return perg.occupancy_from_mesh(mesh, pitch)


def test_section_radius_of_a_cylinder():
    mesh = trimesh.creation.cylinder(radius=0.05, height=0.6, sections=64)
    occ = _occupancy(mesh, 0.005)
    straight = axial.section_radius(occ, np.zeros(3), (0, 0, 1), 0.12)
    assert abs(straight - 0.05) < 0.003
    # the smallest of the tilted sections is the straight one
    tilted = min(axial.section_radius(occ, np.zeros(3), m, 0.12)
                 for m in axial.tilted_normals((0.3, 0.0, 1.0)))
    assert abs(tilted - 0.05) < 0.004


def test_section_keeps_only_the_component_at_the_centre():
    # two parallel rods: the section through one is that rod's alone
    a = trimesh.creation.cylinder(radius=0.04, height=0.5, sections=48)
    b = a.copy()
    b.apply_translation((0.12, 0.0, 0.0))
    occ = _occupancy(trimesh.util.concatenate([a, b]), 0.005)
    assert abs(axial.section_radius(occ, np.zeros(3), (0, 0, 1), 0.2) - 0.04) < 0.003


def _standing_body(H):
    """The canonical body standing: its occupancy, pose and the axial path from the head top
    down to the hips (as the pERG's trunk runs)."""
    bod = body.Body(height=H)
    pose = body.rest_pose(H)
    J = body.J
    line = np.array([pose[J["head_end"]], pose[J["head"]], pose[J["neck"]], pose[J["chest"]],
                     pose[J["spine"]], pose[J["hips"]]])
    return _occupancy(bod.mesh(pose), bod.voxel), pose, line


def test_waist_of_the_synthetic_body_lies_between_neck_and_head():
    H = 1.75
    occ, pose, line = _standing_body(H)
    J = body.J
    waist = axial.waist_arc([line], [occ], H)
    assert waist is not None
    top = pose[J["head_end"], 2]
    head_from_top, neck_from_top = top - pose[J["head"], 2], top - pose[J["neck"], 2]
    # the neck's waist is between its base and the skull's base
    assert head_from_top - 0.01 * H <= waist <= neck_from_top + 0.01 * H
    arcs = axial.axial_arcs(waist, H, float(top - pose[J["hips"], 2]), {"spine": 0.3})
    assert abs(arcs["head"] - head_from_top) < 0.03 * H
    assert abs(arcs["neck"] - neck_from_top) < 0.03 * H
    assert arcs["head"] < arcs["neck"] < arcs["spine"]


def test_no_waist_on_a_plain_rod():
    mesh = trimesh.creation.cylinder(radius=0.05, height=1.0, sections=48)
    occ = _occupancy(mesh, 0.01)
    line = np.array([[0, 0, 0.5], [0, 0, -0.5]], float)
    assert axial.waist_arc([line], [occ], 1.0) is None



@pytest.mark.parametrize("shape", ["slim", "heavy"])
@pytest.mark.parametrize("abduction", [8.0, 0.0])
def test_hips_come_to_the_middle_of_the_pelvis(shape, abduction):
    # a pelvis target forward and to one side of the body's own (as the crotch and the hip
    # joints put it); hands hanging against the thighs are no part of the pelvis's section
    H = 1.75
    pose = body.rest_pose(H, abduction=abduction)
    occ = _occupancy(body.Body(height=H, shape=body.body_shape(shape)).mesh(pose), H / 128)
    truth = pose[body.J["hips"]]
    targets = np.array([[truth + [0.02 * H, -0.04 * H, 0.0], pose[body.J["neck"]]],
                        [truth + [0.02 * H, -0.04 * H, 0.0], pose[body.J["neck"]]]])
    weights = np.ones((2, 2))
    weights[1, 0] = 0.0                       # an unseen pelvis keeps its target
    new, moved = axial.hips_on_sections(["hips", "neck"], targets, weights, [occ, occ], H)
    assert moved == 1
    assert np.linalg.norm(targets[0, 0] - truth) > 0.04 * H
    assert np.linalg.norm(new[0, 0] - truth) < 0.012 * H
    assert np.array_equal(new[1], targets[1]) and np.array_equal(new[0, 1], targets[0, 1])
